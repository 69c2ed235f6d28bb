"""The seams: the one network layer (common/io/netem.py) and the clocks (common/io/clock.py)."""

import threading
import time

import pytest

from common import messages, roster
from common.faults import FaultPlan, LinkSpec, ProcessFault
from common.io.clock import Interrupted, LockstepClock, VirtualClock, WallClock
from common.io.netem import FaultyTransport, LinkLayer
from common.io.transport import InMemoryBus, InMemoryTransport

PLAN = FaultPlan(links=(LinkSpec("0", "1", delay=1.5, loss=0.0),),
                 processes=(ProcessFault("field", "crash", at=50.0),))


def _state(seq: int, t: float) -> bytes:
    return messages.encode(messages.State("0", seq, seq, t, (0.0, 0.0), 1.0, None, t))


def _sent_over_the_plans_link() -> tuple[VirtualClock, list]:
    """A state sent at t = 0 over PLAN's 1.5 s link to receiver 1: the clock, and what 1 got (t, seq)."""
    bus, clock = InMemoryBus(), VirtualClock()
    got = []
    rx = FaultyTransport(InMemoryTransport(bus, "1"), "1", LinkLayer(PLAN, seed=1), clock)
    rx.subscribe("k", lambda key, payload: got.append((clock.now(), messages.decode(payload).seq)))
    InMemoryTransport(bus, "0").publish("k", _state(1, 0.0))
    return clock, got


def test_the_layer_delays_on_the_receivers_clock():
    clock, got = _sent_over_the_plans_link()
    assert got == [] and clock.next_event() == 1.5
    clock.run_events(2.0)
    assert got == [(1.5, 1)]


def test_a_delivery_wakes_only_a_receiver_that_waits_and_runs_in_its_place_in_time():
    clock, got = _sent_over_the_plans_link()
    clock.at(3.0, got.append, "fault")
    assert clock.next_wake([]) == 3.0 and clock.next_wake(["0", "2"]) == 3.0  # not theirs
    assert clock.next_wake(["1"]) == 1.5 and clock.next_event() == 1.5  # receiver 1 waits for it
    clock.at(1.0, got.append, "first")
    assert clock.next_wake([]) == 1.0
    clock.run_events(3.0, inclusive=False)  # each at its own time, in order
    assert got == ["first", (1.5, 1)] and clock.now() == 1.5
    clock.run_events(3.0)
    assert got[-1] == "fault" and clock.next_wake(["1"]) == clock.next_event() == float("inf")


def test_packet_mode_applies_no_link_fault_and_keeps_the_process_faults():
    """The one switch: with the network underneath applying link faults, the application must not."""
    app, packet = LinkLayer(PLAN, seed=1), LinkLayer(PLAN, seed=1, applies="packet")
    assert app.fates("0", "1", 1, 0.0) == [1.5] and packet.fates("0", "1", 1, 0.0) == [0.0]
    assert packet.link("0", "1") is None
    # a crashed field service answers nothing, whoever applies the link faults
    assert packet.query_arrival("0", 1, 60.0, 60.0) is None and packet.query_arrival("0", 1, 10.0, 10.0) == 10.0
    with pytest.raises(ValueError, match="applied by one of"):
        LinkLayer(PLAN, seed=1, applies="kernel")


def test_a_message_before_the_clock_is_counted_not_silently_unfaulted():
    bus = InMemoryBus()
    got = []
    rx = FaultyTransport(InMemoryTransport(bus, "1"), "1", LinkLayer(PLAN, seed=1), clock=None)
    rx.subscribe("k", lambda key, payload: got.append(payload))
    InMemoryTransport(bus, "0").publish("k", _state(1, 0.0))
    assert len(got) == 1 and rx.unfaulted == 1


def test_wall_clock_calls_run_in_order_and_failures_are_counted():
    clock = WallClock(time.time(), 100.0, "t")
    done = threading.Event()
    order = []

    def boom():
        raise RuntimeError("a delivery that fails")

    try:
        t0 = clock.now()  # one reading: the calls keep their order however long each at() takes
        clock.at(t0 + 2.0, order.append, "second")
        clock.at(t0 + 1.0, boom)
        clock.at(t0 + 0.5, order.append, "first")
        clock.at(t0 + 3.0, done.set)
        assert done.wait(10)
        assert order == ["first", "second"] and clock.errors == 1
    finally:
        clock.close()
    clock.at(clock.now(), order.append, "after close")  # dropped, counted
    assert clock.late_calls == 1 and order == ["first", "second"]


def test_wall_waits_honour_the_stop_event():
    clock, stop = WallClock(time.time(), 1.0), threading.Event()
    threading.Timer(0.2, stop.set).start()
    t0 = time.monotonic()
    with pytest.raises(Interrupted):
        clock.wait(None, clock.now() + 60.0, stop)  # a sleep of a minute, stopped after 0.2 s
    assert time.monotonic() - t0 < 5
    cond, stop2 = threading.Condition(), threading.Event()
    threading.Timer(0.2, stop2.set).start()
    with cond, pytest.raises(Interrupted):
        clock.wait(lambda: False, clock.now() + 60.0, stop2, cond)


def test_the_lockstep_clock_moves_only_when_told():
    clock = LockstepClock()
    hits = []
    clock.at(2.0, hits.append, 2.0)
    clock.follow(1.0)
    clock.run_events(clock.now())
    assert clock.now() == 1.0 and hits == [] and clock.next_event() == 2.0
    clock.follow(0.5)  # never backwards
    assert clock.now() == 1.0
    with pytest.raises(RuntimeError, match="does not wait"):
        clock.wait(None, 3.0)


def test_roster_needs():
    assert roster.needs("0", "local") == ("1", "2") and roster.needs("2", "local") == ("0", "1")
    assert roster.needs("0", "leader") == ("1", "2") and roster.needs("1", "leader") == ("0",)
    with pytest.raises(ValueError):
        roster.index("field")
