"""``triseek sweep SWEEP.toml``: the degradation study -- a grid of link faults x any scenario keys
x estimators x seeds, each point one run (in-process by default, on a Dask cluster with
``--cluster``, real processes with ``--engine zenoh``), compared with the ideal system and the
LMI bound.

A sweep file (format in README, *Sweeps*; ``deploy/sweeps/delay-loss.toml`` is shipped)::

    name = "delay-loss"
    base = "paper-field1"            # a shipped scenario or a path relative to this file
    seeds = [1, 2, 3]
    estimators = ["latest", "aligned"]
    traces = false                    # a trace per run (in DIR/traces/)
    [grid]
    delay = [0.0, 2.0, 5.0, 10.0, 20.0]   # simulated s, on every link of [links]
    loss = [0.0, 0.3, 0.5, 0.7, 0.9]      # Bernoulli probability
    "network.min_sine" = [0.0, 0.3]       # any scenario key, dotted (quoted: one TOML key)
    [grid.gains]                          # or as a nested table: the axis gains.k1
    k1 = [0.05, 0.1]
    [links]
    between = "agents"   # the six agent-to-agent links; or a list of [from, to] pairs
    jitter_fraction = 0.1  # jitter = this x delay (0 by default): delay 10 s -> 10 +- 1 s
    [run]
    duration = 500.0     # optional: override the base scenario's
    [zenoh]
    time_scale = 10.0    # optional: the time_scale of --engine zenoh --clock wall runs
"""

from __future__ import annotations

import copy
import csv
import hashlib
import itertools
import json
import math
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import keys, roster
from common.roster import AGENTS, LINK_ENDS
from common.keys import check_run_id
from common.scenario import ESTIMATORS, NAME_MAX, Scenario, ScenarioError, override_doc, parse_scenario, read_toml

AGENT_LINKS = [[a, b] for a in AGENTS for b in AGENTS if a != b]
WITHIN_M = 1.0


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file. The axes are ``delay`` and ``loss`` (link faults on ``links``),
    ``estimator`` (the scenario key ``network.estimator``) and ``extra``: any other scenario
    keys, dotted, each with its values as written in the file.

    ``columns`` is the axes' order in every result row and table: the grid's keys in file order,
    ``delay``/``loss`` first when the grid does not give them (one value, 0), the top-level
    ``estimators`` last. Points nest in that order, seeds innermost, except that top-level
    ``estimators`` are outermost (``estimator_outer``), as sweeps always ran."""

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
    extra: tuple[tuple[str, tuple], ...] = ()
    columns: tuple[str, ...] = ("delay", "loss", "estimator")
    estimator_outer: bool = True

    def axes(self) -> dict[str, tuple]:
        """Each axis's values, in :attr:`columns` order."""
        values = {"delay": self.delays, "loss": self.losses, "estimator": self.estimators, **dict(self.extra)}
        return {c: values[c] for c in self.columns}

    def points(self) -> list[dict]:
        """Every point as ``{axis: value, ..., "seed": s}`` (keys in :attr:`columns` order)."""
        axes = self.axes()
        nesting = ([ESTIMATOR] + [c for c in self.columns if c != ESTIMATOR] if self.estimator_outer
                   else list(self.columns))
        return [{**{c: combo[nesting.index(c)] for c in self.columns}, "seed": seed}
                for *combo, seed in itertools.product(*(axes[c] for c in nesting), self.seeds)]

    def scenario_doc(self, point: dict, engine: str) -> dict:
        """The base scenario with this point's faults, estimator, other axes and seed (a TOML-shaped dict)."""
        doc = override_doc(self.base.resolved(), {
            "run.duration": self.duration, "run.seed": point["seed"], "network.estimator": point["estimator"],
            "run.time_scale": self.zenoh_time_scale if engine == "zenoh" else None})
        given = {key: copy.deepcopy(point[key]) for key, _values in self.extra if key in point}
        if any(k.split(".")[0] in ("formation", "initial") for k in given):
            # resolved() pins the formation as oriented for the base's initial positions; a point
            # that moves either orients it again, as the file says
            doc["formation"] = {"r1": self.base.formation_as_given[0].tolist(),
                                "r2": self.base.formation_as_given[1].tolist(), "orientation": self.base.orientation}
        override_doc(doc, given)
        doc["name"] = _fit_name(f"{self.name}-d{_safe(point['delay'])}-l{_safe(point['loss'])}-{point['estimator']}"
                                + "".join(f"-{self._chunk(k, point[k])}" for k in given), f"-s{point['seed']}")
        if point["delay"] or point["loss"]:
            doc["faults"] = {"links": [{"from": a, "to": b, "delay": point["delay"],
                                        "jitter": self.jitter_fraction * point["delay"], "loss": point["loss"]}
                                       for a, b in self.links]}
        else:
            doc.pop("faults", None)
        return doc

    def _chunk(self, key: str, value) -> str:
        """``key = value`` as a run-id chunk (``k1_0.05``); by the value's index when two of the
        axis's values would read the same."""
        values = dict(self.extra)[key]
        short = key.rsplit(".", 1)[-1]
        chunks = [_value_chunk(v) for v in values]
        if len(set(chunks)) == len(chunks):
            return f"{short}_{_value_chunk(value)}"
        return f"{short}_v{values.index(value)}"


ESTIMATOR = "estimator"
FAULT_AXES = ("delay", "loss")
NOT_AN_AXIS = {"name": "the runs are named by the sweep", "run.seed": "give the seeds as seeds = [...]",
               "faults": "link faults are the delay and loss axes on [links]"}


def _fit_name(stem: str, tail: str) -> str:
    """``stem + tail`` as a run id of at most NAME_MAX characters: a stem too long for it (a sweep
    of many axes) is cut and given 8 hex digits of its hash, so distinct points keep distinct names."""
    if len(stem) + len(tail) <= NAME_MAX:
        return stem + tail
    digest = hashlib.sha256(stem.encode()).hexdigest()[:8]
    return f"{stem[:NAME_MAX - len(tail) - 9]}-{digest}{tail}"


def _safe(x: float) -> str:
    """A number as a run-id chunk (``1e+06`` has a ``+``, which a run id may not)."""
    return f"{x:.10g}".replace("+", "")


def _value_chunk(v) -> str:
    """Any TOML value as run-id characters."""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, (int, float)):
        return _safe(v)
    if isinstance(v, list):
        return "_".join(_value_chunk(e) for e in v)
    return re.sub(r"[^A-Za-z0-9_.-]", "_", str(v)) or "_"


def _flatten(table: dict, prefix: str = "") -> list[tuple[str, object]]:
    """``[grid]``'s entries as ``(dotted key, values)``: a nested table (``[grid.network]``, or an
    unquoted dotted key) is its keys under its name."""
    out = []
    for k, v in table.items():
        if isinstance(v, dict):
            out.extend(_flatten(v, f"{prefix}{k}."))
        else:
            out.append((f"{prefix}{k}", v))
    return out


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
    entries = _flatten(grid)
    if not entries:
        fail("grid", "expected at least one axis (delay, loss or a dotted scenario key)")
    names = []
    extra = []
    for key, values in entries:
        column = ESTIMATOR if key == "network.estimator" else key
        if column in names:
            fail(f"grid.{key}", "given twice")
        if key in FAULT_AXES:
            names.append(key)
            continue
        if "." not in key:
            fail(f"grid.{key}", "unknown key (expected delay, loss or a scenario key in dotted form, quoted: "
                                '"network.min_sine" = [...])')
        why = NOT_AN_AXIS.get(key) or NOT_AN_AXIS.get(key.split(".")[0])
        if why:
            fail(f"grid.{key}", f"not a sweep axis ({why})")
        if not isinstance(values, list) or not values:
            fail(f"grid.{key}", f"expected a non-empty list of values, got {values!r}")
        if any(values[i] == values[j] for i in range(len(values)) for j in range(i)):
            fail(f"grid.{key}", f"expected distinct values, got {values!r}")
        names.append(column)
        if column != ESTIMATOR:
            extra.append((key, tuple(values)))
    delays = numbers("grid.delay", "grid", grid.get("delay", [0.0]), 0.0, math.inf, "a delay >= 0 (simulated s)")
    losses = numbers("grid.loss", "grid", grid.get("loss", [0.0]), 0.0, 1.0, "a probability in [0, 1]")
    for key, values in (("delay", delays), ("loss", losses)):
        if len(set(values)) != len(values):
            fail(f"grid.{key}", f"expected distinct values, got {list(values)!r}")
    columns = [a for a in FAULT_AXES if a not in names] + names

    seeds = data.get("seeds", [base.run.seed])
    if not (isinstance(seeds, list) and seeds and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                                      for s in seeds)):
        fail("seeds", f"expected a non-empty list of integers >= 0, got {seeds!r}")
    in_grid = ESTIMATOR in columns
    if in_grid and "estimators" in data:
        fail("estimators", "given twice: as estimators and as grid.network.estimator (keep one)")
    estimators = next(v for k, v in entries if k == "network.estimator") if in_grid else data.get("estimators", [base.estimator])
    if not (isinstance(estimators, list) and estimators and all(e in ESTIMATORS for e in estimators)):
        fail("grid.network.estimator" if in_grid else "estimators",
             f"expected a list of {', '.join(map(repr, ESTIMATORS))}, got {estimators!r}")
    if not in_grid:
        columns.append(ESTIMATOR)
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
                  None if zts is None else float(zts), traces, tuple(extra), tuple(columns), not in_grid)
    _check_axes(sweep, {k: k for k, _v in entries} | {ESTIMATOR: "network.estimator" if in_grid else ""})
    parse_scenario(sweep.scenario_doc(sweep.points()[-1], "inproc"), f"{path} (a grid point)")  # fails early
    return sweep


def _check_axes(sweep: Sweep, keys: dict[str, str]) -> None:
    """Every value of every axis in a scenario that parses: the base scenario with that value (and
    the first delay, loss and estimator), not the whole product; a bad one is a
    :class:`ScenarioError` naming the grid key."""
    axes = sweep.axes()
    first = {c: axes[c][0] for c in ("delay", "loss", ESTIMATOR)}
    for column, values in axes.items():
        for value in values:
            doc = sweep.scenario_doc({**first, column: value, "seed": sweep.seeds[0]}, "inproc")
            try:
                parse_scenario(doc, "<point>")
            except ScenarioError as err:
                what = str(err).removeprefix("<point>: ")
                where = f"grid.{keys[column]}" if keys.get(column) else "estimators"
                raise ScenarioError(sweep.path, where, f"{value!r} makes a bad scenario: {what}") from None
    for point in (sweep.points()[0], sweep.points()[-1]):
        try:
            check_run_id(sweep.scenario_doc(point, "inproc")["name"])
        except ValueError as err:
            raise ScenarioError(sweep.path, "grid", f"the points' run names: {err}") from None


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


def arithmetic() -> dict:
    """Which floating-point results this machine gives, as a fingerprint, with the CPU and numpy.

    A run under faults carries a change in the last bit of one ``exp`` into a final error that
    differs by percent (measured: the delay-loss sweep re-run on another CPU matched its committed
    final errors to 1e-9 in 61 of 150 rows; glibc's FMA and non-FMA ``exp`` alone move a lossy
    run's final error by 3 %). So committed rows are reproduced bit for bit only where this
    fingerprint is the same: libm's and numpy's ``exp``, ``log``, trigonometry and a small solve
    over fixed inputs (tests/reference.py)."""
    import platform

    import numpy as np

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
        return _error_row(args[1], err, time.perf_counter() - t0)


def _error_row(point: dict, err: BaseException, wall: float | None) -> dict:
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

        from common.settling import final_window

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
                  **final_window(run.positions, steps_of, scenario.source, scenario.formation, scenario.run.dt)}
    else:
        from common.io.review import review
        from deploy.run.launcher import Launcher, prepare

        run_dir = Path(out_dir) / "runs" / doc["name"]
        sc, path = prepare(scenario, run_dir, secure=secure)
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


def sweep_tasks(sweep: Sweep, out: Path, engine: str = "inproc", clock: str | None = None,
                emulation: str | None = None, transport: str | None = None, congestion: str | None = None,
                secure: bool = True) -> tuple[list[dict], list[tuple], dict[str, dict]]:
    """The points, each one's :func:`run_point` argument, and the ideal run and bound of each
    distinct scenario the non-fault axes make (by :func:`_combo_key`)."""
    from common import ideal
    from common.theory import bound_of

    points = sweep.points()
    references: dict[str, dict] = {}
    by_dynamics: dict[str, dict] = {}
    for p in points:
        combo = _combo_key(sweep, p)
        if combo not in references:
            sc = parse_scenario(sweep.scenario_doc({**p, "delay": 0.0, "loss": 0.0, "seed": sweep.seeds[0]}, engine),
                                sweep.path)
            dyn = _dynamics_key(sc)
            if dyn not in by_dynamics:
                ref = ideal.simulate(sc)
                by_dynamics[dyn] = {"final_error_m": float(ref.error[-1]), "time_to_1m_s": ref.time_to_within[1.0],
                                    "bound": bound_of(sc)}
            references[combo] = {**{k: p[k] for k, _v in sweep.extra}, **by_dynamics[dyn]}
    tasks = []
    for p in points:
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
        tasks.append((doc, p, engine, trace, references[_combo_key(sweep, p)]["bound"], str(out), secure))
    return points, tasks, references


def run_sweep(sweep: Sweep, engine: str = "inproc", jobs: int = 1, out: Path | None = None,
              progress=None, clock: str | None = None, emulation: str | None = None,
              transport: str | None = None, congestion: str | None = None, secure: bool = True,
              cluster: str | None = None, cluster_timeout: float | None = None) -> dict:
    """Run every point; write ``results.csv``, ``cells.csv`` (:mod:`deploy.study.stats`),
    ``results.json`` and the plots into ``out``.
    ``clock``: the Zenoh engine's (default: the base scenario's, lockstep unless it says wall).
    ``emulation``/``transport``: the Zenoh engine's ``[network]`` keys; packet emulation runs on
    the wall clock in real time (time_scale 1). ``cluster``: run the points on a Dask scheduler
    at this address, or ``"local"`` (:func:`run_on_cluster`) -- the same rows, but ``wall_s``."""
    from deploy.run.launcher import run_id_for

    out = out or Path("runs") / f"sweep-{run_id_for(sweep.name)}"
    out.mkdir(parents=True, exist_ok=True)
    points, tasks, references = sweep_tasks(sweep, out, engine, clock=clock, emulation=emulation,
                                            transport=transport, congestion=congestion, secure=secure)
    t0 = time.perf_counter()
    report = progress or (lambda done, total, elapsed, r: None)
    results: list[dict | None] = [None] * len(tasks)

    def done(n: int, row: dict) -> None:
        results[n] = row
        report(sum(r is not None for r in results), len(tasks), time.perf_counter() - t0, row)

    if cluster is not None:
        run_on_cluster(tasks, cluster, jobs, done, timeout=cluster_timeout)
    elif jobs > 1:
        import concurrent.futures
        import multiprocessing

        from common.io.proc import die_with

        ctx = multiprocessing.get_context("spawn")  # never fork (Zenoh, and threads)
        # a sweep killed by a signal must not leave its workers running its points on
        with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=die_with,
                                                    initargs=(os.getpid(),)) as pool:
            futures = {pool.submit(run_point, t): n for n, t in enumerate(tasks)}
            for f in concurrent.futures.as_completed(futures):
                done(futures[f], f.result())
    else:
        for n, t in enumerate(tasks):
            done(n, run_point(t))
    wall = time.perf_counter() - t0
    first = references[_combo_key(sweep, points[0])]
    summary = {
        "sweep": sweep.name,
        "file": sweep.path,
        "engine": engine,
        "clock": ("virtual" if engine == "inproc"
                  else clock or ("wall" if emulation == "packet" else sweep.base.run.clock)),
        **({"emulation": emulation or sweep.base.emulation, "transport": transport or sweep.base.transport,
            "congestion": congestion or sweep.base.congestion} if engine == "zenoh" else {}),
        "jobs": jobs,
        **({"cluster": cluster} if cluster is not None else {}),
        "runs": len(results),
        "duration_s": sweep.duration,
        "links": [list(l) for l in sweep.links],
        "jitter_fraction": sweep.jitter_fraction,
        "wall_s": wall,
        "simulated_s_per_wall_s": len(results) * sweep.duration / wall,
        "arithmetic": arithmetic(),
        "axes": list(sweep.columns),
        "ideal": {"final_error_m": first["final_error_m"], "time_to_1m_s": first["time_to_1m_s"]},
        "bound": first["bound"],
        "references": [{k: v for k, v in r.items() if k != "bound"} | {"bound_m": r["bound"].get("bound_m")}
                       for r in references.values()],
        "out": str(out),
        "results": results,
    }
    (out / "results.json").write_text(json.dumps(summary, indent=2))
    fields = [*sweep.columns, "seed", *METRICS]
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(results)
    from common.io.plotting import plot_sweep, plot_sweep_bands
    from deploy.study.stats import cells, write_cells_csv

    summary["cells"] = cells(summary)
    write_cells_csv(summary, summary["cells"], out / "cells.csv")
    summary["plots"] = [str(p) for p in plot_sweep(summary, out) + plot_sweep_bands(summary, out)]
    (out / "results.json").write_text(json.dumps(summary, indent=2))
    return summary


CLUSTER_RESUBMITS = 3  # a point whose worker died more often than the scheduler allows is sent again this often


def run_on_cluster(tasks: list[tuple], address: str, jobs: int, done, timeout: float | None = None) -> None:
    """:func:`run_point` for every task on a Dask distributed scheduler at ``address``
    (``tcp://host:8786``), or on a :class:`~dask.distributed.LocalCluster` of ``jobs`` worker
    processes (one thread each, on 127.0.0.1, closed after) for ``"local"``; ``done(n, row)`` as
    each point ends, in the order they end.

    A worker lost mid-run: the scheduler runs its points again elsewhere (up to its
    ``distributed.scheduler.allowed-failures``); a point that still comes back ``KilledWorker``
    or cancelled is submitted again, at most :data:`CLUSTER_RESUBMITS` times, then recorded as
    an error row. Worker processes are spawned, never forked (``multiprocessing-method``).
    ``timeout``: wall seconds for all the points (``TimeoutError`` past it; ``None``: no limit)."""
    import dask
    from dask.distributed import Client, KilledWorker, LocalCluster, as_completed
    from distributed.client import FutureCancelledError

    with dask.config.set({"distributed.worker.multiprocessing-method": "spawn"}):
        local = (LocalCluster(n_workers=jobs, processes=True, threads_per_worker=1, host="127.0.0.1",
                              dashboard_address=None, protocol="tcp")
                 if address == "local" else None)
        try:
            with Client(local if local is not None else address) as client:
                futures = {client.submit(run_point, t, pure=False): n for n, t in enumerate(tasks)}
                tries = dict.fromkeys(futures.values(), 0)
                pending = as_completed(futures, timeout=timeout)
                for future in pending:
                    n = futures.pop(future)
                    try:
                        row = future.result()
                    except (KilledWorker, FutureCancelledError) as err:
                        if tries[n] < CLUSTER_RESUBMITS:
                            tries[n] += 1
                            again = client.submit(run_point, tasks[n], pure=False)
                            futures[again] = n
                            pending.add(again)
                            continue
                        row = _error_row(tasks[n][1], err, None)
                    done(n, row)
        finally:
            if local is not None:
                local.close()


def _combo_key(sweep: Sweep, point: dict) -> str:
    """The point's values of the axes other than delay, loss, estimator and seed (one scenario)."""
    return json.dumps([point[k] for k, _v in sweep.extra])


def _dynamics_key(scenario: Scenario) -> str:
    """What the ideal closed loop and the LMI read of a scenario: two scenarios with the same key
    have the same ideal run and bound."""
    return json.dumps([[(t.amplitude, list(t.center), np.asarray(t.q).tolist()) for t in scenario.field.terms],
                       scenario.source.tolist(), [scenario.gains.k0, scenario.gains.k1, scenario.gains.k2],
                       scenario.formation.tolist(), scenario.initial.tolist(), scenario.run.duration, scenario.run.dt])


def point_label(row: dict) -> str:
    """A point in words: ``delay 5 loss 0.3 latest gains.k1=0.1 seed 2``."""
    extra = "".join(f" {k}={v}" for k, v in row.items() if "." in k and k not in METRICS)
    return f"delay {row['delay']:g} loss {row['loss']:g} {row['estimator']}{extra} seed {row['seed']}"


METRICS = ("final_error_m", "time_to_1m_s", "peak_gradient_error", "median_gradient_error",
           "no_gradient_steps_leader", "deadline_misses", "delivered_fraction", "delay_p50_s", "delay_p99_s",
           "packet_loss_fraction", "info_age_final_s", "speed_final_mps", "formation_error_final_m",
           "no_gradient_final_steps", "unmeasured_final_steps", "max_error_final_m", "status", "wall_s")


def progress_printer(stream=sys.stderr):
    """A progress line with an ETA: rewritten in place on a terminal, one line per run otherwise."""
    tty = stream.isatty()

    def show(done: int, total: int, elapsed: float, r: dict) -> None:
        eta = elapsed / done * (total - done)
        bar = "#" * int(30 * done / total)
        err = f"{r['final_error_m']:.3g} m" if r.get("final_error_m") is not None else "-"
        line = f"[{bar:<30s}] {done}/{total} {elapsed:5.1f} s, ETA {eta:5.1f} s | {point_label(r)}: final error {err}"
        stream.write(("\r" + line + " " * 8) if tty else line + "\n")
        if tty and done == total:
            stream.write("\n")
        stream.flush()

    return show
