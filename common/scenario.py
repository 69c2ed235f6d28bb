"""Scenario files: TOML in, a validated frozen :class:`Scenario` out, and the one way to change one.

The format is a public contract documented in README.md. Every error raised while loading is a
:class:`ScenarioError` whose message names the file, the key and what was expected, so the
command line can print it as one line and exit with code 2.

This module is the public API: the dataclasses, the parse, the run's schedule check and the
overrides. :mod:`common.scenario_toml` reads and writes the TOML text (and defines
:class:`ScenarioError`), :mod:`common.scenario_values` the limits and the typed reading of values;
what they make public is imported from here.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from common.field import GaussianField, GaussianTerm
from common.faults import FaultPlan, parse_faults
from common.formation import cross2, orient_assumption2, sine_between
from common.io.clock import wall_span
from common.law import Gains
from common.radio import Radio, parse_radio
from common.roster import GRADIENT_MODES
from common.scenario_toml import MAX_FILE_BYTES, MAX_TOML_DEPTH, ScenarioError, read_toml, to_toml
from common.scenario_values import (AMPLITUDE_RANGE, MAX_COORDINATE_M, MAX_DURATION_S, MAX_SIGNAL, MAX_STEPS,
                                    MAX_TERMS, MIN_DT_S, MIN_LENGTH_M, NAME, NAME_MAX, PARALLEL_SINE,
                                    Q_EIGENVALUE_RANGE, RK4_REAL_STABILITY, SOURCE_TOLERANCE_M, TIME_SCALE_RANGE,
                                    _polish_maximum, _Reader, check_name, find_source)

__all__ = [
    "AMPLITUDE_RANGE", "CLOCKS", "COMPENSATIONS", "CONGESTION", "DEFAULT_STALENESS_S", "EMULATIONS", "ESTIMATORS",
    "MAX_COORDINATE_M", "MAX_DURATION_S", "MAX_FILE_BYTES", "MAX_SIGNAL", "MAX_STEPS", "MAX_TERMS", "MAX_TOML_DEPTH",
    "MIN_DT_S", "MIN_LENGTH_M", "NAME", "NAME_MAX", "ORIENTATIONS", "PARALLEL_SINE", "Q_EIGENVALUE_RANGE",
    "RK4_REAL_STABILITY", "SOURCE_TOLERANCE_M", "TIME_SCALE_RANGE", "TRANSPORTS",
    "RunSpec", "Scenario", "ScenarioError",
    "as_run_reads_it", "check_name", "check_schedule", "find_source", "load_scenario", "override_doc",
    "parse_scenario", "read_toml", "to_toml", "with_overrides",
]

ORIENTATIONS = ("assumption2", "as_given")
ESTIMATORS = ("latest", "aligned")
#: ``[network] compensation``: the paper's law as written, or followers aiming at the leader's
#: position predicted from its last state (``x0(t_s) + v0(t_s) (t - t_s)``) to beat the delay, or
#: that plus a leader that never outruns its followers' information (``throttle``: common/law.py).
COMPENSATIONS = ("none", "predict", "throttle")
#: ``[run] clock``: virtual time agreed over Zenoh (exact whatever the host does), or the wall
#: scaled by ``time_scale`` (real-time emulation).
CLOCKS = ("lockstep", "wall")
#: ``[network] emulation``: where link faults are applied (deploy/netem/emulator.py for "packet").
EMULATIONS = ("app", "packet")
#: Zenoh's links: TCP (TLS by default), UDP (the states best effort: QUIC's datagrams, or plain UDP
#: with ``--insecure``) or QUIC (reliable, TLS 1.3 over UDP).
TRANSPORTS = ("tcp", "udp", "quic")
#: ``[network] congestion``: what a put does when Zenoh's queue to a peer is full (a slow link).
CONGESTION = ("block", "drop")
#: Default ``[network] staleness``: neighbour data older than this (simulated s) is not used.
DEFAULT_STALENESS_S = 30.0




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
    compensation: str = "none"
    emulation: str = "app"
    transport: str = "tcp"
    congestion: str = "block"
    radio: Radio | None = None
    faults: FaultPlan = dc_field(default_factory=FaultPlan)
    raw: dict = dc_field(default_factory=dict, repr=False, compare=False)

    @property
    def plan_empty(self) -> bool:
        """Whether nothing is injected: no link or process fault, no partition, no radio."""
        return self.faults.empty and self.radio is None

    @property
    def links_faulted(self) -> bool:
        """Whether something acts on its links: a link fault, a partition, or the radio."""
        return bool(self.faults.links or self.faults.partitions) or self.radio is not None

    def link_faults_by(self, engine: str | None) -> str:
        """Who applies its link faults and radio in a run of ``engine`` (a trace's ``engine``):
        ``"packet"``, the link emulator, in a run of processes with ``emulation = "packet"``;
        else ``"app"``, the receiving application (the in-process world always)."""
        return "packet" if engine != "inproc" and self.emulation == "packet" else "app"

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
                        "min_sine": self.min_sine, "compensation": self.compensation, "emulation": self.emulation,
                        "transport": self.transport, "congestion": self.congestion,
                        **({"radio": self.radio.to_doc()} if self.radio is not None else {})},
            **({"faults": self.faults.to_doc()} if not self.faults.empty else {}),
            "run": {
                "duration": self.run.duration,
                "dt": self.run.dt,
                "time_scale": self.run.time_scale,
                "seed": self.run.seed,
                "clock": self.run.clock,
            },
        }


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file. Raises :class:`ScenarioError`."""
    return parse_scenario(read_toml(path), Path(path))


def parse_scenario(data: dict, path: str | Path = "<scenario>") -> Scenario:
    """Validate an already-parsed TOML document (``dict``) as a scenario."""
    r = _Reader(path)
    r.keys(data, "", required={"name", "field", "gains", "formation", "initial", "run"}, optional={"network", "faults"})
    name = check_name(r, data)

    fld = r.table(data, "field")
    r.keys(fld, "field", required={"terms"}, optional={"source", "noise"})
    noise_std = 0.0
    if "noise" in fld:
        noise = r.table(fld, "noise", "field.noise")
        r.keys(noise, "field.noise", required={"std"})
        noise_std = r.bounded(noise, "std", "field.noise", 0.0, MAX_SIGNAL, "signal units")
    terms_raw = fld["terms"]
    if not isinstance(terms_raw, list) or not terms_raw or not all(isinstance(t, dict) for t in terms_raw):
        raise ScenarioError(path, "field.terms", "expected one or more [[field.terms]] tables")
    if len(terms_raw) > MAX_TERMS:
        raise ScenarioError(path, "field.terms", f"expected at most {MAX_TERMS} terms, got {len(terms_raw)} (finding "
                                                 "the source and the field constants take time quadratic in the terms)")
    terms = []
    for k, t in enumerate(terms_raw):
        key = f"field.terms[{k}]"
        r.keys(t, key, required={"amplitude", "center", "q"})
        amp = r.positive(t, "amplitude", key)
        if not AMPLITUDE_RANGE[0] <= amp <= AMPLITUDE_RANGE[1]:
            r.fail(f"{key}.amplitude", f"expected an amplitude in [{AMPLITUDE_RANGE[0]:g}, {AMPLITUDE_RANGE[1]:g}] "
                                      f"(signal units), got {amp:g}")
        center = r.vector(t, "center", key)
        q = r.matrix(t, "q", key)
        if not np.allclose(q, q.T, rtol=1e-12, atol=0.0):
            raise ScenarioError(path, f"{key}.q", f"expected a symmetric matrix, got {q.tolist()}")
        eig = np.linalg.eigvalsh(q)
        if eig[0] <= 0:
            raise ScenarioError(path, f"{key}.q", f"expected a positive definite matrix, eigenvalues are {eig.tolist()}")
        lo, hi = Q_EIGENVALUE_RANGE
        if not (lo <= eig[0] and eig[-1] <= hi):
            raise ScenarioError(path, f"{key}.q", f"expected eigenvalues in [{lo:g}, {hi:g}] 1/m^2 (Gaussian half-widths "
                                                  f"from {hi ** -0.5:g} to {lo ** -0.5:g} m), eigenvalues are {eig.tolist()}")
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
        if not np.linalg.norm(v) >= MIN_LENGTH_M:
            raise ScenarioError(path, f"formation.{key}", f"expected a non-zero vector of at least {MIN_LENGTH_M:g} m, got {v.tolist()}")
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
    if not (np.linalg.norm(r01) >= MIN_LENGTH_M and np.linalg.norm(r02) >= MIN_LENGTH_M):
        raise ScenarioError(path, "initial", f"expected x1 and x2 to differ from x0 by at least {MIN_LENGTH_M:g} m")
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
    check_schedule(path, run, gains, gfield)
    lo, hi = TIME_SCALE_RANGE
    if not lo <= run.time_scale <= hi:
        r.fail("run.time_scale", f"expected simulated seconds per wall second in [{lo:g}, {hi:g}], got {run.time_scale:g}")
    if clock == "wall" and wall_span(run.duration, run.time_scale) > MAX_DURATION_S:
        r.fail("run.time_scale", f"a wall-clock run of {run.duration:g} simulated s at time_scale {run.time_scale:g} "
                                 f"lasts more than {MAX_DURATION_S:g} wall seconds")
    gradient_mode, estimator, staleness, min_sine, compensation = "local", "latest", DEFAULT_STALENESS_S, 0.0, "none"
    emulation, transport, congestion, radio = "app", "tcp", "block", None
    if "network" in data:
        net = r.table(data, "network")
        r.keys(net, "network", required=set(),
               optional={"gradient", "estimator", "staleness", "min_sine", "compensation", "emulation", "transport",
                         "congestion", "radio"})
        emulation = r.choice(net, "emulation", "network", EMULATIONS)
        transport = r.choice(net, "transport", "network", TRANSPORTS)
        congestion = r.choice(net, "congestion", "network", CONGESTION)
        gradient_mode = r.choice(net, "gradient", "network", GRADIENT_MODES)
        estimator = r.choice(net, "estimator", "network", ESTIMATORS)
        compensation = r.choice(net, "compensation", "network", COMPENSATIONS)
        if "staleness" in net:
            staleness = r.positive(net, "staleness", "network")
            if staleness > MAX_DURATION_S:
                r.fail("network.staleness", f"expected at most {MAX_DURATION_S:g} s, got {staleness:g}")
        if "min_sine" in net:
            min_sine = r.number(net, "min_sine", "network")
            if not 0.0 <= min_sine < 1.0:
                raise ScenarioError(path, "network.min_sine", f"expected a number in [0, 1), got {min_sine:g}")
        if "radio" in net:
            radio = parse_radio(r, r.table(net, "radio", "network.radio"))
    faults = parse_faults(r, r.table(data, "faults"), run.duration) if "faults" in data else FaultPlan()
    _check_fault_times(r, faults)
    if emulation == "app":
        for k, spec in enumerate(faults.links):
            if spec.rate_kbit:
                raise ScenarioError(path, f"faults.links[{k}].rate_kbit",
                                    'a rate limit acts on packets: set [network] emulation = "packet"')
        if transport != "tcp":
            raise ScenarioError(path, "network.transport",
                                'the application-level network layer runs over TCP; "udp" and "quic" need '
                                'emulation = "packet"')
    elif clock != "wall":
        raise ScenarioError(path, "run.clock",
                            'packet emulation runs on the wall clock (kernel and Zenoh timers do not follow '
                            'virtual time): set clock = "wall"')
    if congestion == "drop" and clock == "lockstep":
        raise ScenarioError(path, "network.congestion",
                            'a dropped put would never arrive, and the lockstep clock waits for every message '
                            'sent: "drop" needs clock = "wall"')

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
        compensation=compensation,
        emulation=emulation,
        transport=transport,
        congestion=congestion,
        radio=radio,
        faults=faults,
        raw=data,
    )


def check_schedule(path: str | Path, run: RunSpec, gains: Gains, gfield: GaussianField, scheme: str = "euler",
                   duration_key: str = "run.duration", dt_key: str = "run.dt") -> None:
    r"""Refuse a run's length and step that its computations cannot carry out; raises :class:`ScenarioError`.

    Parameters
    ----------
    path : str or Path
        The file the error names.
    run : RunSpec
        The run's length and step (simulated seconds).
    gains, gfield : Gains, GaussianField
        The closed loop's rates: the gains of eq. (vi) and the field's curvature.
    scheme : str
        ``"euler"`` or ``"rk4"`` (below).
    duration_key, dt_key : str
        The keys the error names (a command-line override names its own).

    At most :data:`MAX_DURATION_S` and :data:`MAX_STEPS` steps of at least :data:`MIN_DT_S`, and a
    step inside the stability region of ``scheme`` ("euler": the agents' step and
    :func:`common.ideal.euler`; "rk4": ``triseek ideal --batch``) for the closed loop's rates:

    - Eq. (vi) gives each follower :math:`\dot r_i = v_i - v_0 = -k_i (r_i - r_i^*)` exactly,
      whatever ``g`` is. A forward-Euler step multiplies :math:`r_i - r_i^*` by :math:`1 - k_i dt`:
      for :math:`k_i dt \le 1` it shrinks along the segment from :math:`r_i(0)` to :math:`r_i^*` as
      in continuous time, so :math:`\det R`, bilinear in the two factors, stays between its values
      at the four corners, which Assumption 2 gives one sign (Lemma 1's non-singularity carries
      over). Above 1 the follower overshoots :math:`r_i^*` and ``R`` can become singular
      (:math:`r_i(0) = 2.5 r_i^*` and :math:`k_i dt = 5/3` put agent i on the leader); from 2 on
      it diverges. RK4's factor is positive for every :math:`k_i dt` and below 1 up to
      :data:`RK4_REAL_STABILITY`.
    - The leader's error obeys :math:`\dot z = k_0 g \approx k_0 \nabla^2 f\, z` near the source,
      with rates up to :math:`k_0 M_H`, :math:`M_H = \sup\|\nabla^2 f\| \le \sum_k 2 A_k \|Q_k\|`
      (:meth:`~common.field.GaussianField.hessian_norm_upper_bound`). Euler's factor
      :math:`I + k_0 dt \nabla^2 f` keeps every decaying mode inside (-1, 1) when
      :math:`k_0 M_H dt < 2` (RK4: below :data:`RK4_REAL_STABILITY`); beyond it the leader
      oscillates away from the source instead of climbing to it.
    """
    duration, dt = run.duration, run.dt
    if duration > MAX_DURATION_S:
        raise ScenarioError(path, duration_key, f"expected at most {MAX_DURATION_S:g} simulated s (trace times are "
                                                f"64-bit nanoseconds), got {duration:g}")
    if dt < MIN_DT_S:
        raise ScenarioError(path, dt_key, f"expected a control period of at least {MIN_DT_S:g} s, got {dt:g}")
    if dt > duration:
        raise ScenarioError(path, dt_key, f"expected dt <= duration ({duration:g}), got {dt:g}")
    steps = duration / dt
    if steps > MAX_STEPS + 0.5:
        raise ScenarioError(path, dt_key, f"expected at most {MAX_STEPS} steps, i.e. dt >= duration / {MAX_STEPS} = "
                                          f"{duration / MAX_STEPS:g} s, got {steps:.3g} steps of {dt:g} s")
    if scheme == "euler":
        follower_limit, leader_limit, what = 1.0, 2.0, "a forward-Euler step (the agents')"
    elif scheme == "rk4":
        follower_limit = leader_limit = RK4_REAL_STABILITY
        what = "an RK4 step"
    else:
        raise ValueError(f"scheme must be 'euler' or 'rk4', got {scheme!r}")
    for i, k in ((1, gains.k1), (2, gains.k2)):
        if not k * dt <= follower_limit:
            raise ScenarioError(
                path, f"gains.k{i}",
                f"expected k{i} dt <= {follower_limit:.4g} (dt = {dt:g} s), got k{i} dt = {k * dt:.3g}: {what} "
                f"multiplies r{i} - r{i}* by {'1 - k dt' if scheme == 'euler' else 'R4(k dt)'} (eq. vi: r{i}' = "
                f"-k{i} (r{i} - r{i}*)), which must stay in [0, 1); lower k{i} or dt")
    m_h = gfield.hessian_norm_upper_bound()
    if not gains.k0 * m_h * dt < leader_limit:
        raise ScenarioError(
            path, "gains.k0",
            f"expected k0 M_H dt < {leader_limit:.4g} (dt = {dt:g} s, M_H <= sum 2 A_k |Q_k| = {m_h:.3g}), got "
            f"{gains.k0 * m_h * dt:.3g}: {what} multiplies the leader's distance to the source by I + k0 dt "
            "grad^2 f (eq. vi, v0 = k0 g), whose decaying modes must stay inside (-1, 1); lower k0 or dt")


def _check_fault_times(r: "_Reader", faults: FaultPlan) -> None:
    """Every time of a fault plan within :data:`MAX_DURATION_S` (trace times are 64-bit nanoseconds)."""
    items = [(f"faults.links[{k}].{a}", getattr(l, a)) for k, l in enumerate(faults.links) for a in ("delay", "jitter")]
    items += [(f"faults.partitions[{k}].{a}", getattr(p, a)) for k, p in enumerate(faults.partitions)
              for a in ("start", "end")]
    items += [(f"faults.processes[{k}].{a}", getattr(p, a)) for k, p in enumerate(faults.processes)
              for a in ("at", "duration")]
    for key, v in items:
        if v > MAX_DURATION_S:
            r.fail(key, f"expected at most {MAX_DURATION_S:g} simulated s, got {v:g}")


def with_overrides(scenario: Scenario, overrides: Mapping[str, Any]) -> Scenario:
    """``scenario`` with values replaced by dotted key, e.g. ``{"run.duration": 100.0,
    "network.gradient": "leader"}`` (``None`` values are ignored), re-validated like a file:
    an error names the scenario's file and the overridden keys. The one way to change a scenario."""
    doc, label = _overridden(scenario, overrides)
    return parse_scenario(doc, label)


def as_run_reads_it(scenario: Scenario, overrides: Mapping[str, Any] | None = None) -> Scenario:
    """``scenario`` with ``overrides`` (as :func:`with_overrides`) as every process of a run reads
    it: its resolved TOML (:func:`to_toml` of :meth:`Scenario.resolved`, what
    ``deploy.run.launcher.prepare`` writes) read back and validated, an error naming ``scenario.path``
    and the overrides -- the user's file, before the run's folder exists.

    The result's resolved TOML reads back as exactly the document it was parsed from, so a process
    that reads that file gets this scenario. A scenario already in that form (one returned by this
    function, or read from a run's file) is returned as it is, unparsed; otherwise the document is
    parsed once, and once more only when that parse normalises what the overrides wrote (a fault
    row's defaults filled in): a parsed scenario's resolved form reads back as itself."""
    doc, label = _overridden(scenario, overrides or {})
    for _ in range(3):
        text = to_toml(doc)
        try:
            back = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ScenarioError(label, "", f"the resolved scenario does not read back as TOML: {err}") from None
        if to_toml(back) == to_toml(scenario.raw):  # as text: 500 and 500.0 differ
            return scenario
        scenario = parse_scenario(back, label)
        doc = scenario.resolved()
    raise ScenarioError(label, "", "the resolved scenario does not read back as itself")


def _overridden(scenario: Scenario, overrides: Mapping[str, Any]) -> tuple[dict, str]:
    """``scenario``'s resolved document with ``overrides`` set, and the name an error gives it."""
    doc = override_doc(scenario.resolved(), overrides)
    given = ", ".join(f"{k} = {v!r}" for k, v in overrides.items() if v is not None)
    return doc, f"{scenario.path} (with {given})" if given else scenario.path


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


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a
