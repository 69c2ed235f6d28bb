"""``triseek bench lockstep`` and ``zenoh``: the whole system as real processes -- on the
lockstep clock against the in-process engine, on the wall clock by time_scale against bare Zenoh
(:mod:`deploy.bench.bare`), and secured against ``--insecure``."""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np

from common import roster
from common.io.clock import wall_span
from common.scenario import with_overrides
from deploy.bench.bare import ping_pong, raw_run
from deploy.bench.core import pings, run_seconds, sized
from deploy.bench.host import ThreadCPU, host_steal, sleep_stalls, wake_penalty
from deploy.catalog import load


def _median_of(runs: list[dict], key: str) -> float | None:
    values = [r[key] for r in runs if r.get(key)]
    return float(np.median(values)) if values else None


def _median_cpu(summary: dict) -> float:
    cpu = summary["cpu_ms_per_step"]
    return float(np.median(list(cpu.values()))) if cpu else float("nan")


def run_lockstep(size: str = "full") -> dict:
    """The lockstep clock's speed: paper-field1 (500 s; 100 s ``quick``, 20 s ``smoke``) as real processes on
    virtual time, against the in-process engine running the same scenario in the same benchmark
    and against bare Zenoh stepping the same chain (:func:`~deploy.bench.bare.raw_run` chained:
    each step's states and field query as soon as the last step's are in, as many steps, just
    before the run and, but for ``smoke``, just after it); the agents' CPU per step; and whether
    the run and the in-process engine agree (they must, bit for bit)."""
    from agents.inproc import run_inproc
    from common.io.trace import read_trace
    from deploy.run.launcher import Launcher, prepare

    baseline = ping_pong(pings(size))
    scenario = load("paper-field1")
    duration = run_seconds(size, scenario.run.duration)
    t0 = time.perf_counter()
    ref = run_inproc(with_overrides(scenario, {"run.duration": duration}))
    inproc_s = time.perf_counter() - t0
    steps = int(round(duration / scenario.run.dt))
    chains = [raw_run(0.0, steps)]
    with tempfile.TemporaryDirectory(prefix="triseek-bench-") as tmp:
        out = Path(tmp) / "lockstep"
        sc, path = prepare(scenario, out, {"run.clock": "lockstep", "run.duration": duration})
        with ThreadCPU(out) as threads:
            summary = Launcher(sc, path, out, log=lambda m: None).run().summary
        trace = read_trace(out / "trace.mcap")
        same = all(np.array_equal(np.array(st.position), ref.positions[k, i])
                   for i, r in enumerate(roster.AGENTS) for k, st in trace.states[r].items())
    if size != "smoke":  # (the smoke size: every figure once)
        chains.append(raw_run(0.0, steps))
    chain_each = [steps * c["wall_ms_per_step"] / 1e3 for c in chains]
    chain_s = float(np.mean(chain_each))
    chain_cpu = float(np.mean([c["agent_cpu_ms_per_step"] for c in chains]))
    chain_field_cpu = float(np.mean([c["field_cpu_ms_per_query"] for c in chains]))
    wall = summary["lockstep"]["lockstep_wall_s"]
    return {
        "duration_s": duration, "steps": steps, "status": summary["status"],
        "lockstep_wall_s": wall, "lockstep_real_time_factor": duration / wall, "lockstep_steps_per_s": steps / wall,
        "inproc_wall_s": inproc_s, "inproc_steps_per_s": steps / inproc_s, "lockstep_over_inproc_time": wall / inproc_s,
        # bare Zenoh's floor for the same chain of steps (the mean of the skeleton runs)
        "bare_chain_wall_s": chain_s, "bare_chain_wall_s_each": chain_each,
        "bare_chain_over_inproc_time": chain_s / inproc_s, "lockstep_over_bare_chain_time": wall / chain_s,
        "bare_chain_agent_cpu_ms_per_step": chain_cpu,
        # steps whose peer states took longer than the chain's wait, and states or replies the
        # skeleton's processes did not take: 0 and 0 in a chain that measured what it claims
        "bare_chain_late_steps": sum(c["late_steps"] for c in chains),
        "bare_chain_messages_missing": sum(c["messages_missing"] for c in chains),
        "agent_step_over_bare_chain_cpu": _median_cpu(summary) / chain_cpu,
        # the chain's bare field service: the run's TLS, mesh, scheduling and three queriers at
        # once, which the ping-pong queryable below (plain TCP, one querier) has not (`bench
        # zenoh`'s field_cpu_over_raw_run is the same comparison for paced wall-clock runs)
        "bare_chain_field_cpu_ms_per_query": chain_field_cpu,
        "field_query_over_bare_chain_cpu": (summary["field_cpu_ms_per_query"] or math.nan) / chain_field_cpu,
        "supersteps": summary["lockstep"]["supersteps"], "launch_to_alive_s": summary["launch_to_alive_s"],
        "agent_cpu_ms_per_step": summary["cpu_ms_per_step"],
        # the same CPU by thread group (sampled, so a little under the total): the Python main
        # thread, the other Python threads, and Zenoh's own (Rust) threads
        "agent_cpu_ms_per_step_by_thread": threads.by_role(steps),
        "field_cpu_ms_per_query": summary["field_cpu_ms_per_query"],
        "raw_pingpong_cpu_ms_per_round_trip": baseline["cpu_ms_per_round_trip"],
        "agent_step_over_round_trip_cpu": _median_cpu(summary) / baseline["cpu_ms_per_round_trip"],
        # a bare Zenoh query between two processes, as the agents' field query: the querier's and
        # the queryable's CPU, and the field service's CPU per query against the bare queryable's
        "raw_query_cpu_ms_querier": baseline["query_cpu_ms_querier"],
        "raw_query_cpu_ms_queryable": baseline["query_cpu_ms_queryable"],
        "field_query_over_raw_queryable_cpu": (summary["field_cpu_ms_per_query"] or math.nan)
                                              / baseline["query_cpu_ms_queryable"],
        "bit_identical_to_inproc": bool(same),
    }

def run_security(size: str = "full") -> dict:
    """What mutual TLS and the ACL cost: the same runs secured (the default) and ``--insecure``,
    alternating, in this benchmark: paper-field1 on the lockstep clock (wall time, CPU per step)
    and on the wall clock at time_scale 10 (state delivery p50/p99, CPU per step), each with its
    launch time."""
    from deploy.run.launcher import Launcher, prepare

    scenario = load("paper-field1")
    duration = sized(size, 200.0, 50.0, 10.0)
    rows = []
    with tempfile.TemporaryDirectory(prefix="triseek-bench-") as tmp:
        for clock in ("lockstep", "wall"):
            for secure in sized(size, (True, False, True, False), (True, False, True, False), (True, False)):
                out = Path(tmp) / f"{clock}-{secure}-{len(rows)}"
                sc, path = prepare(scenario, out, {"run.clock": clock, "run.time_scale": 10.0, "run.duration": duration},
                                   secure=secure)
                summary = Launcher(sc, path, out, log=lambda m: None, secure=secure).run().summary
                lat = [v["latency_p50_s"] for v in summary["state_latency_s"].values() if v.get("latency_p50_s")]
                lat99 = [v["latency_p99_s"] for v in summary["state_latency_s"].values() if v.get("latency_p99_s")]
                rows.append({"clock": clock, "secure": secure, "status": summary["status"],
                             "wall_s": summary["wall_s"], "launch_to_alive_s": summary["launch_to_alive_s"],
                             "agent_cpu_ms_per_step": _median_cpu(summary),
                             "state_latency_p50_ms": 1e3 * float(np.median(lat)) if lat else None,
                             "state_latency_p99_ms": 1e3 * float(np.median(lat99)) if lat99 else None})

    def med(clock, secure, key):
        vals = [r[key] for r in rows if r["clock"] == clock and r["secure"] == secure and r[key] is not None]
        return float(np.median(vals)) if vals else None

    out = {"duration_s": duration, "runs": rows}
    for clock, keys_ in (("lockstep", ("wall_s", "agent_cpu_ms_per_step", "launch_to_alive_s")),
                         ("wall", ("state_latency_p50_ms", "state_latency_p99_ms", "agent_cpu_ms_per_step",
                                   "launch_to_alive_s"))):
        for key in keys_:
            sec, ins = med(clock, True, key), med(clock, False, key)
            out[f"{clock}_{key}_secure"] = sec
            out[f"{clock}_{key}_insecure"] = ins
            out[f"{clock}_{key}_secure_over_insecure"] = sec / ins if sec and ins else None
    return out


def run_distributed(size: str = "full", time_scales=(2.0, 5.0, 10.0, 25.0, 50.0, 100.0)) -> dict:
    """Wall-clock runs of paper-field1, 500 s at dt 0.1, by time_scale: the miss rate, state
    delivery, the agents' CPU per step and the field service's per query, each next to a bare
    skeleton run at the same pace just before it (:func:`raw_run`), and the host's wake-up
    lateness and stolen CPU during the run; a hot ping-pong baseline for delivery;
    launch-to-alive; the largest time_scale within the deadline-miss budget (0.1 %)."""
    from deploy.run.launcher import Launcher, prepare

    baseline = ping_pong(pings(size))
    stalls = sleep_stalls(sized(size, 10.0, 3.0, 1.0))
    penalty = wake_penalty(sized(size, 500, 200, 50))
    scenario = load("paper-field1")
    duration = run_seconds(size, scenario.run.duration)
    runs = []
    with tempfile.TemporaryDirectory(prefix="triseek-bench-") as tmp:
        for ts in sized(size, time_scales, time_scales[2:], time_scales[-2:-1]):
            # bare Zenoh doing the run's traffic at its pace, just before it (about 10 s of it)
            period = wall_span(scenario.run.dt, ts)
            raw = raw_run(period, max(200, min(1000, int(sized(size, 10.0, 3.0, 0.4) / period))))
            out = Path(tmp) / f"ts{ts:g}"
            sc, path = prepare(scenario, out, {"run.clock": "wall", "run.time_scale": ts, "run.duration": duration})
            steal0 = host_steal()
            summary = Launcher(sc, path, out, log=lambda m: None).run().summary
            steal = host_steal(steal0)
            steps = summary["steps"] or 0
            lat = [v["latency_p50_s"] for v in summary["state_latency_s"].values() if v.get("latency_p50_s")]
            lat99 = [v["latency_p99_s"] for v in summary["state_latency_s"].values() if v.get("latency_p99_s")]
            misses = summary["deadline_misses"]
            cpu = _median_cpu(summary) if summary["cpu_ms_per_step"] else None
            field_cpu = summary["field_cpu_ms_per_query"]
            runs.append({
                "time_scale": ts, "status": summary["status"], "steps": steps,
                "deadline_misses": misses,
                "miss_fraction": (misses / (3 * steps)) if steps and misses is not None else None,
                "wall_s": summary["wall_s"], "launch_to_alive_s": summary["launch_to_alive_s"],
                "state_latency_p50_s": float(np.median(lat)) if lat else None,
                "state_latency_p99_s": float(np.median(lat99)) if lat99 else None,
                "raw_run_p50_s": raw["p50_s"], "raw_run_p99_s": raw["p99_s"],
                "state_over_raw_run_p50": float(np.median(lat)) / raw["p50_s"] if lat else None,
                "final_error_m": summary["final_error_m"],
                "agent_cpu_ms_per_step": cpu,
                "raw_run_agent_cpu_ms_per_step": raw["agent_cpu_ms_per_step"],
                "agent_cpu_over_raw_run": cpu / raw["agent_cpu_ms_per_step"] if cpu else None,
                "field_cpu_ms_per_query": field_cpu,
                "raw_run_field_cpu_ms_per_query": raw["field_cpu_ms_per_query"],
                "field_cpu_over_raw_run": field_cpu / raw["field_cpu_ms_per_query"] if field_cpu else None,
                "raw_run_late_steps": raw["late_steps"],
                "host_steal_fraction": steal,
                "host_lateness_p99_ms": summary["host_lateness_ms"].get("p99"),
                "host_lateness_max_ms": summary["host_lateness_ms"].get("max"),
            })
    ok = [r["time_scale"] for r in runs if r["miss_fraction"] is not None and r["miss_fraction"] <= 1e-3]
    lat50 = float(np.median([r["state_latency_p50_s"] for r in runs if r["state_latency_p50_s"]]))
    return {
        "raw_pingpong_one_way_p50_s": baseline["p50_s"],
        "raw_pingpong_one_way_p99_s": baseline["p99_s"],
        "state_delivery_p50_s": lat50,
        "state_delivery_p99_s": float(np.median([r["state_latency_p99_s"] for r in runs if r["state_latency_p99_s"]])),
        "state_over_raw_p50": lat50 / baseline["p50_s"],
        # the same, each run against bare Zenoh doing its traffic at its pace (raw_run)
        "state_over_raw_run_p50": _median_of(runs, "state_over_raw_run_p50"),
        "agent_cpu_over_raw_run": _median_of(runs, "agent_cpu_over_raw_run"),
        "field_cpu_over_raw_run": _median_of(runs, "field_cpu_over_raw_run"),
        "raw_run_scheduling": raw["scheduling"],
        "raw_pingpong_cpu_ms_per_round_trip": baseline["cpu_ms_per_round_trip"],
        "launch_to_alive_s_median": float(np.median([r["launch_to_alive_s"] for r in runs])),
        "largest_time_scale_within_budget": max(ok) if ok else None,
        "duration_s": duration,
        "sleep_loop_stalls": stalls,
        "host_wake_penalty": penalty,
        "runs": runs,
    }
