"""The ideal reference: its own steady state, an analytic check, and RK4 batch agreement."""

import copy

import numpy as np
import pytest

from common import ideal
from common.scenario import parse_scenario


@pytest.fixture
def field1(field1_doc):
    return parse_scenario(field1_doc, "paper-field1.toml")


def _circumradius(tri):
    a = np.linalg.norm(tri[1] - tri[0]); b = np.linalg.norm(tri[2] - tri[1]); c = np.linalg.norm(tri[0] - tri[2])
    area = abs(((tri[1] - tri[0])[0] * (tri[2] - tri[0])[1] - (tri[1] - tri[0])[1] * (tri[2] - tri[0])[0])) / 2
    return a * b * c / (4 * area)


def test_long_run_reaches_its_own_steady_state(field1):
    run = ideal.simulate(field1, duration=2000.0)
    x_ss = ideal.steady_state(field1)
    rep = ideal.report(field1, run, x_ss)
    assert abs(rep["final_error_m"] - rep["steady_state_error_m"]) < 1e-6
    assert run.corollary1_holds
    assert rep["min_abs_det_R"] >= rep["lemma1_lower_bound"] * (1 - 1e-6)


@pytest.mark.parametrize("r2", [[0.2, 0.3464101615137755], [0.0, 0.4], [0.1, 0.25]])
def test_isotropic_steady_state_is_the_circumradius(field1_doc, r2):
    """For f = A exp(-q |x - c|^2), f(x0 + r_i*) = f(x0) puts c at equal distance from all three
    vertices: the steady-state error is the formation triangle's circumradius."""
    doc = copy.deepcopy(field1_doc)
    doc["formation"]["r2"] = r2
    s = parse_scenario(doc, "x.toml")
    tri = np.vstack([[0, 0], s.formation])
    err = np.linalg.norm(ideal.steady_state(s) - s.source)
    assert err == pytest.approx(_circumradius(tri), rel=1e-9)


def test_time_to_within_matches_the_error_curve(field1):
    run = ideal.simulate(field1)
    for radius, t in run.time_to_within.items():
        assert t is not None
        before = run.t < t - 1e-6
        assert np.all(run.error[before] > radius)
        assert np.interp(t, run.t, run.error) == pytest.approx(radius, abs=1e-4)


def test_batch_rk4_agrees_with_solve_ivp(field1):
    initial = ideal.random_initial_conditions(field1, 4, seed=7, spread=2.0)
    batch = ideal.simulate_batch(field1, initial, duration=300.0, dt=0.05)
    for i in range(4):
        run = ideal.simulate(field1, duration=300.0, initial=initial[i])
        assert batch.final_error[i] == pytest.approx(run.error[-1], abs=1e-7)
        if run.time_to_within[1.0] is not None:
            assert batch.time_to_1m[i] == pytest.approx(run.time_to_within[1.0], abs=0.05 + 1e-9)


def test_report_keys(field1):
    run = ideal.simulate(field1, duration=50.0)
    rep = ideal.report(field1, run, ideal.steady_state(field1))
    assert set(rep) == {"scenario", "source", "final_error_m", "steady_state_error_m", "time_to_within_s",
                        "min_abs_det_R", "lemma1_lower_bound", "formation", "duration_s"}
    assert set(rep["time_to_within_s"]) == {"1.0", "0.3"}
    assert rep["time_to_within_s"]["1.0"] is None  # 141 m away after 50 s


def test_every_ideal_computation_has_a_time_limit(field1):
    import time

    start = time.monotonic()
    with pytest.raises(ideal.IdealTimeLimit, match="reached t = "):
        ideal.simulate(field1, duration=1e6, time_limit=0.2)
    initial = ideal.random_initial_conditions(field1, 100, 0, 1.0)
    with pytest.raises(ideal.IdealTimeLimit, match="reached step "):
        ideal.simulate_batch(field1, initial, duration=1e5, dt=0.1, time_limit=0.2)
    assert time.monotonic() - start < 10
    assert issubclass(ideal.IdealTimeLimit, ideal.IdealError) and issubclass(ideal.IdealError, RuntimeError)
