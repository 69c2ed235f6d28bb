"""``triseek bench reading``: the memory and time of judging a trace -- the launcher's summary
(:func:`summary_of`) and ``triseek review --json`` -- and how they grow per simulated hour.

Each is measured in a process of its own: peak RSS (``ru_maxrss``), CPU (user + system) and
wall time. Without traces, two in-process runs of paper-field1 of different lengths are made;
``python -m deploy.bench.reading TRACE...`` measures given traces (a real run's).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: In-process runs measured (simulated s): full, quick and smoke (:func:`deploy.bench.core.sized`).
DURATIONS_S = ((1000.0, 4000.0), (200.0, 800.0), (50.0, 200.0))


def summary_of(path: str | Path) -> dict:
    """What the launcher's summary judges: the verdict on the trace at ``path``."""
    from common.io.judge import judge
    from common.io.review import scenario_of
    from common.io.trace import read_trace

    tr = read_trace(path)
    return judge(tr, scenario_of(tr, Path(path))).as_dict()


def measure(argv: list[str], timeout_s: float = 1800.0) -> dict:
    """Run ``argv`` to its end: ``{"wall_s", "cpu_s", "peak_mb"}`` (peak RSS, MB) and its exit code."""
    with tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err)
        try:
            deadline = t0 + timeout_s
            while True:
                pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
                if pid:
                    break
                if time.perf_counter() > deadline:
                    raise TimeoutError(f"{argv[:4]} ran longer than {timeout_s} s")
                time.sleep(0.05)
            proc.returncode = os.waitstatus_to_exitcode(status)
        finally:
            if proc.returncode is None:
                proc.kill()
                proc.wait()
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            err.seek(0)
            raise RuntimeError(f"{' '.join(argv[:4])} failed: {err.read().decode(errors='replace')[-400:]}")
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "peak_mb": usage.ru_maxrss / 1e3}


def measure_trace(path: str | Path) -> dict:
    """The summary and ``review --json`` on one trace, with the run's length and the trace's size."""
    from common.io.trace import read_trace

    path = Path(path)
    review = measure([sys.executable, "-m", "deploy.cli", "review", str(path), "--json"])
    summary = measure([sys.executable, "-m", "deploy.bench.reading", "--summary", str(path)])
    tr = read_trace(path)
    simulated = max(r[1] for r in tr.time_range.values()) / 1e9 - min(r[0] for r in tr.time_range.values()) / 1e9
    return {"trace": str(path), "simulated_s": simulated, "messages": int(sum(tr.counts.values())),
            "trace_mb": path.stat().st_size / 1e6, "summary": summary, "review": review}


def per_hour(rows: list[dict]) -> dict:
    """Growth per simulated hour between the shortest and the longest trace measured."""
    a, b = min(rows, key=lambda r: r["simulated_s"]), max(rows, key=lambda r: r["simulated_s"])
    hours = (b["simulated_s"] - a["simulated_s"]) / 3600.0
    if hours <= 0:
        return {}
    return {what: {k: (b[what][k] - a[what][k]) / hours for k in ("peak_mb", "cpu_s", "wall_s")}
            for what in ("summary", "review")}


def run_reading(size: str = "full", traces: list[str] | None = None) -> dict:
    """The summary and the review on ``traces``, or on two in-process paper-field1 runs of
    :data:`DURATIONS_S` of ``size``, and their growth per hour."""
    with tempfile.TemporaryDirectory() as tmp:
        if traces is None:
            from agents.inproc import run_inproc
            from common.scenario import with_overrides
            from deploy.catalog import load

            traces = []
            from deploy.bench.core import sized

            for d in sized(size, *DURATIONS_S):
                path = Path(tmp) / f"inproc-{d:g}.mcap"
                run_inproc(with_overrides(load("paper-field1"), {"run.duration": d}), "bench", trace=path)
                traces.append(str(path))
        rows = [measure_trace(p) for p in traces]
    return {"traces": rows, "per_simulated_hour": per_hour(rows)}


if __name__ == "__main__":
    if sys.argv[1:2] == ["--summary"]:
        json.dump(summary_of(sys.argv[2]), sys.stdout)
    else:
        print(json.dumps(run_reading(traces=sys.argv[1:] or None), indent=1))
