"""``triseek bench core``: the in-process figures -- the ideal solve, the batch RK4 and the LMI
solve -- each next to a baseline measured in the same run (the right-hand side alone, ``exp``,
the solver alone)."""

from __future__ import annotations

import statistics
import time

import numpy as np

from deploy.catalog import load


#: How much each benchmark measures: ``full`` (the figures of docs/benchmarks.md), ``quick`` (fewer
#: repeats, shorter runs) and ``smoke`` (every figure once, at the smallest size that still
#: yields it: the test that every part runs, not a measurement).
SIZES = ("full", "quick", "smoke")


def sized(size: str, full, quick, smoke):
    """The value of ``size`` (one of :data:`SIZES`)."""
    if size not in SIZES:
        raise ValueError(f"a benchmark size is one of {SIZES}, got {size!r}")
    return {"full": full, "quick": quick, "smoke": smoke}[size]


def run_seconds(size: str, full: float) -> float:
    """The simulated length of a benchmark's run whose full size is ``full`` s."""
    return sized(size, full, 100.0, 20.0)


def pings(size: str) -> int:
    """Round trips of the ping-pong baseline (:func:`deploy.bench.bare.ping_pong`)."""
    return sized(size, 2000, 500, 200)


def median_time(fn, repeats: int) -> float:
    """The median wall time of ``fn()`` over ``repeats`` calls (s)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run_core(size: str = "full") -> dict:
    """Ideal solve (2000 s), batch RK4 (10000 runs x 500 s at dt 0.05), LMI solve time."""
    from common import ideal, theory

    scenario = load("paper-field1")
    repeats = sized(size, 7, 3, 1)

    # ideal: solve_ivp time; baseline = the same number of right-hand-side calls made directly
    runs = [ideal.simulate(scenario, duration=2000.0) for _ in range(repeats)]
    solve_s = statistics.median(r.solve_s for r in runs)
    rhs = ideal.closed_loop_rhs(scenario.field, scenario.formation, scenario.gains)
    state = scenario.initial.reshape(6)
    nfev = runs[0].n_rhs
    rhs_s = median_time(lambda: [rhs(0.0, state) for _ in range(nfev)], repeats)

    # batch: ns per system-step; baseline = the 12 exp() calls per step (4 RK4 stages x 3 agents)
    n, duration, dt = sized(size, (10000, 500.0, 0.05), (2000, 100.0, 0.05), (200, 20.0, 0.05))
    initial = ideal.random_initial_conditions(scenario, n, seed=0, spread=1.0)
    batch = ideal.simulate_batch(scenario, initial, duration, dt)
    ns_step = batch.wall_s / (n * batch.steps) * 1e9
    buf = np.random.default_rng(0).random(3 * n)
    exp_s = median_time(lambda: [np.exp(buf) for _ in range(4)], 200)
    ns_exp = exp_s / n * 1e9

    # bound: a fresh LmiSolver each time, so cvxpy's compilation is included
    hess = scenario.field.hessian(scenario.source)
    k = scenario.gains
    clarabel = []

    def one_solve():
        solver = theory.LmiSolver(hess, k.k0, k.k1, k.k2)
        res = solver.solve(2 * 0.01 * k.k0, 0.01)
        clarabel.append(solver.last_solver_s)
        if not res.feasible:
            raise RuntimeError(f"the benchmark's LMI should be feasible; the solver says {res.status}")

    lmi_s = median_time(one_solve, sized(size, 21, 5, 1))
    return {
        "ideal_2000s_solve_ms": solve_s * 1e3,
        "ideal_rhs_only_ms": rhs_s * 1e3,
        "ideal_solve_over_rhs": solve_s / rhs_s,
        "batch_runs": n,
        "batch_duration_s": duration,
        "batch_ns_per_system_step": ns_step,
        "batch_exp_baseline_ns_per_system_step": ns_exp,
        "batch_over_exp_baseline": ns_step / ns_exp,
        "bound_solve_median_ms": lmi_s * 1e3,
        "bound_clarabel_only_median_ms": statistics.median(clarabel) * 1e3,
        "bound_over_clarabel": lmi_s / statistics.median(clarabel),
    }
