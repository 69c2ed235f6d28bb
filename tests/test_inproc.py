"""The agent step logic in the in-process world (in-memory bus, virtual clock)."""

import copy
import dataclasses

import numpy as np
import pytest

from agents.inproc import run_inproc, schedule
from agents.step import Agent
from common import ideal, keys, messages, roster
from common.io.clock import VirtualClock
from common.scenario import parse_scenario
from common.io.transport import InMemoryBus, InMemoryTransport
from field_service.service import FieldService


@pytest.fixture
def short(field1_doc):
    doc = copy.deepcopy(field1_doc)
    doc["run"]["duration"] = 60.0
    return parse_scenario(doc, "short.toml")


@pytest.mark.parametrize("mode", ["local", "leader"])
def test_inproc_run_is_the_forward_euler_recursion(short, mode):
    s = dataclasses.replace(short, gradient_mode=mode)
    run = run_inproc(s)
    euler = ideal.euler(s)
    assert run.positions.shape == euler.shape
    np.testing.assert_allclose(run.positions, euler, rtol=0, atol=1e-12)
    for agent in run.agents:
        st = agent.stats
        assert st.steps == 600 and st.deadline_misses == 0 and st.bad_messages == 0 and st.no_data_steps == 0


def test_same_seed_same_result_with_noise(short):
    noisy = dataclasses.replace(short, noise_std=0.5)
    a, b = run_inproc(noisy), run_inproc(noisy)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert not np.allclose(a.positions, run_inproc(short).positions)


def _world(scenario, field_handler=None):
    bus = InMemoryBus()
    clock = VirtualClock()
    service = FieldService(scenario)
    InMemoryTransport(bus).serve(keys.field_sample("t"), field_handler or service.reply)
    agents = []
    for role in roster.AGENTS:
        tr = InMemoryTransport(bus, role)
        agent = Agent(role, scenario, "t", publish=tr.publish, clock=clock)
        for expr in agent.subscriptions():
            tr.subscribe(expr, agent.on_message)
        agents.append((agent, tr))
    return bus, clock, agents


def test_a_silent_peer_stops_nobody_and_makes_no_nan(short):
    bus, clock, agents = _world(short)
    # agent 2 is deaf and mute: its publications go nowhere
    agents[2][0].publish = lambda key, payload: None
    schedule(agents, clock, bus)
    a0, a1 = agents[0][0], agents[1][0]
    # waited for it once (step 0), then not again: a peer behind is not waited for
    assert a0.stats.wait_timeouts == 1 and a0.stats.steps == 600
    assert a0.stats.no_gradient_steps == 600 and np.all(np.isfinite(a0.position))
    np.testing.assert_array_equal(a0.position, short.initial[0])  # no g: the leader holds
    # follower 1 has a leader but no g: it keeps the formation (r1 -> r1*)
    r1 = a1.position - a0.position
    assert np.linalg.norm(r1 - short.formation[0]) < 0.1 * np.linalg.norm(short.initial[1] - short.initial[0] - short.formation[0])


def test_garbage_on_the_bus_is_counted_and_dropped(short):
    bus, clock, agents = _world(short)
    a1 = agents[1][0]
    a1.on_message(keys.state("t", 0), b"\x00garbage")
    a1.on_message(keys.state("t", 0), messages.encode(messages.State("2", 1, 1, 0.1, (0.0, 0.0), 1.0)))
    assert a1.stats.bad_messages == 2 and "arrived on" in a1.errors[1]
    schedule(agents, clock, bus)
    assert np.all(np.isfinite(a1.position)) and a1.stats.deadline_misses == 0


def test_field_errors_are_counted_never_fatal(short):
    calls = {"n": 0}
    service = FieldService(short)

    def flaky(payload):
        calls["n"] += 1
        return b"\xc1" if calls["n"] % 7 == 0 else service.reply(payload)

    bus, clock, agents = _world(short, flaky)
    schedule(agents, clock, bus)
    fails = sum(a.stats.field_failures for a, _ in agents)
    assert fails == calls["n"] // 7 and all(np.all(np.isfinite(a.position)) for a, _ in agents)


def test_field_service_rejects_malformed_queries(short):
    service = FieldService(short)
    with pytest.raises(messages.MessageError, match="bad query"):
        messages.decode(service.reply(b"nope"))
    assert service.rejected == 1
    ok = messages.decode(service.reply(messages.encode(messages.FieldQuery("0", 1, 0.0, (100.0, 100.0)))))
    assert ok.value == pytest.approx(1000.0)


def test_a_lost_measurement_does_not_corrupt_the_gradient(short):
    """All three agents lose their field samples for two steps: g comes from the last whole
    samples, so the run stays within centimetres of the lossless one (mixing a new position
    with an old measurement once threw the leader 3.9 m off in two steps)."""
    service = FieldService(short)

    def lossy(payload):
        q = messages.decode(payload)
        return b"\xc1" if 29.75 < q.stamp < 29.95 else service.reply(payload)

    bus, clock, agents = _world(short, lossy)
    schedule(agents, clock, bus)
    a0 = agents[0][0]
    got = {k: (x, y) for k, x, y in a0.trajectory}
    assert sorted(set(range(601)) - set(got)) == [298, 299]
    euler = ideal.euler(short)
    assert np.linalg.norm(np.array(got[600]) - euler[600, 0]) < 0.02
    assert a0.stats.field_failures == 2


def test_implausible_and_conflicting_states_are_counted_and_never_used():
    """Defence in depth: a well-formed state from a (buggy) peer that cannot be true is dropped
    and counted; a second, different state for a step already held never replaces the first."""
    from agents.step import Agent
    from common import keys, messages
    from deploy.catalog import load

    sc = load("paper-field1")
    a = Agent("1", sc, "r", publish=None)
    key = keys.state("r", "0")

    def state(step, pos, meas=1.0):
        return messages.encode(messages.State("0", step + 1, step, 0.1 * step, pos, meas, None, 0.0))

    a.on_message(key, state(3, (0.0, 0.0)))
    a.on_message(key, state(3, (0.0, 0.0)))  # the same again (a duplicate): fine
    a.on_message(key, state(3, (5.0, 5.0)))  # a different one for step 3: a conflict
    a.on_message(key, state(2 ** 62, (0.0, 0.0)))  # far beyond the run
    a.on_message(key, state(4, (1e300, 0.0)))  # finite, but out of reach
    assert a.stats.conflicts == 1 and a.stats.implausible == 2 and a.stats.bad_messages == 0
    assert a.history[0][3].position == (0.0, 0.0) and set(a.history[0]) == {3}
    assert len(a.errors) == 3 and "first kept" in a.errors[0]


def _with(doc, **network):
    doc = copy.deepcopy(doc)
    doc.setdefault("network", {}).update(network)
    return doc


@pytest.mark.parametrize("mode", ["local", "leader"])
def test_prediction_changes_nothing_when_states_are_on_time(field1_doc, mode):
    doc = _with(field1_doc, compensation="predict", gradient=mode)
    doc["run"]["duration"] = 60.0
    s = parse_scenario(doc, "predict.toml")
    np.testing.assert_allclose(run_inproc(s).positions, ideal.euler(s), rtol=0, atol=1e-12)


def _formation_error(scenario, positions):
    """Per step, the larger follower's distance from its place relative to the leader (m)."""
    r = positions[:, 1:] - positions[:, :1]
    return np.nanmax(np.linalg.norm(r - scenario.formation, axis=-1), axis=1)


def test_prediction_keeps_the_followers_on_station_under_delay(field1_doc):
    """10 s of delay on every agent link: followers aiming at the stale leader trail it by
    speed x delay; aiming at its predicted position, they stay close to their places."""
    doc = _with(field1_doc, estimator="aligned")
    doc["run"]["duration"] = 120.0
    doc["faults"] = {"links": [{"from": a, "to": b, "delay": 10.0} for a in roster.AGENTS for b in roster.AGENTS
                               if a != b]}
    err = {}
    for comp in ("none", "predict"):
        s = parse_scenario(_with(doc, compensation=comp), f"{comp}.toml")
        err[comp] = float(np.nanmedian(_formation_error(s, run_inproc(s).positions)[300:]))
    assert err["predict"] < err["none"] / 3, err


def test_a_velocity_beyond_reach_is_implausible(short):
    a = Agent("1", short, "t", publish=lambda k, p: None)
    a.on_message(keys.state("t", 0), messages.encode(messages.State("0", 1, 1, 0.1, (0.0, 0.0), 1.0, None, 0.0,
                                                                    (1e300, 0.0))))
    assert a.stats.implausible == 1 and not a.history[0]


def test_the_record_is_what_the_runs_trace_holds(tmp_path, field1_doc):
    """``InprocRun.record`` (what the lockstep comparisons take) is what ``read_trace`` reads
    back from the trace the same run writes: states, receipts, step rows, diags and counts."""
    from common.io.trace import read_trace

    doc = copy.deepcopy(field1_doc)
    doc["run"]["duration"] = 20.0
    doc["faults"] = {"links": [{"from": "1", "to": "0", "delay": 0.3, "jitter": 0.1, "loss": 0.3, "duplicate": 0.1},
                               {"from": "2", "to": "field", "delay": 0.05, "loss": 0.2}],
                     "processes": [{"role": "2", "action": "crash", "at": 15.0}]}
    path = tmp_path / "t.mcap"
    run = run_inproc(parse_scenario(doc, "record.toml"), trace=path)
    rec, back = run.record, read_trace(path)
    assert set(rec.states) == set(back.states) == set(roster.AGENTS)
    for r in roster.AGENTS:
        assert {k: s.position for k, s in rec.states[r].items()} == {k: s.position for k, s in back.states[r].items()}
        assert len(rec.steps[r]) == len(back.steps[r]) > 0
    assert {r: sorted((row.sender, row.seq) for row in rows) for r, rows in rec.received.items()} == \
        {r: sorted((row.sender, row.seq) for row in rows) for r, rows in back.received.items()}
    assert rec.diags == back.diags and rec.service_diags == back.service_diags and set(rec.diags) == {"0", "1"}
    assert dict(rec.counts) == {topic: back.counts[topic] for topic in rec.counts}
