"""The throttle compensation (docs/throttle.md): the paper's law bit for bit on fresh data, a
leader that never moves faster than its cap, the cap's pieces, and the bound it makes finite."""

import copy
import json
import math

import msgpack
import numpy as np
import pytest

from agents.inproc import run_inproc
from common import messages, roster
from common.law import (THROTTLE_BUDGET_FRACTION, THROTTLE_FREE_STEPS, Gains, capped, throttle_budget, throttle_cap,
                        tracking_velocity)
from common.scenario import parse_scenario
from tests.conftest import triseek_main

#: the disc the field constants are taken on (docs/delay-bound.md, D1)
DISC_M = 20.0


def _scenario(doc, compensation, duration, gradient="local", estimator="latest", delay=None):
    doc = copy.deepcopy(doc)
    doc.setdefault("network", {}).update(compensation=compensation, gradient=gradient, estimator=estimator)
    doc["run"]["duration"] = duration
    if delay is not None:
        doc["faults"] = {"links": [{"from": a, "to": b, "delay": delay} for a in roster.AGENTS for b in roster.AGENTS
                                   if a != b]}
    return parse_scenario(doc, f"{compensation}.toml")


@pytest.mark.parametrize("gradient,estimator", [("local", "latest"), ("local", "aligned"), ("leader", "latest")])
def test_on_fresh_data_throttle_is_the_paper_law_bit_for_bit(field1_doc, gradient, estimator):
    states = []

    def tap(key, payload, t):
        if "/state" in key:
            states.append(payload)

    none = run_inproc(_scenario(field1_doc, "none", 60.0, gradient, estimator))
    throttled = run_inproc(_scenario(field1_doc, "throttle", 60.0, gradient, estimator), tap=tap)
    assert np.array_equal(none.positions, throttled.positions)
    assert none.final_error_m == throttled.final_error_m
    assert not throttled.agents[0].speed_caps and not any(a.tracking for a in throttled.agents)
    # on time a follower's last move was based on the leader's state of the step before
    for payload in states:
        s = messages.decode(payload)
        if s.sender != roster.LEADER:
            assert s.leader_stamp == (None if s.step == 0 else (s.step - 1) * 0.1), s
        else:
            assert "leader_stamp" not in msgpack.unpackb(payload)


def test_a_delayed_leader_moves_no_faster_than_its_cap_and_its_followers_stay_on_station(field1_doc):
    dt, delay = 0.1, 5.0
    runs = {c: run_inproc(_scenario(field1_doc, c, 150.0, estimator="aligned", delay=delay)) for c in ("none", "throttle")}
    run = runs["throttle"]
    caps = run.agents[0].speed_caps
    x0 = run.positions[:, 0]
    assert len(caps) > 1000 and min(caps.values()) == 0.0  # active, and at times it holds the leader still
    speeds = {k: float(np.linalg.norm(x0[k + 1] - x0[k])) / dt for k in caps}
    assert all(speeds[k] <= cap * (1 + 1e-12) + 1e-12 for k, cap in caps.items())
    assert all(a.tracking for a in run.agents[1:])
    # the leader never leaves the budget around a position older than the free steps that a
    # follower's plan may still be based on (here: at least 2 delay + 2 steps back)
    budget = throttle_budget(run.agents[0].scenario.formation)
    lag = int(round(2 * delay / dt)) + 1  # a report's leader stamp, a delay old when sent, arrives a delay later
    far = max(float(np.max(np.linalg.norm(x0[k - lag:k - THROTTLE_FREE_STEPS] - x0[k + 1], axis=-1)))
              for k in range(lag + 600, len(x0) - 1))
    assert far <= budget * (1 + 1e-9), (far, budget)

    def formation_error(r):
        rel = r.positions[:, 1:] - r.positions[:, :1]
        return float(np.nanmedian(np.linalg.norm(rel - run.agents[0].scenario.formation, axis=-1)[600:]))

    assert formation_error(run) < formation_error(runs["none"]) / 3


def test_the_cap_is_what_the_budget_leaves():
    path = np.array([[0.0, 0.0], [0.01, 0.0], [0.02, 0.0], [0.03, 0.0]])
    assert throttle_cap(path, (0.03, 0.0), 2, 1, 0.05, 0.1) == math.inf  # nothing protected
    assert throttle_cap(path, (0.03, 0.0), 0, 3, 0.05, 0.1) == pytest.approx(0.2)  # (0.05 - 0.03) / 0.1
    assert throttle_cap(path, (0.03, 0.0), 1, 2, 0.05, 0.1) == pytest.approx(0.3)
    assert throttle_cap(path, (0.08, 0.0), 0, 3, 0.05, 0.1) == 0.0  # beyond the budget already: hold
    v = (0.3, -0.4)
    assert capped(v, 0.5) is v and capped(v, math.inf) is v  # untouched, so fresh runs stay bit for bit
    assert capped(v, 0.25) == pytest.approx((0.15, -0.2)) and capped(v, 0.0) == (0.0, -0.0)
    formation = ((0.4, 0.0), (0.2, 0.3464101615137755))
    assert throttle_budget(formation) == pytest.approx(THROTTLE_BUDGET_FRACTION * 0.4 * math.sqrt(0.5), rel=1e-12)


def test_a_tracking_follower_closes_on_its_planned_aim_by_one_minus_k_dt_whatever_the_aim_does():
    gains, formation, dt = Gains(0.7, 0.05, 0.08), ((0.4, 0.0), (0.2, 0.35)), 0.1
    rng = np.random.default_rng(3)
    for i in (1, 2):
        k = gains.k1 if i == 1 else gains.k2
        x, aim = np.array([3.0, -1.0]), np.array([0.0, 0.0])
        for _ in range(20):
            nxt = aim + rng.normal(0, 0.5, 2)  # the aim jumps as information arrives
            off = x - aim - formation[i - 1]
            x = x + dt * np.array(tracking_velocity(i, tuple(aim), tuple(nxt), tuple(x), formation, gains, dt))
            np.testing.assert_allclose(x - nxt - formation[i - 1], (1 - k * dt) * off, rtol=0, atol=1e-12)
            aim = nxt


@pytest.fixture(scope="module")
def field1_disc():
    from common.theory import bound_report
    from deploy.catalog import load

    s = load("paper-field1")
    return s, bound_report(s, disc_radius=DISC_M)


def test_the_throttle_bound_is_theorem_1s_at_no_delay_and_finite_at_every_delay(field1_disc):
    from common.theory import delay_bound, delay_margin

    s, base = field1_disc
    for est in ("latest", "aligned"):
        r = delay_bound(s, 0.0, "throttle", base=base, estimator=est, hold=0.0)
        assert r["bound_m"] == pytest.approx(base["bound_l2_m"], rel=1e-12), est  # Theorem 1, remainders in the 2-norm
        held = {d: delay_bound(s, d, "throttle", base=base, estimator=est) for d in (0.0, 0.1, 1.0, 10.0, 30.0)}
        assert all(h["bound_m"] is not None and h["status"] == "optimal" for h in held.values()), held
        # past a second the budget, not the age, bounds every displacement: the bound stops growing
        assert held[0.0]["bound_m"] < held[0.1]["bound_m"] < held[1.0]["bound_m"]
        assert held[30.0]["bound_m"] == pytest.approx(held[1.0]["bound_m"], rel=1e-9)
        # the cap's cost: none while no position is ever protected, then the time grows with the delay
        t = [held[d]["time_to_ball_s"] for d in (0.0, 0.1, 1.0, 10.0, 30.0)]
        assert t[0] == held[0.0]["time_to_ball_uncapped_s"] and all(np.diff(t) > 0), t
        m = delay_margin(s, "throttle", base=base, estimator=est)
        assert m["delay_margin_s"] == 3600.0 and m["at_margin"]["bound_m"] == pytest.approx(held[30.0]["bound_m"])


def test_triseek_bound_takes_the_throttle(capsys):
    code, out, _ = triseek_main(capsys, "bound", "paper-field1", "--disc-radius", str(DISC_M), "--delay", "30",
                                "--compensation", "throttle", "--json")
    r = json.loads(out)
    assert code == 0 and r["compensation"] == "throttle" and r["bound_m"] is not None
    assert r["time_to_ball_s"] > r["time_to_ball_uncapped_s"] > 0
