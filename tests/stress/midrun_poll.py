"""``python -m tests.stress.midrun_poll [options]``: start wall-clock runs and read each one's trace
while it is being written, as a test that waits for "the run is stepping" would -- the proof that
a trace read mid-run shows the leader's states within a second or two of the start (not part of
the test suite; docs/robustness.md gives the counts it measured).

Each repetition is ``triseek run paper-field1 --duration D --time-scale S --clock wall``; once
every agent's log says ``started (``, :func:`common.io.trace.read_trace` is called on the growing
``trace.mcap`` every ``--every`` s until it holds a state of agent 0 or the run ends; then the run
is stopped with SIGINT (and every process it recorded killed by PID, whatever happened). One JSON
line a repetition goes to ``DIR/results.jsonl`` -- ``seen_after_s`` (wall s from the agents'
start to the first read that held a leader state, ``None``: never while the run lived), the
reads, and each kind of error a read raised -- and the counts are printed at the end.

    python -m tests.stress.midrun_poll -n 200 --jobs 2 --hogs 1 --out runs/midrun
"""

from __future__ import annotations

import argparse
import collections
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.stress.repeat import repeat_all, repetition_arguments, started

ROOT = Path(__file__).resolve().parents[2]
#: Wall seconds a repetition may take to show its agents' start.
START_LIMIT_S = 60.0


def _leader_states(trace: Path) -> tuple[int, str | None]:
    """How many states of agent 0 a read of ``trace`` now finds; the error it raised, if any."""
    from common.io.trace import read_trace

    try:
        return len(read_trace(trace).states.get("0", {})), None
    except Exception as err:  # noqa: BLE001 (each kind is counted: that is the measurement)
        return 0, f"{type(err).__name__}: {str(err).replace(str(trace), 'TRACE')[:160]}"


def poll_leader(folder: Path, proc: subprocess.Popen, every: float) -> tuple[float | None, int, dict]:
    """Read the growing trace in ``folder`` every ``every`` wall s while ``proc`` runs, until a
    read holds a leader state: the seconds until then (None: the run ended first), the reads,
    and their errors by kind."""
    t0, reads, errors = time.monotonic(), 0, collections.Counter()
    while proc.poll() is None:
        n, err = _leader_states(folder / "trace.mcap")
        reads += 1
        if err:
            errors[err] += 1
        if n:
            return round(time.monotonic() - t0, 3), reads, dict(errors)
        time.sleep(every)
    return None, reads, dict(errors)


def _repeat(i: int, args, out: Path) -> dict:
    from tests.zenoh_util import kill_run

    folder = out / str(i)
    cmd = [sys.executable, "-m", "deploy.cli", "run", "paper-field1", "--duration", str(args.duration),
           "--time-scale", str(args.time_scale), "--clock", "wall", "--out", str(folder), "--json"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    row = {"i": i, "seen_after_s": None, "reads": 0, "errors": {}, "run_ended_first": False}
    errors: dict = {}
    try:
        deadline = time.monotonic() + START_LIMIT_S
        while not started(folder):
            if proc.poll() is not None or time.monotonic() > deadline:
                row["status"] = "no start"
                return row
            time.sleep(0.05)
        row["seen_after_s"], row["reads"], errors = poll_leader(folder, proc, args.every)
        row["run_ended_first"] = row["seen_after_s"] is None
        row["status"] = "seen" if row["seen_after_s"] is not None else "never seen"
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            row["status"] += ", not stopped by SIGINT in 60 s"
    finally:
        row["errors"] = dict(errors)
        kill_run(proc, folder)
        if proc.stdout is not None:
            proc.stdout.close()
            proc.stderr.close()
        if row.get("status") == "seen" and not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.stress.midrun_poll", description=__doc__.splitlines()[0])
    repetition_arguments(ap, hogs=1)
    ap.add_argument("--duration", type=float, default=60.0, help="simulated s of each run (default 60)")
    ap.add_argument("--time-scale", type=float, default=2.0, help="simulated s per wall s (default 2)")
    ap.add_argument("--every", type=float, default=0.2, help="wall s between reads (default 0.2)")
    ap.add_argument("--out", type=Path, default=Path("runs/midrun"), help="folder of the repetitions")
    ap.add_argument("--keep", action="store_true", help="keep the folders of runs whose leader state was seen")
    args = ap.parse_args(argv)
    out = args.out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    seen: list[float] = []

    def tally(row: dict, counts: collections.Counter) -> None:
        counts[row["status"]] += 1
        if row["seen_after_s"] is not None:
            seen.append(row["seen_after_s"])
        if row["status"] != "seen":
            print(f"{row['i']}: {row['status']}: {row['errors']}", flush=True)

    try:
        counts = repeat_all(args, lambda i: _repeat(i, args, out), tally)
    finally:
        from deploy.run.launcher import remove_stale_keystores

        remove_stale_keystores()
    if seen:
        seen.sort()
        counts["seen_after_s_median"] = seen[len(seen) // 2]
        counts["seen_after_s_max"] = seen[-1]
    print(json.dumps(dict(counts), sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
