"""The delay-aware bound (docs/delay-bound.md) against the runs of the shipped study.

Every run of deploy/sweeps/delay-compensation.toml that the derivation covers -- its final
window's information age has a finite bound, it formed g at every step there -- must end inside
the bound at that age: a run outside is a bug in the derivation or the code. Checked on the
committed results (every run) and on the study's points at the smallest delays re-run now
(which must also reproduce the committed rows, so the committed results are this code's: bit for
bit on the arithmetic that wrote them, else as tests/reference.py says).
"""

import concurrent.futures
import json
import multiprocessing

import pytest

from common.theory import bound_report, delay_margin
from deploy.study.boundcheck import check_runs, load_rows
from deploy.study.sweep import load_sweep, run_point, sweep_tasks
from tests.conftest import ROOT
from tests.reference import differing, faulted_floats

STUDY = ROOT / "deploy" / "sweeps" / "delay-compensation.toml"
RESULTS = ROOT / "deploy" / "sweeps" / "delay-compensation-results" / "results.json"
#: the disc the field constants are taken on (docs/delay-bound.md, D1)
DISC_M = 20.0


@pytest.fixture(scope="module")
def study():
    sweep = load_sweep(STUDY)
    return sweep, bound_report(sweep.base, disc_radius=DISC_M)


def _key(row):
    return tuple(row[k] for k in ("delay", "loss", "estimator", "network.min_sine", "network.compensation", "seed"))


def test_every_committed_run_ends_inside_the_bound_where_the_derivation_covers_it(study):
    sweep, base = study
    rows = load_rows(RESULTS)
    assert sorted(map(_key, rows)) == sorted(map(_key, sweep.points()))
    check = check_runs(sweep.base, base, rows)
    assert not check["outside"], check["outside"][:5]
    # not vacuous: the a-priori bound covers every ungated lossless run its margin reaches ...
    margin = min(delay_margin(sweep.base, c, base=base, estimator=e)["delay_margin_s"]
                 for e in ("latest", "aligned") for c in ("none", "predict"))
    reachable = [r for r in rows if r["loss"] == 0 and r["network.min_sine"] == 0
                 and r["info_age_final_s"] is not None and r["info_age_final_s"] <= margin]
    assert len(reachable) >= 4 * len(sweep.seeds) * 2  # delays 0 and 0.05, both estimators and compensations
    assert check["a_priori"]["covered"] >= len(reachable)
    # ... and, given the speed each run settled at, runs far beyond it
    assert check["given_speed"]["covered"] > check["a_priori"]["covered"]
    assert check["given_speed"]["largest_age_covered_s"] >= 1.0


def test_the_smallest_delays_rerun_now_give_the_committed_rows_and_stay_inside(study, tmp_path):
    sweep, base = study
    committed = {_key(r): r for r in load_rows(RESULTS)}
    points, tasks, _refs = sweep_tasks(sweep, tmp_path)
    # each estimator and each compensation at least once: on time (0.05 s arrives within its
    # step: the a-priori bound covers it), the plain law with the latest states and prediction
    # with the aligned ones (the throttle is `none` there, tests/test_throttle.py); late and lossy,
    # the plain law and the throttle; the other combinations, the gate and the other seeds are in
    # the committed check
    on_time, lossy = {("latest", "none"), ("aligned", "predict")}, {("latest", "none"), ("aligned", "throttle")}
    chosen = [t for p, t in zip(points, tasks) if p["seed"] == sweep.seeds[0] and p["network.min_sine"] == 0.0
              and (p["estimator"], p["network.compensation"]) in {(0.05, 0.0): on_time, (0.1, 0.9): lossy}.get(
                  (p["delay"], p["loss"]), ())]
    assert len(chosen) == 4
    with concurrent.futures.ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        rows = list(pool.map(run_point, chosen))
    # bit for bit where this machine computes as the one that wrote them, to a few units in the
    # last place where it likely does (tests/reference.py); elsewhere the on-time rows' floats
    # to 1e-9 and the lossy rows' network columns exactly
    on_time = [r for r in rows if r["loss"] == 0.0]
    rule = faulted_floats(json.loads(RESULTS.read_text()), on_time[0], committed[_key(on_time[0])])
    for row in rows:
        floats = rule if row["loss"] != 0.0 else ("exact" if rule == "exact" else "close")
        assert not differing(row, committed[_key(row)], floats), (_key(row), differing(row, committed[_key(row)], floats))
    check = check_runs(sweep.base, base, rows)
    assert not check["outside"], check["outside"]
    assert check["a_priori"]["covered"] >= 2  # delay 0.05, no loss, no gate: both estimators


def test_the_final_window_measures_what_the_bound_assumes():
    import numpy as np

    from common.messages import StepRow
    from common.settling import final_window

    dt, n = 0.1, 2000
    formation = np.array([[0.4, 0.0], [0.2, 0.35]])
    t = np.arange(n + 1) * dt
    x0 = np.stack([100 + 0.001 * t, 100 + 0 * t], -1)  # 1 mm/s
    pos = np.stack([x0, x0 + formation[0], x0 + formation[1] + [0.0, 0.05]], 1)  # agent 2 5 cm off its place
    rows = {r: [StepRow(k, 0, 0, 1.0, 1.0, 0.3 if k == 1950 else 0.0, 1, k) for k in range(n)] for r in "012"}
    w = final_window(pos, rows, np.array([100.0, 100.0]), formation, dt)
    assert w["info_age_final_s"] == 0.3 and w["no_gradient_final_steps"] == 0 and w["unmeasured_final_steps"] == 0
    assert abs(w["speed_final_mps"] - 0.001) < 1e-9 and abs(w["formation_error_final_m"] - 0.05) < 1e-12
    assert abs(w["leader_speed_final_mps"] - 0.001) < 1e-9
    assert abs(w["max_error_final_m"] - 0.2) < 1e-9 and w["final_window_s"] == 100.0
    pos2 = pos.copy()
    pos2[-20:, 1, 0] += np.arange(20) * 0.01 * dt  # a follower 1 cm/s faster at the end: not the leader
    w2 = final_window(pos2, rows, np.array([100.0, 100.0]), formation, dt)
    assert abs(w2["speed_final_mps"] - 0.011) < 1e-9 and abs(w2["leader_speed_final_mps"] - 0.001) < 1e-9
    pos[1990, 1] = np.nan  # a step without a measurement: no speed, and the row says so
    rows["1"][1990] = rows["1"][1990]._replace(published=0)
    w = final_window(pos, rows, np.array([100.0, 100.0]), formation, dt)
    assert w["speed_final_mps"] is None and w["unmeasured_final_steps"] == 1


def test_the_run_shape_is_where_the_leader_started_and_the_flattest_formed_triangle():
    import numpy as np

    from common.settling import FORMING_S, run_shape

    dt, n = 0.1, 300
    x0 = np.zeros((n + 1, 2))
    x0[0] = [3.0, 4.0]  # 5 m from the source at the start
    pos = np.stack([x0, x0 + [0.4, 0.0], x0 + [0.2, 0.35]], 1)
    pos[int(FORMING_S / dt) - 1, 2] = [0.4, 1e-4]  # flat while forming: not counted
    pos[200, 2] = [0.2, 0.02]  # flatter once formed
    pos[250, 1] = np.nan  # a step without a measurement: left out
    shape = run_shape(pos, np.array([0.0, 0.0]), dt)
    assert shape["initial_error_m"] == 5.0
    assert abs(shape["min_sine_after_10s"] - 0.02 / np.hypot(0.2, 0.02)) < 1e-12
    pos[260, 1] = pos[260, 0]  # two robots at one place: flat
    assert run_shape(pos, np.array([0.0, 0.0]), dt)["min_sine_after_10s"] == 0.0


def test_rows_outside_the_assumptions_are_not_covered(study):
    sweep, base = study
    good = {"delay": 0.0, "loss": 0.0, "seed": 1, "estimator": "aligned", "network.min_sine": 0.0,
            "network.compensation": "none", "final_error_m": 0.24, "max_error_final_m": 0.25,
            "info_age_final_s": 0.0, "speed_final_mps": 0.001, "formation_error_final_m": 0.0001,
            "no_gradient_final_steps": 0, "unmeasured_final_steps": 0}
    rows = [good, {**good, "max_error_final_m": 5.0},  # covered, and outside: what the check exists to find
            {**good, "no_gradient_final_steps": 3}, {**good, "info_age_final_s": 30.0},
            {**good, "formation_error_final_m": 1.0}, {**good, "gains.k1": 0.1}]
    check = check_runs(sweep.base, base, rows)
    ap = check["a_priori"]
    assert ap["covered"] == 2 and [r["max_error_final_m"] for r in check["outside"]] == [5.0, 5.0]
    assert sum(ap["not_covered"].values()) == 4 and any("gains.k1" in k for k in ap["not_covered"])
