"""One point of a sweep: :func:`run_point` runs it on either engine and gives its result row
(:data:`METRICS`); :func:`arithmetic` fingerprints the floating point the rows depend on."""

from __future__ import annotations

import hashlib
import math
import time
from pathlib import Path

import numpy as np

from common import keys, roster
from common.scenario import Scenario, parse_scenario

WITHIN_M = 1.0
METRICS = ("final_error_m", "time_to_1m_s", "peak_gradient_error", "median_gradient_error",
           "no_gradient_steps_leader", "deadline_misses", "delivered_fraction", "delay_p50_s", "delay_p99_s",
           "packet_loss_fraction", "info_age_final_s", "speed_final_mps", "formation_error_final_m",
           "no_gradient_final_steps", "unmeasured_final_steps", "max_error_final_m", "leader_speed_final_mps",
           "initial_error_m", "min_sine_after_10s", "status", "wall_s")


def _metrics(scenario: Scenario, leader: np.ndarray, steps: np.ndarray, grad_rows: list) -> dict:
    """Final error, time to 1 m and the leader's gradient-estimate error from what the run produced."""
    dt, src = scenario.run.dt, scenario.source
    err = np.linalg.norm(leader - src, axis=1)
    within = np.nonzero(err <= WITHIN_M)[0]
    peak = median = None
    if grad_rows:  # rows of the leader: its position at the step, the g it used
        pos = np.array([[r.x, r.y] for r in grad_rows])
        g = np.array([[r.gx, r.gy] for r in grad_rows])
        e = np.linalg.norm(g - scenario.field.gradient(pos), axis=1)
        peak, median = float(e.max()), float(np.median(e))
    return {"time_to_1m_s": float(steps[within[0]] * dt) if within.size else None,
            "peak_gradient_error": peak, "median_gradient_error": median}


def arithmetic() -> dict:
    """Which floating-point results this machine gives, as a fingerprint, with the CPU and numpy.

    A run under faults carries a change in the last bit of one ``exp`` into a final error that
    differs by percent (docs/degradation-study.md, on another CPU). So committed rows are
    reproduced bit for bit only where this fingerprint is the same: libm's and numpy's ``exp``,
    ``log``, trigonometry and a small solve over fixed inputs (tests/reference.py)."""
    import platform

    x = np.linspace(-30.0, 3.0, 997)
    m = np.array([[3.0, 1.0 / 3.0], [2.0 / 7.0, 5.0]])
    parts = [np.exp(x), np.log1p(np.abs(x)), np.sin(x), np.cos(x), np.arctan2(x, 1.0 + x * x), np.hypot(x, 0.1),
             np.array([math.exp(v) for v in x]), np.linalg.solve(m, np.array([1.0, 1.0 / 9.0])), np.linalg.svd(m)[1]]
    digest = hashlib.sha256(b"".join(np.ascontiguousarray(p, dtype=float).tobytes() for p in parts)).hexdigest()
    return {"fingerprint": digest[:16], "cpu": _cpu_model() or platform.processor() or platform.machine(),
            "numpy": np.__version__}


def _cpu_model() -> str | None:
    """The CPU's model name as Linux gives it (``None`` elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            return next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), None)
    except OSError:
        return None


def run_point(args: tuple) -> dict:
    """One grid point (in a worker process for ``--jobs``); a point that fails is recorded with
    ``status = "error: ..."``, never the end of the sweep."""
    t0 = time.perf_counter()
    try:
        return _run_point(args)
    except Exception as err:  # one bad point must not lose the others' results
        return error_row(args[1], err, time.perf_counter() - t0)


def error_row(point: dict, err: BaseException, wall: float | None) -> dict:
    return {**point, "final_error_m": None, "time_to_1m_s": None, "peak_gradient_error": None,
            "median_gradient_error": None, "deadline_misses": None,
            "status": f"error: {type(err).__name__}: {err}", "wall_s": wall}


def _run_point(args: tuple) -> dict:
    doc, point, engine, trace, bound, out_dir, secure = args
    scenario = parse_scenario(doc, f"<sweep point {doc['name']}>")
    t0 = time.perf_counter()
    if engine == "inproc":
        from agents.inproc import run_inproc
        from common import messages

        from common.settling import final_window, run_shape

        steps_of: dict[str, list] = {r: [] for r in roster.AGENTS}
        reports = {keys.report(doc["name"], r): r for r in roster.AGENTS}

        def tap(key, payload, _t):
            if key in reports:
                steps_of[reports[key]].extend(messages.decode(payload).steps)

        run = run_inproc(scenario, doc["name"], trace=Path(trace) if trace else None, tap=tap, bound=bound)
        rows = [r for r in steps_of[roster.LEADER] if r.gx is not None]
        a0 = run.agents[0]
        steps = np.array([k for k, _x, _y in a0.trajectory]) if a0.trajectory else np.zeros(1, int)
        leader = np.array([[x, y] for _k, x, y in a0.trajectory]) if a0.trajectory else scenario.initial[:1]
        result = {"final_error_m": run.final_error_m, "status": run.status,
                  "deadline_misses": int(sum(a.stats.deadline_misses for a in run.agents)),
                  "no_gradient_steps_leader": a0.stats.no_gradient_steps,
                  **_metrics(scenario, leader, steps, rows),
                  # what the delay-aware bound assumes, measured (triseek bound --check)
                  **final_window(run.positions, steps_of, scenario.source, scenario.formation, scenario.run.dt),
                  **run_shape(run.positions, scenario.source, scenario.run.dt)}
    else:
        from common.io.review import review
        from deploy.run.launcher import Launcher, prepare

        run_dir = Path(out_dir) / "runs" / doc["name"]
        sc, path = prepare(scenario, run_dir, secure=secure)
        ran = Launcher(sc, path, run_dir, log=lambda _m: None, secure=secure).run()
        if ran.exit_code == 130:  # the launcher took the sweep's Ctrl-C: the point did not finish
            raise KeyboardInterrupt
        summary = ran.summary
        result = {"final_error_m": summary["final_error_m"], "status": summary["status"],
                  "deadline_misses": summary["deadline_misses"]}
        if (run_dir / "trace.mcap").exists() and summary["final_error_m"] is not None:
            rev = review(run_dir / "trace.mcap")
            leader = rev["gradient_error"][roster.LEADER]
            result.update(time_to_1m_s=rev["time_to_within_s"]["1.0"], peak_gradient_error=leader["peak"],
                          median_gradient_error=leader["median"],
                          no_gradient_steps_leader=leader["steps_without_estimate"])
            result.update(_agent_link_stats(rev["links"], summary.get("netem")))
    return {**point, **result, "wall_s": time.perf_counter() - t0}


def _agent_link_stats(links: dict, netem: dict | None) -> dict:
    """The agent-to-agent links, as the agents saw them (delivered fraction, delay p50 as the
    median over links, p99 as the largest) and, with packet emulation, as the emulator did."""
    ours = {k: v for k, v in links.items() if all(roster.is_agent(r) for r in k.split("->"))}
    out: dict = {}
    if ours:
        delivered = sum(v["delivered"] for v in ours.values())
        timed = [v for v in ours.values() if v["delay_p50_s"] is not None]  # (a radio link may deliver nothing)
        out.update(delivered_fraction=delivered / max(1, delivered + sum(v["lost"] for v in ours.values())),
                   delay_p50_s=float(np.median([v["delay_p50_s"] for v in timed])) if timed else None,
                   delay_p99_s=max(v["delay_p99_s"] for v in timed) if timed else None)
    if netem:
        pk = [v for k, v in netem.get("links", {}).items() if all(roster.is_agent(r) for r in k.split("->"))]
        if pk:
            out["packet_loss_fraction"] = sum(v["lost"] + v["partitioned"] for v in pk) / max(1, sum(v["packets"] for v in pk))
    return out


def point_label(row: dict) -> str:
    """A point in words: ``delay 5 loss 0.3 latest gains.k1=0.1 seed 2``."""
    extra = "".join(f" {k}={v}" for k, v in row.items() if "." in k and k not in METRICS)
    return f"delay {row['delay']:g} loss {row['loss']:g} {row['estimator']}{extra} seed {row['seed']}"

