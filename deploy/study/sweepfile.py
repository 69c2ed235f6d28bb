"""The sweep file: :class:`Sweep` and :func:`load_sweep`, which validates it.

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
    "formation.scale" = [0.9, 1.0, 1.1]   # the formation and the followers' start offsets, scaled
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
import hashlib
import itertools
import math
import re
from dataclasses import dataclass
from pathlib import Path

from common.roster import AGENTS, LINK_ENDS
from common.keys import check_run_id
from common.scenario import ESTIMATORS, NAME_MAX, Scenario, ScenarioError, override_doc, parse_scenario, read_toml

AGENT_LINKS = [[a, b] for a in AGENTS for b in AGENTS if a != b]
#: The most points a sweep file may ask for unless forced (``triseek sweep --force``): beyond it a
#: mistyped axis would hold the machine for hours; counted from the lists' lengths before any
#: point is built.
MAX_POINTS = 10_000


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
        scale = given.pop(SCALE, None)
        if scale is not None:  # the formation's rows as written, and where the followers start from the leader
            x0 = self.base.initial[0]
            given.setdefault("formation.r1", (scale * self.base.formation_as_given[0]).tolist())
            given.setdefault("formation.r2", (scale * self.base.formation_as_given[1]).tolist())
            for i in (1, 2):
                given.setdefault(f"initial.x{i}", (x0 + scale * (self.base.initial[i] - x0)).tolist())
        if any(k.split(".")[0] in ("formation", "initial") for k in given):
            # resolved() pins the formation as oriented for the base's initial positions; a point
            # that moves either orients it again, as the file says
            doc["formation"] = {"r1": self.base.formation_as_given[0].tolist(),
                                "r2": self.base.formation_as_given[1].tolist(), "orientation": self.base.orientation}
        override_doc(doc, given)
        doc["name"] = _fit_name(f"{self.name}-d{_safe(point['delay'])}-l{_safe(point['loss'])}-{point['estimator']}"
                                + "".join(f"-{self._chunk(k, point[k])}" for k, _values in self.extra if k in point),
                                f"-s{point['seed']}")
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
#: The one axis that is no scenario key: a factor on the base's formation (its rows as written)
#: and on its followers' start offsets from the leader, together -- the formation's size, with
#: its shape and the robots' start in it kept.
SCALE = "formation.scale"
SCALE_RANGE = (1e-3, 1e3)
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


def load_sweep(path: str | Path, max_points: int | None = MAX_POINTS) -> Sweep:
    """Parse and validate a sweep file; errors are :class:`ScenarioError` naming file and key.
    A file asking for more than ``max_points`` points (``None``: no limit) is refused before any
    point is built or checked."""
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
    sizes = _sizes_as_written(entries, data)
    if max_points is not None and math.prod(sizes.values()) > max_points:
        fail("grid", f"{math.prod(sizes.values())} points ({' x '.join(f'{n} {k}' for k, n in sizes.items())}), "
                     f"more than the limit of {max_points} (triseek sweep --force runs it anyway)")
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
        if key == SCALE:
            numbers(f"grid.{key}", "grid", values, *SCALE_RANGE, f"a factor in [{SCALE_RANGE[0]:g}, {SCALE_RANGE[1]:g}]")
            if any(k in ("formation.r1", "formation.r2", "initial.x0", "initial.x1", "initial.x2") for k, _v in entries):
                fail(f"grid.{key}", "scales formation.r1, r2 and initial.x1, x2 about the base's x0, which the grid "
                                    "also gives: keep one")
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
    points = sweep.points()
    _check_axes(sweep, {k: k for k, _v in entries} | {ESTIMATOR: "network.estimator" if in_grid else ""},
                (points[0], points[-1]))
    parse_scenario(sweep.scenario_doc(points[-1], "inproc"), f"{path} (a grid point)")  # fails early
    return sweep


def _sizes_as_written(entries: list[tuple[str, object]], data: dict) -> dict[str, int]:
    """How many values each axis and the seeds have, from the lengths of the file's lists alone (a
    value that is not a list counts once: it is refused later); their product is the number of
    points of a valid file, whose lists must hold distinct values."""
    def size(v) -> int:
        return len(v) if isinstance(v, list) else 1

    sizes = {key: size(v) for key, v in entries}
    if "network.estimator" not in sizes:
        sizes["estimators"] = size(data.get("estimators"))
    sizes["seeds"] = size(data.get("seeds"))
    return sizes


def _check_axes(sweep: Sweep, keys: dict[str, str], ends: tuple[dict, dict]) -> None:
    """Every value of every axis in a scenario that parses: the base scenario with that value (and
    the first delay, loss and estimator), not the whole product, and the run names of ``ends``
    (the first and last points) valid; a bad one is a :class:`ScenarioError` naming the grid key."""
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
    for point in ends:
        try:
            check_run_id(sweep.scenario_doc(point, "inproc")["name"])
        except ValueError as err:
            raise ScenarioError(sweep.path, "grid", f"the points' run names: {err}") from None

