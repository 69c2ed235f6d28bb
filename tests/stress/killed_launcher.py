"""``python -m tests.stress.killed_launcher [options] -- RUN ARGS``: start ``triseek run``, SIGKILL
the launcher once the run is stepping -- as a harness's timeout does -- and check what its
children left: every one gone, and a trace that holds every agent's final diag (not part of the
test suite; docs/robustness.md gives the counts it measured).

With ``--poll`` the trace is also read while it is written, every 0.2 s from the agents' start
until it holds a state of agent 0 (``seen_after_s``: wall s from the start; ``None``: not before
the kill), and the launcher is killed ``--after`` s after that (as tests/stress/midrun_poll.py
does for a wall-clock run).

With ``--signal INT`` the launcher gets a Ctrl-C instead: it stops its children itself, and
the trace must hold every agent's final diag all the same.

The children of a killed launcher get SIGTERM all at once (``PR_SET_PDEATHSIG``); the agents
answer it with their final diag, the recorder by finishing the trace. One JSON line a repetition
goes to ``DIR/results.jsonl``: what :func:`common.io.audit.missing` says the trace lacks, whether
it is truncated, and the children still alive after ``--gone-within`` s (then killed by PID).
Folders of repetitions that lacked nothing are removed unless ``--keep``.

    python -m tests.stress.killed_launcher -n 200 --jobs 2 --hogs 1 -- docs/repro/lossy-link.toml
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.stress.midrun_poll import poll_leader
from tests.stress.repeat import repeat_all, repetition_arguments, started

ROOT = Path(__file__).resolve().parents[2]


def _repeat(i: int, args, run_args: list[str], out: Path) -> dict:
    from common.io import audit
    from common.io.trace import TraceError, read_trace
    from common.scenario import load_scenario
    from tests.zenoh_util import kill_run, still_running

    folder = out / str(i)
    cmd = [sys.executable, "-m", "deploy.cli", "run", *run_args, "--out", str(folder), "--json"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    row = {"i": i, "missing": [], "truncated": None, "left_alive": [], "status": "ok"}
    if args.poll:
        row.update(seen_after_s=None, reads=0, read_errors={})
    pids: list[int] = []
    try:
        deadline = time.monotonic() + 60.0
        while not started(folder):
            if proc.poll() is not None or time.monotonic() > deadline:
                row["status"] = "no start" if proc.poll() is None else "ended before the kill"
                return row
            time.sleep(0.05)
        if args.poll:
            row["seen_after_s"], row["reads"], row["read_errors"] = poll_leader(folder, proc, 0.2)
        time.sleep(args.after)
        pids = [p["pid"] for p in json.loads((folder / "processes.json").read_text())]
        if proc.poll() is not None:
            row["status"] = "ended before the kill"
            return row
        os.kill(proc.pid, getattr(signal, f"SIG{args.signal}"))
        proc.wait(10 if args.signal == "KILL" else 60)
        deadline = time.monotonic() + args.gone_within
        while still_running(pids) and time.monotonic() < deadline:
            time.sleep(0.05)
        row["left_alive"] = still_running(pids)
        try:
            trace = read_trace(folder / "trace.mcap")
        except TraceError as err:
            row.update(status="unreadable", missing=[str(err)])
            return row
        row["truncated"] = trace.truncated
        row["missing"] = audit.missing(trace, load_scenario(folder / "scenario.toml"))
        if row["left_alive"] or row["truncated"] or row["missing"]:
            row["status"] = "incomplete" if not row["left_alive"] else "children left"
    finally:
        kill_run(proc, folder)
        if row["status"] == "ok" and not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
    return row


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        print("usage: python -m tests.stress.killed_launcher [options] -- RUN ARGS (see --help)", file=sys.stderr)
        return 2
    cut = argv.index("--")
    ap = argparse.ArgumentParser(prog="python -m tests.stress.killed_launcher", description=__doc__.splitlines()[0])
    repetition_arguments(ap, hogs=1)
    ap.add_argument("--after", type=float, default=1.0, help="wall s from the agents' start to the kill")
    ap.add_argument("--signal", choices=("KILL", "INT"), default="KILL",
                    help="what the launcher is sent: SIGKILL (a harness's timeout) or SIGINT (Ctrl-C)")
    ap.add_argument("--poll", action="store_true", help="read the trace mid-run until it holds a leader state")
    ap.add_argument("--gone-within", type=float, default=30.0, help="wall s the children have to exit")
    ap.add_argument("--out", type=Path, default=Path("runs/killed-launcher"), help="folder of the repetitions")
    ap.add_argument("--keep", action="store_true", help="keep the folders of repetitions that lacked nothing")
    args = ap.parse_args(argv[:cut])
    run_args = argv[cut + 1:]
    out = args.out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)

    def tally(row: dict, counts: collections.Counter) -> None:
        counts[row["status"]] += 1
        if args.poll:
            counts["leader state not seen before the kill"] += row["seen_after_s"] is None
        if row["status"] != "ok":
            print(f"{row['i']}: {row['status']}: {'; '.join(row['missing'])[:200]} {row['left_alive']}", flush=True)

    try:
        counts = repeat_all(args, lambda i: _repeat(i, args, run_args, out), tally)
    finally:
        from deploy.run.launcher import remove_stale_keystores

        remove_stale_keystores()  # the killed launchers' (a next run would remove them too)
    print(json.dumps(dict(counts), sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
