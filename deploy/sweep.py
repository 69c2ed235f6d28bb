"""``triseek sweep SWEEP.toml``: the degradation study -- a grid of link faults x estimators x
seeds, each point one run (in-process by default, real processes with ``--engine zenoh``),
compared with the ideal system and the LMI bound.

A sweep file (format in README, *Sweeps*; ``deploy/sweeps/delay-loss.toml`` is shipped)::

    name = "delay-loss"
    base = "paper-field1"            # a shipped scenario or a path relative to this file
    seeds = [1, 2, 3]
    estimators = ["latest", "aligned"]
    traces = false                    # a trace per run (in DIR/traces/)
    [grid]
    delay = [0.0, 2.0, 5.0, 10.0, 20.0]   # simulated s, on every link of [links]
    loss = [0.0, 0.3, 0.5, 0.7, 0.9]      # Bernoulli probability
    [links]
    between = "agents"   # the six agent-to-agent links; or a list of [from, to] pairs
    jitter_fraction = 0.1  # jitter = this x delay (0 by default): delay 10 s -> 10 +- 1 s
    [run]
    duration = 500.0     # optional: override the base scenario's
    [zenoh]
    time_scale = 10.0    # optional: the time_scale of --engine zenoh --clock wall runs
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import keys, roster
from common.roster import AGENTS, LINK_ENDS
from common.keys import check_run_id
from common.scenario import ESTIMATORS, Scenario, ScenarioError, override_doc, parse_scenario, read_toml

AGENT_LINKS = [[a, b] for a in AGENTS for b in AGENTS if a != b]
WITHIN_M = 1.0


@dataclass(frozen=True)
class Sweep:
    path: str
    name: str
    base: Scenario
    seeds: tuple[int, ...]
    estimators: tuple[str, ...]
    delays: tuple[float, ...]
    losses: tuple[float, ...]
    links: tuple[tuple[str, str], ...]
    jitter_fraction: float
    duration: float
    zenoh_time_scale: float | None
    traces: bool

    def points(self) -> list[dict]:
        return [{"delay": d, "loss": l, "estimator": e, "seed": s}
                for e, d, l, s in itertools.product(self.estimators, self.delays, self.losses, self.seeds)]

    def scenario_doc(self, point: dict, engine: str) -> dict:
        """The base scenario with this point's faults, estimator and seed (a TOML-shaped dict)."""
        doc = override_doc(self.base.resolved(), {
            "run.duration": self.duration, "run.seed": point["seed"], "network.estimator": point["estimator"],
            "run.time_scale": self.zenoh_time_scale if engine == "zenoh" else None})
        doc["name"] = (f"{self.name}-d{_safe(point['delay'])}-l{_safe(point['loss'])}-{point['estimator']}"
                       f"-s{point['seed']}")
        if point["delay"] or point["loss"]:
            doc["faults"] = {"links": [{"from": a, "to": b, "delay": point["delay"],
                                        "jitter": self.jitter_fraction * point["delay"], "loss": point["loss"]}
                                       for a, b in self.links]}
        else:
            doc.pop("faults", None)
        return doc


def _safe(x: float) -> str:
    """A number as a run-id chunk (``1e+06`` has a ``+``, which a run id may not)."""
    return f"{x:.10g}".replace("+", "")


def load_sweep(path: str | Path) -> Sweep:
    """Parse and validate a sweep file; errors are :class:`ScenarioError` naming file and key."""
    from deploy.catalog import load

    path = Path(path)
    data = read_toml(path)

    def fail(key, msg):
        raise ScenarioError(path, key, msg)

    known = {"name", "base", "seeds", "estimators", "traces", "grid", "links", "run", "zenoh"}
    for k in data:
        if k not in known:
            fail(k, f"unknown key (expected one of: {', '.join(sorted(known))})")
    for k in ("name", "base", "grid"):
        if k not in data:
            fail(k, "missing required key")
    name = data["name"]
    if not isinstance(name, str) or not name:
        fail("name", f"expected a non-empty string, got {name!r}")
    try:
        check_run_id(name)
    except ValueError:
        fail("name", f"expected letters, digits, '_', '.' or '-' (it names the runs), got {name!r}")
    base_ref = data["base"]
    if not isinstance(base_ref, str):
        fail("base", f"expected a scenario name or path, got {base_ref!r}")
    rel = path.parent / base_ref
    base = load(str(rel) if rel.exists() else base_ref)

    def numbers(key, where, v, lo, hi, what):
        if not (isinstance(v, list) and v and all(isinstance(e, (int, float)) and not isinstance(e, bool)
                                                    and math.isfinite(e) for e in v)):
            fail(key, f"expected a non-empty list of numbers, got {v!r}")
        for e in v:
            if not lo <= e <= hi:
                fail(key, f"expected {what}, got {e:g}")
        return tuple(float(e) for e in v)

    grid = data["grid"]
    if not isinstance(grid, dict):
        fail("grid", "expected a [grid] table")
    for k in grid:
        if k not in ("delay", "loss"):
            fail(f"grid.{k}", "unknown key (expected one of: delay, loss)")
    delays = numbers("grid.delay", "grid", grid.get("delay", [0.0]), 0.0, math.inf, "a delay >= 0 (simulated s)")
    losses = numbers("grid.loss", "grid", grid.get("loss", [0.0]), 0.0, 1.0, "a probability in [0, 1]")

    seeds = data.get("seeds", [base.run.seed])
    if not (isinstance(seeds, list) and seeds and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                                      for s in seeds)):
        fail("seeds", f"expected a non-empty list of integers >= 0, got {seeds!r}")
    estimators = data.get("estimators", [base.estimator])
    if not (isinstance(estimators, list) and estimators and all(e in ESTIMATORS for e in estimators)):
        fail("estimators", f"expected a list of {', '.join(map(repr, ESTIMATORS))}, got {estimators!r}")
    traces = data.get("traces", False)
    if not isinstance(traces, bool):
        fail("traces", f"expected true or false, got {traces!r}")

    links_t = data.get("links", {})
    if not isinstance(links_t, dict):
        fail("links", "expected a [links] table")
    for k in links_t:
        if k not in ("between", "jitter_fraction"):
            fail(f"links.{k}", "unknown key (expected one of: between, jitter_fraction)")
    between = links_t.get("between", "agents")
    if between == "agents":
        pairs = AGENT_LINKS
    elif isinstance(between, list) and between and all(isinstance(p, list) and len(p) == 2 for p in between):
        pairs = between
        for a, b in pairs:
            if a not in LINK_ENDS + ("*",) or b not in LINK_ENDS + ("*",) or a == b:
                fail("links.between", f"expected [from, to] pairs of different roles ({', '.join(LINK_ENDS)}, *), got {[a, b]!r}")
    else:
        fail("links.between", f'expected "agents" or a list of [from, to] pairs, got {between!r}')
    jitter = links_t.get("jitter_fraction", 0.0)
    if isinstance(jitter, bool) or not isinstance(jitter, (int, float)) or not (math.isfinite(jitter) and 0 <= jitter <= 1):
        fail("links.jitter_fraction", f"expected a number in [0, 1] (jitter as a fraction of the delay), got {jitter!r}")

    run_t = data.get("run", {})
    if not isinstance(run_t, dict) or set(run_t) - {"duration"}:
        fail("run", "expected a [run] table with at most: duration")
    duration = run_t.get("duration", base.run.duration)
    if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not duration > 0:
        fail("run.duration", f"expected a positive number (simulated s), got {duration!r}")
    zen = data.get("zenoh", {})
    if not isinstance(zen, dict) or set(zen) - {"time_scale"}:
        fail("zenoh", "expected a [zenoh] table with at most: time_scale")
    zts = zen.get("time_scale")
    if zts is not None and (isinstance(zts, bool) or not isinstance(zts, (int, float)) or not zts > 0):
        fail("zenoh.time_scale", f"expected a positive number, got {zts!r}")
    sweep = Sweep(str(path), name, base, tuple(seeds), tuple(estimators), delays, losses,
                  tuple((a, b) for a, b in pairs), float(jitter), float(duration),
                  None if zts is None else float(zts), traces)
    parse_scenario(sweep.scenario_doc(sweep.points()[-1], "inproc"), f"{path} (a grid point)")  # fails early
    return sweep


# -- one point ----------------------------------------------------------------------------------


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


def run_point(args: tuple) -> dict:
    """One grid point (in a worker process for ``--jobs``); a point that fails is recorded with
    ``status = "error: ..."``, never the end of the sweep."""
    t0 = time.perf_counter()
    try:
        return _run_point(args)
    except Exception as err:  # one bad point must not lose the others' results
        _doc, point = args[0], args[1]
        return {**point, "final_error_m": None, "time_to_1m_s": None, "peak_gradient_error": None,
                "median_gradient_error": None, "deadline_misses": None,
                "status": f"error: {type(err).__name__}: {err}", "wall_s": time.perf_counter() - t0}


def _run_point(args: tuple) -> dict:
    doc, point, engine, trace, bound, out_dir, secure = args
    scenario = parse_scenario(doc, f"<sweep point {doc['name']}>")
    t0 = time.perf_counter()
    if engine == "inproc":
        from agents.inproc import run_inproc
        from common import messages

        rows: list = []
        leader_reports = keys.report(doc["name"], roster.LEADER)

        def tap(key, payload, _t):
            if key == leader_reports:
                msg = messages.decode(payload)
                rows.extend(r for r in msg.steps if r.gx is not None)

        run = run_inproc(scenario, doc["name"], trace=Path(trace) if trace else None, tap=tap, bound=bound)
        a0 = run.agents[0]
        steps = np.array([k for k, _x, _y in a0.trajectory]) if a0.trajectory else np.zeros(1, int)
        leader = np.array([[x, y] for _k, x, y in a0.trajectory]) if a0.trajectory else scenario.initial[:1]
        result = {"final_error_m": run.final_error_m, "status": run.status,
                  "deadline_misses": int(sum(a.stats.deadline_misses for a in run.agents)),
                  "no_gradient_steps_leader": a0.stats.no_gradient_steps,
                  **_metrics(scenario, leader, steps, rows)}
    else:
        from common.io.review import review
        from deploy.launcher import Launcher, prepare

        run_dir = Path(out_dir) / "runs" / doc["name"]
        sc, path = prepare(scenario, run_dir)
        summary = Launcher(sc, path, run_dir, log=lambda _m: None, secure=secure).run().summary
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
        out.update(delivered_fraction=delivered / max(1, delivered + sum(v["lost"] for v in ours.values())),
                   delay_p50_s=float(np.median([v["delay_p50_s"] for v in ours.values()])),
                   delay_p99_s=max(v["delay_p99_s"] for v in ours.values()))
    if netem:
        pk = [v for k, v in netem.get("links", {}).items() if all(roster.is_agent(r) for r in k.split("->"))]
        if pk:
            out["packet_loss_fraction"] = sum(v["lost"] + v["partitioned"] for v in pk) / max(1, sum(v["packets"] for v in pk))
    return out


# -- the sweep ------------------------------------------------------------------------------------


def run_sweep(sweep: Sweep, engine: str = "inproc", jobs: int = 1, out: Path | None = None,
              progress=None, clock: str | None = None, emulation: str | None = None,
              transport: str | None = None, congestion: str | None = None, secure: bool = True) -> dict:
    """Run every point; write ``results.csv``, ``results.json`` and the plots into ``out``.
    ``clock``: the Zenoh engine's (default: the base scenario's, lockstep unless it says wall).
    ``emulation``/``transport``: the Zenoh engine's ``[network]`` keys; packet emulation runs on
    the wall clock in real time (time_scale 1)."""
    from common import ideal
    from common.theory import bound_of
    from deploy.launcher import run_id_for

    out = out or Path("runs") / f"sweep-{run_id_for(sweep.name)}"
    out.mkdir(parents=True, exist_ok=True)
    base = parse_scenario(sweep.scenario_doc({"delay": 0.0, "loss": 0.0, "estimator": sweep.estimators[0],
                                              "seed": sweep.seeds[0]}, engine), sweep.path)
    ref = ideal.simulate(base)
    bound = bound_of(base)
    points = sweep.points()
    tasks = []
    for n, p in enumerate(points):
        doc = sweep.scenario_doc(p, engine)
        if engine == "zenoh" and clock is not None:
            doc["run"]["clock"] = clock
        if engine == "zenoh" and (emulation or transport or congestion):
            net = doc.setdefault("network", {})
            net.update({k: v for k, v in (("emulation", emulation), ("transport", transport),
                                          ("congestion", congestion)) if v})
            if net.get("emulation") == "packet":
                doc["run"].update(clock=clock or "wall", time_scale=1.0)
        trace = str(out / "traces" / f"{doc['name']}.mcap") if sweep.traces else None
        if trace:
            (out / "traces").mkdir(exist_ok=True)
        tasks.append((doc, p, engine, trace, bound, str(out), secure))
    results: list[dict] = []
    t0 = time.perf_counter()
    report = progress or (lambda done, total, elapsed, r: None)
    if jobs > 1:
        import concurrent.futures
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")  # never fork (Zenoh, and threads)
        with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            futures = [pool.submit(run_point, t) for t in tasks]
            for f in concurrent.futures.as_completed(futures):
                results.append(f.result())
                report(len(results), len(tasks), time.perf_counter() - t0, results[-1])
    else:
        for t in tasks:
            results.append(run_point(t))
            report(len(results), len(tasks), time.perf_counter() - t0, results[-1])
    wall = time.perf_counter() - t0
    order = {tuple(p.values()): n for n, p in enumerate(points)}
    results.sort(key=lambda r: order[(r["delay"], r["loss"], r["estimator"], r["seed"])])
    summary = {
        "sweep": sweep.name,
        "file": sweep.path,
        "engine": engine,
        "clock": ("virtual" if engine == "inproc"
                  else clock or ("wall" if emulation == "packet" else sweep.base.run.clock)),
        **({"emulation": emulation or sweep.base.emulation, "transport": transport or sweep.base.transport,
            "congestion": congestion or sweep.base.congestion} if engine == "zenoh" else {}),
        "jobs": jobs,
        "runs": len(results),
        "duration_s": sweep.duration,
        "links": [list(l) for l in sweep.links],
        "jitter_fraction": sweep.jitter_fraction,
        "wall_s": wall,
        "simulated_s_per_wall_s": len(results) * sweep.duration / wall,
        "ideal": {"final_error_m": float(ref.error[-1]), "time_to_1m_s": ref.time_to_within[1.0]},
        "bound": bound,
        "out": str(out),
        "results": results,
    }
    (out / "results.json").write_text(json.dumps(summary, indent=2))
    fields = ["delay", "loss", "estimator", "seed", "final_error_m", "time_to_1m_s", "peak_gradient_error",
              "median_gradient_error", "no_gradient_steps_leader", "deadline_misses", "delivered_fraction",
              "delay_p50_s", "delay_p99_s", "packet_loss_fraction", "status", "wall_s"]
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(results)
    from common.io.plotting import plot_sweep

    summary["plots"] = [str(p) for p in plot_sweep(summary, out)]
    (out / "results.json").write_text(json.dumps(summary, indent=2))
    return summary


def progress_printer(stream=sys.stderr):
    """A progress line with an ETA: rewritten in place on a terminal, one line per run otherwise."""
    tty = stream.isatty()

    def show(done: int, total: int, elapsed: float, r: dict) -> None:
        eta = elapsed / done * (total - done)
        bar = "#" * int(30 * done / total)
        err = f"{r['final_error_m']:.3g} m" if r.get("final_error_m") is not None else "-"
        line = (f"[{bar:<30s}] {done}/{total} {elapsed:5.1f} s, ETA {eta:5.1f} s | delay {r['delay']:g} loss "
                f"{r['loss']:g} {r['estimator']} seed {r['seed']}: final error {err}")
        stream.write(("\r" + line + " " * 8) if tty else line + "\n")
        if tty and done == total:
            stream.write("\n")
        stream.flush()

    return show
