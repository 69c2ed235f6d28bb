r"""The ideal reference: the paper's closed loop in continuous time, with perfect information.

:func:`simulate` integrates eqs. (xiDot), (vi), (g) with scipy's ``solve_ivp`` at tight
tolerances; :func:`steady_state` solves :math:`g(x_0) = 0` with the formation at
:math:`r^*`; :func:`simulate_batch` runs many initial conditions at once with fixed-step RK4,
vectorised over runs. All three call the same :func:`common.law.control_law` as the agents.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from common.field import GaussianField
from common.formation import corollary1_bound, lemma1_lower_bound
from common.law import Gains, SingularFormationError, control_law, relative_positions
from common.scenario import Scenario

#: Radii (m) for the "time to within" metrics, keyed in JSON by their ``str``.
WITHIN_RADII = (1.0, 0.3)
#: Wall seconds one ideal computation (:func:`simulate`, :func:`simulate_batch`) may take. A
#: scenario's steps and stiffness are capped at load time (:func:`common.scenario.check_schedule`),
#: which bounds the work; this bounds the time whatever the host does.
TIME_LIMIT_S = 120.0


class IdealError(RuntimeError):
    """The ideal system could not be computed (integration or root finding failed)."""


class IdealTimeLimit(IdealError):
    """An ideal computation went past its wall-time limit; the message says how far it got."""


@dataclass(frozen=True)
class IdealRun:
    r"""Result of :func:`simulate`.

    Attributes
    ----------
    t : ``(N,)`` s, a dense uniform grid plus the integrator's own steps, sorted.
    positions : ``(N, 3, 2)`` m.
    error : ``(N,)`` :math:`\|x_0(t) - x^*\|`, m.
    time_to_within : dict radius -> first time (s) the leader gets within it, or ``None``.
    min_abs_det_R : float, :math:`\min_t |\det R(t)|` over the grid, m^2.
    corollary1_holds : bool, Corollary 1's pointwise bound held at every grid time.
    solve_s : float, wall time of ``solve_ivp`` alone.
    """

    t: np.ndarray
    positions: np.ndarray
    error: np.ndarray
    time_to_within: dict
    min_abs_det_R: float
    corollary1_holds: bool
    solve_s: float
    n_rhs: int


def closed_loop_rhs(field: GaussianField, formation: np.ndarray, gains: Gains):
    """``rhs(t, X) -> dX/dt`` of the ideal closed loop; ``X`` is the flattened ``(3, 2)`` positions."""

    def rhs(_t: float, state: np.ndarray) -> np.ndarray:
        positions = state.reshape(3, 2)
        _, v = control_law(positions, field.value(positions), formation, gains)
        return v.reshape(6)

    return rhs


def simulate(
    scenario: Scenario,
    duration: float | None = None,
    initial: np.ndarray | None = None,
    samples: int = 2001,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    time_limit: float | None = TIME_LIMIT_S,
) -> IdealRun:
    """Integrate the ideal closed loop (eqs. xiDot, vi, g) with DOP853.

    Parameters
    ----------
    scenario : Scenario
        Field, formation, gains, initial positions and duration.
    duration : float, optional
        Simulated seconds (default: the scenario's).
    initial : array ``(3, 2)``, optional
        Initial positions, metres (default: the scenario's); the formation is then oriented
        for them (Assumption 2).
    samples : int
        Points of the uniform output grid, to which the integrator's own steps are added.
    rtol, atol : float
        ``solve_ivp``'s tolerances (``atol`` in metres).
    time_limit : float or None
        Wall seconds the solve may take (``None``: no limit).

    Raises
    ------
    IdealTimeLimit
        After ``time_limit`` wall seconds.
    IdealError
        If the integrator fails.
    """
    duration = scenario.run.duration if duration is None else float(duration)
    x_init = scenario.initial if initial is None else np.asarray(initial, float)
    formation = scenario.formation if initial is None else scenario.formation_for(x_init)
    source = scenario.source
    law = closed_loop_rhs(scenario.field, formation, scenario.gains)
    deadline = None if time_limit is None else time.perf_counter() + time_limit

    def rhs(t, state):
        if deadline is not None and time.perf_counter() > deadline:
            raise IdealTimeLimit(f"the ideal system (DOP853) was not solved within {time_limit:g} s of wall time: "
                                 f"it reached t = {t:.6g} of {duration:g} s")
        return law(t, state)

    def within(radius):
        def event(_t, state):
            return np.hypot(state[0] - source[0], state[1] - source[1]) - radius

        event.direction = -1
        return event

    from scipy import integrate  # here: a cached ideal run (common.io.memo) needs no SciPy

    events = [within(rad) for rad in WITHIN_RADII]
    t0 = time.perf_counter()
    sol = integrate.solve_ivp(
        rhs, (0.0, duration), x_init.reshape(6), method="DOP853",
        rtol=rtol, atol=atol, dense_output=True, events=events,
    )
    solve_s = time.perf_counter() - t0
    if not sol.success:
        raise IdealError(f"ideal integration failed: {sol.message}")
    t = np.union1d(np.linspace(0.0, duration, samples), sol.t)
    positions = sol.sol(t).T.reshape(-1, 3, 2)
    error = np.linalg.norm(positions[:, 0] - source, axis=-1)
    first = {}
    for rad, hits in zip(WITHIN_RADII, sol.t_events):
        inside_at_start = error[0] <= rad
        first[rad] = 0.0 if inside_at_start else (float(hits[0]) if len(hits) else None)
    rel = relative_positions(positions)
    det = np.abs(rel[:, 0, 0] * rel[:, 1, 1] - rel[:, 0, 1] * rel[:, 1, 0])
    bound = corollary1_bound(formation, x_init, rel)
    return IdealRun(
        t=t, positions=positions, error=error, time_to_within=first,
        min_abs_det_R=float(det.min()),
        # relative slack: positions ~100 m carry ~1e-8 m of integration error
        corollary1_holds=bool(np.all(det >= bound * (1 - 1e-6))),
        solve_s=solve_s, n_rhs=int(sol.nfev),
    )


def steady_state(scenario: Scenario) -> np.ndarray:
    r"""Leader position :math:`x_0` with :math:`g(x_0) = 0` when the formation sits at :math:`r^*`.

    In the closed loop :math:`r_i \to r_i^*` exponentially (eq. deltaioft), so the leader's
    equilibrium solves :math:`f(x_0 + r_i^*) = f(x_0)`, :math:`i = 1, 2` (eq. g). Newton-type
    root finding (``scipy.optimize.root``) from the source. Raises :class:`IdealError` if it fails.
    """
    f, form = scenario.field, scenario.formation

    def residual(x0):
        pts = np.stack([x0, x0 + form[0], x0 + form[1]])
        vals = f.value(pts)
        return vals[1:] - vals[0]

    def jac(x0):
        pts = np.stack([x0, x0 + form[0], x0 + form[1]])
        grads = f.gradient(pts)
        return grads[1:] - grads[0]

    from scipy import optimize

    sol = optimize.root(residual, np.array(scenario.source), jac=jac, method="hybr", options={"xtol": 1e-14})
    scale = abs(float(f.value(scenario.source))) or 1.0
    if not sol.success or np.max(np.abs(residual(sol.x))) > 1e-10 * scale:
        raise IdealError(f"steady state not found: {sol.message}")
    return sol.x


def report(scenario: Scenario, run: IdealRun, x_ss: np.ndarray) -> dict:
    """The JSON report of ``triseek ideal`` (its keys: docs/commands.md, *triseek ideal*)."""
    return {
        "scenario": scenario.name,
        "source": scenario.source.tolist(),
        "final_error_m": float(run.error[-1]),
        "steady_state_error_m": float(np.linalg.norm(x_ss - scenario.source)),
        "time_to_within_s": {str(r): run.time_to_within[r] for r in WITHIN_RADII},
        "min_abs_det_R": run.min_abs_det_R,
        # Lemma 1 needs Assumption 2; with orientation = "as_given" it may not hold
        "lemma1_lower_bound": (float(lemma1_lower_bound(scenario.formation, scenario.initial))
                               if scenario.assumption2_holds else None),
        "formation": {"r1": scenario.formation[0].tolist(), "r2": scenario.formation[1].tolist()},
        "duration_s": float(run.t[-1]),
    }


# -- batch ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BatchResult:
    """Result of :func:`simulate_batch`: per-run final error (m) and time to 1 m (s, NaN if never)."""

    initial: np.ndarray
    final_error: np.ndarray
    time_to_1m: np.ndarray
    wall_s: float
    steps: int


def random_initial_conditions(scenario: Scenario, n: int, seed: int, spread: float) -> np.ndarray:
    """``(n, 3, 2)`` initial positions: the scenario's plus isotropic Gaussian noise (std ``spread`` m).

    Draws that are (nearly) collinear are redrawn, so every run satisfies the law's precondition.
    """
    rng = np.random.default_rng(seed)
    out = scenario.initial + spread * rng.standard_normal((n, 3, 2))
    for _ in range(100):
        rel = out[:, 1:] - out[:, :1]
        sin = np.abs(rel[:, 0, 0] * rel[:, 1, 1] - rel[:, 0, 1] * rel[:, 1, 0]) / (
            np.linalg.norm(rel[:, 0], axis=-1) * np.linalg.norm(rel[:, 1], axis=-1)
        )
        bad = ~(sin > 1e-3)
        if not bad.any():
            return out
        out[bad] = scenario.initial + spread * rng.standard_normal((int(bad.sum()), 3, 2))
    raise IdealError("could not draw non-collinear initial conditions")


def simulate_batch(
    scenario: Scenario, initial: np.ndarray, duration: float, dt: float, time_limit: float | None = TIME_LIMIT_S
) -> BatchResult:
    """Fixed-step RK4 of the ideal closed loop for many initial conditions at once.

    The formation is oriented per run (Assumption 2 depends on the initial positions).

    Parameters
    ----------
    scenario : Scenario
        Field, formation and gains.
    initial : array ``(n, 3, 2)``
        Initial positions of the ``n`` runs, metres.
    duration : float
        Simulated seconds.
    dt : float
        RK4 step, simulated seconds.
    time_limit : float or None
        Wall seconds the batch may take (``None``: no limit).

    Raises
    ------
    IdealTimeLimit
        After ``time_limit`` wall seconds.
    """
    initial = np.asarray(initial, float)
    formation = scenario.formation_for(initial)
    # Fortran order puts the run axis innermost in memory, so each per-agent, per-coordinate
    # slice the law takes is a contiguous vector over runs (docs/benchmarks.md, *Core*).
    formation = np.asfortranarray(formation)
    f, gains, source = scenario.field, scenario.gains, scenario.source
    n_steps = int(round(duration / dt))

    def rhs(x):
        return control_law(x, f.value(x), formation, gains)[1]

    x = np.asfortranarray(initial).copy(order="F")
    t_to_1m = np.full(x.shape[0], np.nan)
    inside = np.linalg.norm(x[:, 0] - source, axis=-1) <= 1.0
    t_to_1m[inside] = 0.0
    start = time.perf_counter()
    deadline = None if time_limit is None else start + time_limit
    for k in range(n_steps):
        if deadline is not None and time.perf_counter() > deadline:
            raise IdealTimeLimit(f"the batch ({x.shape[0]} runs, RK4) was not done within {time_limit:g} s of wall "
                                 f"time: it reached step {k} of {n_steps}")
        k1 = rhs(x)
        k2 = rhs(x + (0.5 * dt) * k1)
        k3 = rhs(x + (0.5 * dt) * k2)
        k4 = rhs(x + dt * k3)
        x += (dt / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
        newly = ~inside & (np.linalg.norm(x[:, 0] - source, axis=-1) <= 1.0)
        if newly.any():
            t_to_1m[newly] = (k + 1) * dt
            inside |= newly
    wall = time.perf_counter() - start
    return BatchResult(
        initial=initial, final_error=np.linalg.norm(x[:, 0] - source, axis=-1),
        time_to_1m=t_to_1m, wall_s=wall, steps=n_steps,
    )


def euler(scenario: Scenario, steps: int | None = None, dt: float | None = None) -> np.ndarray:
    """Forward-Euler recursion ``x(k+1) = x(k) + dt v(x(k))`` of the ideal closed loop.

    Returns ``(steps + 1, 3, 2)`` positions; the reference for the networked worlds, whose step
    semantics reduce to exactly this when every state arrives on time.
    """
    dt = scenario.run.dt if dt is None else dt
    steps = int(round(scenario.run.duration / dt)) if steps is None else steps
    x = np.empty((steps + 1, 3, 2))
    x[0] = scenario.initial
    for k in range(steps):
        _, v = control_law(x[k], scenario.field.value(x[k]), scenario.formation, scenario.gains)
        x[k + 1] = x[k] + dt * v
    return x


# -- the ideal run within a budget, for a judge of a stored run ------------------------------------

#: Evaluations of the closed loop :func:`ideal_run` may take: a stiff stored scenario is said to be
#: stiff, not integrated for hours.
IDEAL_MAX_RHS = 20_000

class _Budgeted:
    """The scenario's field, counting its evaluations: past ``limit`` the integration is stopped."""

    def __init__(self, field, limit: int):
        self._field, self._left = field, limit

    def value(self, x):
        self._left -= 1
        if self._left < 0:
            raise _OverBudget()
        return self._field.value(x)

    def __getattr__(self, name):
        return getattr(self._field, name)


class _OverBudget(Exception):
    pass


def stiffness(scenario) -> float:
    """An upper estimate of the fastest rate (1/s) of the closed loop: the followers' formation
    gains ``k_i`` (eq. vi) and the leader's ascent ``k0 |H|``, with the field's Hessian bounded by
    ``2 A λ_max(Q)`` per term."""
    hess = sum(2.0 * abs(t.amplitude) * float(np.abs(np.linalg.eigvalsh(np.asarray(t.q))).max())
               for t in scenario.field.terms)
    g = scenario.gains
    return float(max(g.k1, g.k2, g.k0 * hess))


def ideal_run(scenario, horizon: float):
    """``(IdealRun, None)``, or ``(None, reason)`` when it cannot be computed within the budget
    (:data:`IDEAL_MAX_RHS` evaluations) or leaves floating-point range."""
    # DOP853's steps are bounded by stability to ~3.3/rate, 12 evaluations each: ~4 per rate-second
    needed = 4.0 * horizon * stiffness(scenario)
    if not needed <= IDEAL_MAX_RHS:
        return None, (f"not computed: the closed loop is stiff (fastest rate ~{stiffness(scenario):.3g} /s from the "
                      f"gains and the field's curvature; over {horizon:.6g} s an explicit integrator needs "
                      f"~{needed:.2g} evaluations, the budget is {IDEAL_MAX_RHS})")
    try:
        run = simulate(replace(scenario, field=_Budgeted(scenario.field, 2 * IDEAL_MAX_RHS)), duration=horizon)
    except _OverBudget:
        return None, f"not computed: the integration needed more than {2 * IDEAL_MAX_RHS} evaluations (stiff)"
    except (SingularFormationError, RuntimeError, ArithmeticError, ValueError, np.linalg.LinAlgError) as err:
        return None, f"not computed: {type(err).__name__}: {' '.join(str(err).split())[:200]}"
    if not (np.all(np.isfinite(run.error)) and np.all(np.isfinite(run.positions))):
        return None, "not computed: the ideal run leaves floating-point range"
    return run, None
