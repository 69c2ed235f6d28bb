"""``python -m tests.stress.suite [-n N] [--hogs H]``: README's test command N times, each from
no bytecode of our packages (as a fresh clone has none), beside H CPU hogs, with the host
measured beside each run -- the suite's wall time is only comparable between hosts of one speed.

Per run, one line: exit code, wall seconds, the CPU seconds of the command and its waited-for
children, the share of both cores busy (``/proc/stat``), the load average, pytest's last line,
and the host's speed before and after: the CPU seconds a fixed pure-Python loop takes
(``loop``), the CPU of a fresh interpreter importing numpy and zenoh (``start``: the suite is
mostly processes starting and stepping, and that cost has moved while the loop did not), and
the CPU of a small call right after a 3 ms sleep (``woken``,
:func:`deploy.bench.host.wake_penalty`; the suite's processes mostly run just woken, and on this
project's 2-core VM that cost has been seen to vary by more than two times within an hour, with
no steal time shown). The median of the wall times is printed at the end
(docs/testing.md, *Measurements*); each run's whole pytest output is kept in
``runs/suite/run-N-hogsH.log``.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import time

from tests.conftest import PACKAGES, ROOT, readme_commands

HOG = "while True: pass"
LOOP = "import time\nt = time.process_time()\nfor _ in range(30_000_000): pass\nprint(time.process_time() - t)"
START = "import numpy, zenoh"


def readme_command() -> list[str]:
    """The test command README.md gives (the part after the install), as argv."""
    return readme_commands()[1].split("&&")[-1].split()


def host_loop_s() -> float:
    return float(subprocess.run([sys.executable, "-c", LOOP], capture_output=True, text=True, check=True).stdout)


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def host_start_s(repeats: int = 5) -> float | None:
    """The median CPU seconds of a fresh interpreter importing what every run's process imports
    first, the start a suite repeats in each of its processes; ``None`` if one failed."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    costs = []
    for _ in range(repeats):
        c0 = _children_cpu()
        if subprocess.run([sys.executable, "-c", START], env=env).returncode != 0:
            return None
        costs.append(_children_cpu() - c0)
    return statistics.median(costs)


def host() -> str:
    from deploy.bench.host import wake_penalty

    start = host_start_s()
    return (f"loop {host_loop_s():.2f} s, start {'?' if start is None else f'{start:.3f}'} s, "
            f"woken {wake_penalty(300)['python']['after_3ms_us']:.1f} us")


def _busy() -> tuple[int, int]:
    f = [int(v) for v in open("/proc/stat").readline().split()[1:8]]
    return f[0] + f[1] + f[2] + f[5] + f[6], sum(f)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.stress.suite", description=__doc__.split("\n\n")[0])
    p.add_argument("-n", type=int, default=3, help="runs (default 3)")
    p.add_argument("--hogs", type=int, default=0, help="CPU hogs beside each run")
    args = p.parse_args(argv)
    cmd, walls = readme_command(), []
    for i in range(1, args.n + 1):
        for pkg in (*PACKAGES, "tests"):
            for cache in (ROOT / pkg).rglob("__pycache__"):
                shutil.rmtree(cache, ignore_errors=True)
        before = host()
        hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(args.hogs)]
        try:
            b0, t0 = _busy()
            load0 = open("/proc/loadavg").read().split()[0]
            w0, c0 = time.monotonic(), _children_cpu()
            run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            wall, cpu = time.monotonic() - w0, _children_cpu() - c0
            b1, t1 = _busy()
        finally:
            for h in hogs:
                h.kill()
                h.wait()
        after = host()
        walls.append(wall)
        log = ROOT / "runs" / "suite" / f"run-{i}-hogs{args.hogs}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text(run.stdout + run.stderr)
        last = (run.stdout.strip().splitlines() or [""])[-1]
        print(f"run {i}: rc {run.returncode}, wall {wall:.1f} s, cpu {cpu:.0f} s, busy {100 * (b1 - b0) / max(1, t1 - t0):.0f} %, "
              f"load {load0} -> {open('/proc/loadavg').read().split()[0]}, hogs {args.hogs}, "
              f"host {before} -> {after}: {re.sub(r'=+', '', last).strip()}", flush=True)
        if run.returncode != 0:
            print("\n".join(ln for ln in run.stdout.splitlines() if ln.startswith(("FAILED", "ERROR"))), flush=True)
            print(f"(pytest's whole output: {log})", flush=True)
    print(f"median wall {statistics.median(walls):.1f} s of {len(walls)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
