"""A role that lies (with its own key and id) must never stall the others (issue 29, section 1).

The lockstep coordinator fails a run that makes no progress for its stall limit, naming the
agents that owe an answer, and never cuts one that goes on however long it is; an agent fails,
naming the peer, when a tick says that peer published states that never came; and states that
cannot be used -- non-finite, oversized, another copy for a step already held -- are dropped
and counted, never block the genuine ones, and make the run ``degraded``. Stand-in sessions,
in-process, wall time in fractions of a second.
"""

import copy
import threading
import time

import msgpack
import pytest

from agents.drive.lockstep import LockstepAgent, LockstepError
from agents.step import Agent
from common import keys, messages, roster
from common.io.netem import LinkLayer
from deploy.run.coordinator import Coordinator, LockstepFailed
from tests.test_bad_input import inproc_trace  # noqa: F401 (a fixture: an in-process run's trace)
from tests.test_lockstep import _plan, _Sample, _Session

RUN = "insider-stall"
#: The stall limit the tests run with (wall s). The stand-in answering thread is an ordinary
#: thread of this test process: while other tests' lockstep runs keep both cores busy with
#: SCHED_FIFO processes, the kernel gives ordinary ones only 50 ms of each second, and in one
#: CI run it answered nothing for 1.5 s (docs/testing.md, *Failures seen*).
STALL_S = 3.0


def _answering(coordinator, session, stop: threading.Event, quiet: str, after: float, taken: list):
    """A thread answering every tick for every agent (nothing published, each wakes 0.1 s on),
    agent ``quiet`` only for its first ``after`` wall seconds, 10 ms after the tick (a run that
    goes on, not one that keeps a core busy); ``taken`` gets the wall time of each answer handed in."""
    def answer():
        t0, answered = time.monotonic(), 0
        while not stop.is_set() and time.monotonic() - t0 < 30:
            if len(session.ticks) <= answered:
                time.sleep(0.005)
                continue
            tick = session.ticks[answered]
            answered += 1
            time.sleep(0.01)
            for r in roster.AGENTS:
                if r == quiet and time.monotonic() - t0 > after:
                    continue
                coordinator._on_done(_Sample(RUN, messages.Done(r, tick.seq, tick.stamp, 0, tick.stamp + 0.1, False)))
                taken.append(time.monotonic())

    thread = threading.Thread(target=answer, daemon=True)
    thread.start()
    return thread


def test_a_run_that_stops_answering_fails_within_the_stall_limit_naming_who_owes_the_answer():
    """Answers for two stall limits of wall time (many ticks), then none from agent 2: the run
    is not cut while it goes on, and fails one stall limit after the last answer, naming agent 2
    alone (agents 0 and 1 answered the tick)."""
    session = _Session()
    coordinator = Coordinator(session, RUN, _plan({}))
    stop, taken = threading.Event(), []
    t0 = time.monotonic()
    thread = _answering(coordinator, session, stop, "2", 2 * STALL_S, taken)
    try:
        with pytest.raises(LockstepFailed) as err:
            coordinator.run(STALL_S)
    finally:
        stop.set()
        thread.join(5)
    failed_at = time.monotonic()
    seq = session.ticks[-1].seq
    assert str(err.value).startswith(f"stalled at t={session.ticks[-1].stamp:g} s (virtual): no answer to tick "
                                     f"{seq} from agent 2 for {STALL_S:g} s"), err.value
    assert failed_at - t0 >= 2 * STALL_S and seq > 20  # it went on past the stall limit, tick after tick
    assert STALL_S <= failed_at - taken[-1] < STALL_S + 2.0, failed_at - taken[-1]  # bounded once it stopped


# -- the agent's side ---------------------------------------------------------------------------


def _agent(role="0", wait_s=STALL_S):
    from deploy.catalog import load

    scenario = load("paper-field1")
    agent = Agent(role, scenario, RUN, publish=None)
    stepper = LockstepAgent(agent, None, LinkLayer(scenario.faults, scenario.run.seed), RUN, threading.Event())
    stepper.arrivals.wait_s = wait_s
    return agent, stepper


def _state(sender="2", step=1, position=(1.0, 2.0), seq=None):
    return messages.encode(messages.State(sender, step if seq is None else seq, step, step * 0.1, position, 3.0,
                                          None, 0.0, None))


def test_an_agent_fails_naming_the_peer_when_a_tick_says_it_published_states_that_never_came():
    agent, stepper = _agent()
    stepper.arrivals.on_sample("2", keys.state(RUN, "2"), _state(step=1))
    t0 = time.monotonic()
    with pytest.raises(LockstepError) as err:
        stepper.arrivals.take({"1": 0, "2": 2})  # agent 2's answer said 2; one came
    assert time.monotonic() - t0 < STALL_S + 1.0
    assert str(err.value) == (f"the coordinator's tick says agent 2 had published 2 states; 1 came in "
                              f"{STALL_S:g} s"), err.value


def _nan_state() -> bytes:
    d = msgpack.unpackb(_state(step=1))
    d["position"] = [float("nan"), 2.0]
    return msgpack.packb(d)


@pytest.mark.parametrize("what,bad,counted", [
    ("a non-finite position", _nan_state, "bad_messages"),
    ("10 MB", lambda: _state(step=1) + b"\x00" * 10_000_000, "bad_messages"),
    ("a second, different state for the step", lambda: _state(step=1, position=(5.0, 5.0)), "conflicts"),
    ("a position out of reach", lambda: _state(step=1, position=(1e300, 0.0)), "implausible"),
    ("another role's state on its key", lambda: _state(sender="1", step=1), "bad_messages"),
    ("not a message", lambda: b"\xc1garbage", "bad_messages"),
])
def test_a_state_that_cannot_be_used_is_dropped_counted_and_never_blocks_the_genuine_one(what, bad, counted):
    """Agent 2 (its own key and id: the only session the ACL lets publish there) sends a bad
    message among its states, and counts it in its answer: the receiver takes it in its place
    in the order, drops and counts it, and holds agent 2's genuine states."""
    agent, stepper = _agent()
    key = keys.state(RUN, "2")
    stepper.arrivals.on_sample("2", key, _state(step=0, seq=0))
    payload = bad()
    first = what == "a second, different state for the step"
    if first:
        stepper.arrivals.on_sample("2", key, _state(step=1))
    stepper.arrivals.on_sample("2", key, payload)
    if not first:
        stepper.arrivals.on_sample("2", key, _state(step=1))
    stepper.arrivals.take({"2": 0})  # drains the channel, hands on nothing
    assert max(len(p) for _k, p in stepper.arrivals.queues["2"]) <= messages.STATE_MAX_BYTES + 1, what  # kept cut
    t0 = time.monotonic()
    stepper.arrivals.take({"1": 0, "2": 3})
    assert time.monotonic() - t0 < 0.5, what
    stats = agent.stats
    assert getattr(stats, counted) == 1, (what, stats)
    assert stats.bad_messages + stats.conflicts + stats.implausible == 1, (what, stats)
    assert agent.history[2][1].position == (1.0, 2.0) and agent.history[2][0].step == 0, what


def test_the_judge_names_an_agents_dropped_messages_and_makes_the_run_degraded(inproc_trace):
    from common.io.judge import judge

    scenario, tr0 = inproc_trace
    assert judge(tr0, scenario, ideal=False).status == "ok"
    tr = copy.copy(tr0)
    tr.diags = {**tr0.diags, "1": {**tr0.diags["1"], "bad_messages": 3}}
    verdict = judge(tr, scenario, ideal=False)
    assert verdict.status == "degraded"
    assert ("agent 1 dropped 0 implausible and 0 conflicting states, and 3 malformed or oversized messages"
            in verdict.reasons), verdict.reasons
