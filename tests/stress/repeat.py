"""``python -m tests.stress.repeat [options] -- RUN ARGS``: repeat one ``triseek run`` many times,
beside CPU hogs, and count how the runs end -- the proof that a rare failure is gone (not part
of the test suite; docs/robustness.md gives the counts it measured).

Each repetition is ``triseek run RUN ARGS --out DIR/<i> --json``; ``--jobs`` of them run at once
and ``--hogs`` busy processes beside them. A process of a repetition still alive
``--dump-after`` seconds after its repetition started has its stacks written to
``DIR/<i>/stuck-<pid>.txt`` (``py-spy dump`` for Python's, ``gdb`` for every thread's native
frames, where installed) before the launcher's own limits end it. One JSON line a repetition
goes to ``DIR/results.jsonl``; the counts by status are printed at the end. The folders of
runs that ended ``ok`` are removed unless ``--keep``.

    python -m tests.stress.repeat -n 200 --jobs 2 --hogs 1 -- --from-trace T.mcap --duration 1
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HOG = "while True: pass"


def _processes_of(folder: Path) -> list[tuple[int, float]]:
    """(pid, age in s) of every process whose command line names ``folder``."""
    out, tick = [], os.sysconf("SC_CLK_TCK")
    uptime = float(Path("/proc/uptime").read_text().split()[0])
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            start = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[19]) / tick
        except (OSError, IndexError, ValueError):
            continue
        if str(folder) in cmd and "tests.stress" not in cmd:
            out.append((int(entry.name), uptime - start))
    return out


def _dump(pid: int, path: Path) -> None:
    """Stacks of ``pid`` into ``path``: Python's (py-spy), then every thread's (gdb)."""
    parts = []
    try:
        parts.append(Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"))
    except OSError:
        return
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    for cmd in ([spy, "dump", "--pid", str(pid)], ["gdb", "-p", str(pid), "-batch", "-ex", "thread apply all bt"]):
        if not (os.access(cmd[0], os.X_OK) or shutil.which(cmd[0])):
            continue
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
            parts.append(done.stdout + done.stderr)
        except (OSError, subprocess.TimeoutExpired) as err:
            parts.append(f"{cmd[0]}: {err}")
    path.write_text("\n==========\n".join(parts))


def _repeat(i: int, args, run_args: list[str], out: Path) -> dict:
    folder = out / str(i)
    cmd = [sys.executable, "-m", "deploy.cli", "run", *run_args, "--out", str(folder), "--json"]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    dumped: set[int] = set()
    stop = threading.Event()

    def watch():
        while not stop.wait(1.0):
            if time.monotonic() - t0 < args.dump_after:
                continue
            for pid, age in _processes_of(folder):
                if pid not in dumped and age >= args.dump_after and folder.exists():
                    dumped.add(pid)
                    _dump(pid, folder / f"stuck-{pid}.txt")

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        stdout, stderr = proc.communicate(timeout=args.timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        stop.set()
        watcher.join(5)
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    row = {"i": i, "exit_code": proc.returncode, "wall_s": round(time.monotonic() - t0, 2), "stuck_dumps": len(dumped)}
    try:
        summary = json.loads(stdout)
        row.update(status=summary["status"], reasons=summary.get("reasons", []),
                   not_alive="not alive after" in (summary.get("reason") or ""))
    except (ValueError, KeyError, TypeError):
        row.update(status="no summary", reasons=[stderr.strip().splitlines()[-1] if stderr.strip() else ""],
                   not_alive=False)
    if row["status"] == "ok" and not dumped and not args.keep:
        shutil.rmtree(folder, ignore_errors=True)
    return row


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        print("usage: python -m tests.stress.repeat [options] -- RUN ARGS (see --help)", file=sys.stderr)
        return 2
    cut = argv.index("--")
    ap = argparse.ArgumentParser(prog="python -m tests.stress.repeat", description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=200, help="repetitions (default 200)")
    ap.add_argument("--jobs", type=int, default=2, help="repetitions at once (default 2)")
    ap.add_argument("--hogs", type=int, default=2, help="busy processes beside them (default 2)")
    ap.add_argument("--dump-after", type=float, default=15.0, help="dump a run's processes alive this long (s)")
    ap.add_argument("--timeout", type=float, default=300.0, help="wall seconds a repetition may take")
    ap.add_argument("--out", type=Path, default=Path("runs/stress"), help="folder of the repetitions")
    ap.add_argument("--keep", action="store_true", help="keep the folders of runs that ended ok")
    args = ap.parse_args(argv[:cut])
    run_args = argv[cut + 1:]
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(args.hogs)]
    counts: collections.Counter = collections.Counter()
    try:
        with (out / "results.jsonl").open("a") as results, ThreadPoolExecutor(args.jobs) as pool:
            for row in pool.map(lambda i: _repeat(i, args, run_args, out), range(args.n)):
                results.write(json.dumps(row) + "\n")
                results.flush()
                counts[row["status"]] += 1
                counts["not_alive"] += row["not_alive"]
                counts["stuck"] += bool(row["stuck_dumps"])
                if row["status"] != "ok":
                    print(f"{row['i']}: {row['status']}: {'; '.join(row['reasons'])[:200]}", flush=True)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait(10)
    print(json.dumps(dict(counts), sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
