"""Scenario files: TOML in, a validated frozen :class:`Scenario` out.

The format is a public contract documented in README.md. Every error raised while loading is a
:class:`ScenarioError` whose message names the file, the key and what was expected, so the
command line can print it as one line and exit with code 2.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from common.field import GaussianField, GaussianTerm
from common.faults import FaultPlan, parse_faults
from common.formation import cross2, orient_assumption2, sine_between
from common.law import Gains
from common.roster import GRADIENT_MODES

#: |sin| of the angle between two vectors below which they count as parallel / collinear.
PARALLEL_SINE = 1e-6
#: How far (m) a declared source may be from the maximum that Newton's method polishes it to.
SOURCE_TOLERANCE_M = 1e-6

ORIENTATIONS = ("assumption2", "as_given")
ESTIMATORS = ("latest", "aligned")
#: ``[run] clock``: virtual time agreed over Zenoh (exact whatever the host does), or the wall
#: scaled by ``time_scale`` (real-time emulation).
CLOCKS = ("lockstep", "wall")
#: ``[network] emulation``: where link faults are applied (deploy/emulator.py for "packet").
EMULATIONS = ("app", "packet")
TRANSPORTS = ("tcp", "udp")
#: ``[network] congestion``: what a put does when Zenoh's queue to a peer is full (a slow link).
CONGESTION = ("block", "drop")
#: A scenario's name: it names run folders and Zenoh key chunks, so one rule, checked at load time.
NAME_MAX = 64
NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,%d}" % (NAME_MAX - 1))
#: A scenario, fault or sweep file larger than this is refused unread.
MAX_FILE_BYTES = 1 << 20
#: Default ``[network] staleness``: neighbour data older than this (simulated s) is not used.
DEFAULT_STALENESS_S = 30.0


class ScenarioError(ValueError):
    """A scenario file is malformed; ``str(err)`` is ``"<file>: <key>: <what was expected>"``."""

    def __init__(self, file: str | Path, key: str, message: str):
        self.file, self.key = str(file), key
        super().__init__(f"{file}: {key}: {message}" if key else f"{file}: {message}")


@dataclass(frozen=True)
class RunSpec:
    """``[run]``: simulated duration and control period (s), wall-time scale, seed, and the clock
    of a distributed run (``time_scale`` only matters on the ``wall`` clock)."""

    duration: float
    dt: float
    time_scale: float
    seed: int
    clock: str = "lockstep"


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Arrays are read-only copies; see README for the file format.

    Attributes
    ----------
    formation : ``(2, 2)``
        :math:`r_1^*, r_2^*` as oriented for this run (``orientation`` applied).
    formation_as_given : ``(2, 2)``
        The rows as written in the file.
    initial : ``(3, 2)``
        Initial positions :math:`x_0(0), x_1(0), x_2(0)`, metres.
    source : ``(2,)``
        The field's maximiser :math:`x^*` (declared and checked, or found).
    """

    name: str
    path: str
    field: GaussianField
    source: np.ndarray
    source_declared: bool
    gains: Gains
    formation: np.ndarray
    formation_as_given: np.ndarray
    orientation: str
    mirrored: bool
    initial: np.ndarray
    run: RunSpec
    noise_std: float = 0.0
    gradient_mode: str = "local"
    estimator: str = "latest"
    staleness: float = DEFAULT_STALENESS_S
    min_sine: float = 0.0
    emulation: str = "app"
    transport: str = "tcp"
    congestion: str = "block"
    faults: FaultPlan = dc_field(default_factory=FaultPlan)
    raw: dict = dc_field(default_factory=dict, repr=False, compare=False)

    @property
    def assumption2_holds(self) -> bool:
        """Whether the formation as used satisfies Assumption 2 for the initial positions.

        Always true for ``orientation = "assumption2"``; with ``"as_given"`` Lemma 1 and the
        invertibility of ``R(t)`` are not guaranteed when it is false.
        """
        r0 = self.initial[1:] - self.initial[0]
        r1s, r2s = self.formation
        same_direction = abs(cross2(r1s, r0[0])) <= 1e-9 * np.linalg.norm(r1s) * np.linalg.norm(r0[0]) and r1s @ r0[0] > 0
        same_side = np.sign(cross2(r0[0], r2s)) == np.sign(cross2(r0[0], r0[1]))
        return bool(same_direction and same_side)

    def formation_for(self, initial: np.ndarray) -> np.ndarray:
        """The desired formation oriented for other initial positions ``(..., 3, 2)``, per ``orientation``."""
        initial = np.asarray(initial, dtype=float)
        if self.orientation == "assumption2":
            return orient_assumption2(self.formation_as_given, initial)[0]
        return np.broadcast_to(self.formation_as_given, initial.shape[:-2] + (2, 2)).copy()

    def resolved(self) -> dict[str, Any]:
        """The scenario as a TOML-shaped dict with the source and formation resolved."""
        return {
            "name": self.name,
            "field": {
                "source": self.source.tolist(),
                "noise": {"std": self.noise_std},
                "terms": [
                    {"amplitude": t.amplitude, "center": list(t.center), "q": [list(r) for r in t.q]}
                    for t in self.field.terms
                ],
            },
            "gains": {"k0": self.gains.k0, "k1": self.gains.k1, "k2": self.gains.k2},
            "formation": {
                "r1": self.formation[0].tolist(),
                "r2": self.formation[1].tolist(),
                "orientation": "as_given",
            },
            "initial": {f"x{i}": self.initial[i].tolist() for i in range(3)},
            "network": {"gradient": self.gradient_mode, "estimator": self.estimator, "staleness": self.staleness,
                        "min_sine": self.min_sine, "emulation": self.emulation, "transport": self.transport,
                        "congestion": self.congestion},
            **({"faults": self.faults.to_doc()} if not self.faults.empty else {}),
            "run": {
                "duration": self.run.duration,
                "dt": self.run.dt,
                "time_scale": self.run.time_scale,
                "seed": self.run.seed,
                "clock": self.run.clock,
            },
        }


def read_toml(path: str | Path) -> dict:
    """The TOML document in ``path``: the one reader of scenario, fault and sweep files. Raises
    :class:`ScenarioError` naming the file and what was wrong."""
    path = Path(path)
    try:
        if path.exists() and not path.is_file():  # a directory, a FIFO (reading one would block): never read
            raise ScenarioError(path, "", "not a regular file")
        if path.stat().st_size > MAX_FILE_BYTES:
            raise ScenarioError(path, "", f"larger than {MAX_FILE_BYTES // 1024} KiB: not a scenario")
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ScenarioError(path, "", f"cannot read: {err.strerror or err}") from None
    except UnicodeDecodeError as err:
        raise ScenarioError(path, "", f"not UTF-8 text (byte {err.start}): not a TOML file") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(path, "", f"not valid TOML: {err}") from None
    except RecursionError:
        raise ScenarioError(path, "", "not valid TOML: nested too deeply") from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file. Raises :class:`ScenarioError`."""
    return parse_scenario(read_toml(path), Path(path))


def parse_scenario(data: dict, path: str | Path = "<scenario>") -> Scenario:
    """Validate an already-parsed TOML document (``dict``) as a scenario."""
    r = _Reader(path)
    r.keys(data, "", required={"name", "field", "gains", "formation", "initial", "run"}, optional={"network", "faults"})
    name = r.string(data, "name")
    if not NAME.fullmatch(name):
        r.fail("name", f"expected 1 to {NAME_MAX} letters, digits, '_', '.' or '-' not starting with '.' "
                       f"(it names run folders and Zenoh keys), got {name[:80]!r}")

    fld = r.table(data, "field")
    r.keys(fld, "field", required={"terms"}, optional={"source", "noise"})
    noise_std = 0.0
    if "noise" in fld:
        noise = r.table(fld, "noise", "field.noise")
        r.keys(noise, "field.noise", required={"std"})
        noise_std = r.number(noise, "std", "field.noise")
        if noise_std < 0:
            raise ScenarioError(path, "field.noise.std", f"expected a number >= 0, got {noise_std!r}")
    terms_raw = fld["terms"]
    if not isinstance(terms_raw, list) or not terms_raw or not all(isinstance(t, dict) for t in terms_raw):
        raise ScenarioError(path, "field.terms", "expected one or more [[field.terms]] tables")
    terms = []
    for k, t in enumerate(terms_raw):
        key = f"field.terms[{k}]"
        r.keys(t, key, required={"amplitude", "center", "q"})
        amp = r.positive(t, "amplitude", key)
        center = r.vector(t, "center", key)
        q = r.matrix(t, "q", key)
        if not np.allclose(q, q.T, rtol=1e-12, atol=0.0):
            raise ScenarioError(path, f"{key}.q", f"expected a symmetric matrix, got {q.tolist()}")
        if np.linalg.eigvalsh(q)[0] <= 0:
            raise ScenarioError(
                path, f"{key}.q", f"expected a positive definite matrix, eigenvalues are {np.linalg.eigvalsh(q).tolist()}"
            )
        terms.append(GaussianTerm(amp, tuple(center.tolist()), tuple(map(tuple, q.tolist()))))
    gfield = GaussianField(tuple(terms))

    gains_t = r.table(data, "gains")
    r.keys(gains_t, "gains", required={"k0", "k1", "k2"})
    gains = Gains(*(r.positive(gains_t, k, "gains") for k in ("k0", "k1", "k2")))

    form = r.table(data, "formation")
    r.keys(form, "formation", required={"r1", "r2"}, optional={"orientation"})
    r1, r2 = r.vector(form, "r1", "formation"), r.vector(form, "r2", "formation")
    orientation = form.get("orientation", "assumption2")
    if orientation not in ORIENTATIONS:
        raise ScenarioError(path, "formation.orientation", f"expected one of {', '.join(map(repr, ORIENTATIONS))}, got {orientation!r}")
    for key, v in (("r1", r1), ("r2", r2)):
        if not np.linalg.norm(v) > 0:
            raise ScenarioError(path, f"formation.{key}", "expected a non-zero vector")
    formation_given = np.stack([r1, r2])
    rho_star = float(sine_between(r1, r2))
    if abs(rho_star) < PARALLEL_SINE:
        raise ScenarioError(
            path, "formation.r2", f"expected a vector not parallel to formation.r1 (sin of the angle is {rho_star:.3g})"
        )

    init = r.table(data, "initial")
    r.keys(init, "initial", required={"x0", "x1", "x2"})
    initial = np.stack([r.vector(init, f"x{i}", "initial") for i in range(3)])
    r01, r02 = initial[1] - initial[0], initial[2] - initial[0]
    if not (np.linalg.norm(r01) > 0 and np.linalg.norm(r02) > 0):
        raise ScenarioError(path, "initial", "expected x1 and x2 to differ from x0")
    sin0 = float(sine_between(r01, r02))
    if abs(sin0) < PARALLEL_SINE:
        raise ScenarioError(path, "initial", f"expected non-collinear initial positions (sin theta_12(0) = {sin0:.3g})")

    run_t = r.table(data, "run")
    r.keys(run_t, "run", required={"duration", "dt", "time_scale", "seed"}, optional={"clock"})
    clock = r.choice(run_t, "clock", "run", CLOCKS)
    run = RunSpec(
        duration=r.positive(run_t, "duration", "run"),
        dt=r.positive(run_t, "dt", "run"),
        time_scale=r.positive(run_t, "time_scale", "run"),
        seed=r.integer(run_t, "seed", "run", minimum=0),
        clock=clock,
    )
    gradient_mode, estimator, staleness, min_sine = "local", "latest", DEFAULT_STALENESS_S, 0.0
    emulation, transport, congestion = "app", "tcp", "block"
    if "network" in data:
        net = r.table(data, "network")
        r.keys(net, "network", required=set(),
               optional={"gradient", "estimator", "staleness", "min_sine", "emulation", "transport", "congestion"})
        emulation = r.choice(net, "emulation", "network", EMULATIONS)
        transport = r.choice(net, "transport", "network", TRANSPORTS)
        congestion = r.choice(net, "congestion", "network", CONGESTION)
        gradient_mode = r.choice(net, "gradient", "network", GRADIENT_MODES)
        estimator = r.choice(net, "estimator", "network", ESTIMATORS)
        if "staleness" in net:
            staleness = r.positive(net, "staleness", "network")
        if "min_sine" in net:
            min_sine = r.number(net, "min_sine", "network")
            if not 0.0 <= min_sine < 1.0:
                raise ScenarioError(path, "network.min_sine", f"expected a number in [0, 1), got {min_sine:g}")
    faults = parse_faults(r, r.table(data, "faults"), run.duration) if "faults" in data else FaultPlan()
    if emulation == "app":
        for k, spec in enumerate(faults.links):
            if spec.rate_kbit:
                raise ScenarioError(path, f"faults.links[{k}].rate_kbit",
                                    'a rate limit acts on packets: set [network] emulation = "packet"')
        if transport != "tcp":
            raise ScenarioError(path, "network.transport",
                                'the application-level network layer runs over TCP; "udp" needs emulation = "packet"')
    elif clock != "wall":
        raise ScenarioError(path, "run.clock",
                            'packet emulation runs on the wall clock (kernel and Zenoh timers do not follow '
                            'virtual time): set clock = "wall"')
    if congestion == "drop" and clock == "lockstep":
        raise ScenarioError(path, "network.congestion",
                            'a dropped put would never arrive, and the lockstep clock waits for every message '
                            'sent: "drop" needs clock = "wall"')

    if run.dt > run.duration:
        raise ScenarioError(path, "run.dt", f"expected dt <= duration ({run.duration}), got {run.dt}")

    if "source" in fld:
        declared = r.vector(fld, "source", "field")
        source = _polish_maximum(gfield, declared)
        if source is None or np.linalg.norm(source - declared) > SOURCE_TOLERANCE_M:
            where = "no maximum nearby" if source is None else f"the nearest maximum is at {np.round(source, 6).tolist()}"
            raise ScenarioError(
                path, "field.source",
                f"expected a strict local maximum of the field, got {declared.tolist()} "
                f"(gradient norm {np.linalg.norm(gfield.gradient(declared)):.3g}; {where})",
            )
        source = declared
    else:
        source = find_source(gfield)
        if source is None:
            raise ScenarioError(path, "field", "could not locate a strict maximum of the field; give field.source")

    if orientation == "assumption2":
        oriented, mirrored = orient_assumption2(formation_given, initial)
    else:
        oriented, mirrored = formation_given.copy(), np.bool_(False)

    return Scenario(
        name=name,
        path=str(path),
        field=gfield,
        source=_frozen(source),
        source_declared="source" in fld,
        gains=gains,
        formation=_frozen(oriented),
        formation_as_given=_frozen(formation_given),
        orientation=orientation,
        mirrored=bool(mirrored),
        initial=_frozen(initial),
        run=run,
        noise_std=noise_std,
        gradient_mode=gradient_mode,
        estimator=estimator,
        staleness=staleness,
        min_sine=min_sine,
        emulation=emulation,
        transport=transport,
        congestion=congestion,
        faults=faults,
        raw=data,
    )


def with_overrides(scenario: Scenario, overrides: Mapping[str, Any]) -> Scenario:
    """``scenario`` with values replaced by dotted key, e.g. ``{"run.duration": 100.0,
    "network.gradient": "leader"}`` (``None`` values are ignored), re-validated like a file:
    an error names the scenario's file and the overridden keys. The one way to change a scenario."""
    doc = override_doc(scenario.resolved(), overrides)
    given = ", ".join(f"{k} = {v!r}" for k, v in overrides.items() if v is not None)
    return parse_scenario(doc, f"{scenario.path} (with {given})" if given else scenario.path)


def override_doc(doc: dict, overrides: Mapping[str, Any]) -> dict:
    """``doc`` (a TOML-shaped scenario dict) with dotted keys set, in place; returns it."""
    for dotted, value in overrides.items():
        if value is None:
            continue
        *tables, key = dotted.split(".")
        if not tables or not all(tables) or not key:
            raise ValueError(f"an override key is 'table.key', got {dotted!r}")
        t = doc
        for name in tables:
            t = t.setdefault(name, {})
            if not isinstance(t, dict):
                raise ValueError(f"override {dotted!r}: {name} is not a table")
        t[key] = value
    return doc


def to_toml(doc: dict) -> str:
    """TOML text of a scenario-shaped dict (tables, arrays of tables, scalars, lists, ``None`` omitted)."""

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(val(e) for e in v) + "]"
        if isinstance(v, float):
            return repr(v)
        if isinstance(v, dict):  # inline table (inside an array of tables)
            return "{ " + ", ".join(f"{k} = {val(e)}" for k, e in v.items() if e is not None) + " }"
        return str(v)

    def table(name, t, out):
        scalars = {k: v for k, v in t.items() if v is not None and not isinstance(v, dict)
                   and not (isinstance(v, list) and v and all(isinstance(e, dict) for e in v))}
        if name:
            out.append(f"[{name}]")
        out += [f"{k} = {val(v)}" for k, v in scalars.items()]
        for k, v in t.items():
            if isinstance(v, dict):
                table(f"{name}.{k}" if name else k, v, out)
            elif isinstance(v, list) and v and all(isinstance(e, dict) for e in v):
                for item in v:
                    out.append(f"[[{name}.{k}]]" if name else f"[[{k}]]")
                    out += [f"{kk} = {val(vv)}" for kk, vv in item.items()]

    out: list[str] = []
    table("", doc, out)
    return "\n".join(out) + "\n"


def find_source(gfield: GaussianField) -> np.ndarray | None:
    """Highest strict local maximum reached by Newton polishing from every term's centre."""
    best, best_value = None, -math.inf
    for c in gfield.centers:
        x = _polish_maximum(gfield, c)
        if x is not None and gfield.value(x) > best_value:
            best, best_value = x, float(gfield.value(x))
    return best


def _polish_maximum(gfield: GaussianField, start: np.ndarray, iterations: int = 200) -> np.ndarray | None:
    """Damped Newton ascent from ``start``; the maximiser if it is strict, else ``None``.

    Newton steps where the Hessian is negative definite, gradient steps elsewhere, halved until
    ``f`` increases. Written out (not scipy) so that loading a scenario stays light: every agent
    process loads one at start-up.
    """
    x = np.array(start, dtype=float)
    fx = float(gfield.value(x))
    for _ in range(iterations):
        g, h = gfield.gradient(x), gfield.hessian(x)
        eig = np.linalg.eigvalsh(h)
        if eig[-1] < 0:
            step = -np.linalg.solve(h, g)
        else:
            step = g / max(abs(eig[0]), np.linalg.norm(g), 1e-300)
        for _ in range(60):
            trial = x + step
            ft = float(gfield.value(trial))
            if ft >= fx:
                break
            step = step / 2
        else:
            break
        converged = np.linalg.norm(trial - x) <= 1e-13 * max(1.0, np.linalg.norm(x))
        x, fx = trial, ft
        if converged:
            break
    if np.linalg.eigvalsh(gfield.hessian(x))[-1] >= 0:
        return None
    return x


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


class _Reader:
    """Typed access to TOML tables that raises :class:`ScenarioError` naming file and key."""

    def __init__(self, path):
        self.path = path

    def fail(self, key: str, message: str):
        raise ScenarioError(self.path, key, message)

    def keys(self, table: dict, where: str, required: set[str], optional: set[str] = frozenset()) -> None:
        prefix = f"{where}." if where else ""
        for k in table:
            if k not in required | optional:
                allowed = ", ".join(sorted(required | optional))
                self.fail(f"{prefix}{k}", f"unknown key (expected one of: {allowed})")
        for k in sorted(required):
            if k not in table:
                self.fail(f"{prefix}{k}", "missing required key")

    def table(self, data: dict, key: str, name: str | None = None) -> dict:
        v = data[key]
        if not isinstance(v, dict):
            self.fail(name or key, f"expected a table [{name or key}], got {type(v).__name__}")
        return v

    def string(self, data: dict, key: str) -> str:
        v = data[key]
        if not isinstance(v, str) or not v:
            self.fail(key, f"expected a non-empty string, got {v!r}")
        return v

    def number(self, data: dict, key: str, where: str) -> float:
        v = data[key]
        if not _is_finite_number(v):
            self.fail(f"{where}.{key}", f"expected a finite number, got {_short(v)}")
        return float(v)

    def choice(self, data: dict, key: str, where: str, allowed: tuple[str, ...]) -> str:
        """``data[key]``, one of ``allowed`` (the first when absent)."""
        v = data.get(key, allowed[0])
        if v not in allowed:
            self.fail(f"{where}.{key}", f"expected one of {', '.join(map(repr, allowed))}, got {v!r}")
        return v

    def positive(self, data: dict, key: str, where: str) -> float:
        v = self.number(data, key, where)
        if not v > 0:
            self.fail(f"{where}.{key}", f"expected a positive number, got {v!r}")
        return v

    def integer(self, data: dict, key: str, where: str, minimum: int) -> int:
        v = data[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            self.fail(f"{where}.{key}", f"expected an integer >= {minimum}, got {v!r}")
        return v

    def vector(self, data: dict, key: str, where: str) -> np.ndarray:
        v = data[key]
        if not (isinstance(v, list) and len(v) == 2 and all(_is_finite_number(e) for e in v)):
            self.fail(f"{where}.{key}", f"expected [x, y], two finite numbers in metres, got {v!r}")
        return np.array(v, dtype=float)

    def matrix(self, data: dict, key: str, where: str) -> np.ndarray:
        v = data[key]
        ok = isinstance(v, list) and len(v) == 2 and all(
            isinstance(row, list) and len(row) == 2 and all(_is_finite_number(e) for e in row) for row in v
        )
        if not ok:
            self.fail(f"{where}.{key}", f"expected a 2x2 matrix [[a, b], [c, d]] of finite numbers, got {v!r}")
        return np.array(v, dtype=float)


def _is_finite_number(v) -> bool:
    """A TOML number a float holds: not a bool, finite, and (an integer) within float range."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    if isinstance(v, int):
        return abs(v) <= _FLOAT_INT_MAX  # math.isfinite(10**400) raises OverflowError
    return math.isfinite(v)


_FLOAT_INT_MAX = int(1.7976931348623157e308)


def _short(v) -> str:
    """``repr(v)``, cut to 60 characters (a 400-digit integer is not an error message)."""
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."
