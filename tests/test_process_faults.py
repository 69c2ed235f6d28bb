"""The one process-fault schedule (common/process_faults.py), and the wall world's executor of it
(the supervisor's signals) on a real child process."""

import math
import os
import signal
import subprocess
import sys
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.faults import FaultPlan, ProcessFault
from common.io.clock import VirtualClock
from common.process_faults import CRASH, PAUSE, RESUME, Cursor, Mailbox, ProcessSchedule
from deploy.run.supervisor import Child, Supervisor

PLAN = FaultPlan(processes=(
    ProcessFault("2", "pause", at=12.0, duration=4.0),
    ProcessFault("1", "crash", at=40.0),
    ProcessFault("field", "pause", at=12.0, duration=1.5),
    ProcessFault("0", "crash", at=12.0),
    ProcessFault("field", "crash", at=30.0),
))


def test_events_are_in_time_order_and_ties_by_role_then_action():
    s = ProcessSchedule(PLAN)
    assert [(e.t, e.role, e.action) for e in s.events] == [
        (12.0, "0", CRASH), (12.0, "2", PAUSE), (12.0, "field", PAUSE), (13.5, "field", RESUME),
        (16.0, "2", RESUME), (30.0, "field", CRASH), (40.0, "1", CRASH)]
    assert [e for e in s.events if e.injects] == list(s.starts)
    assert s.starts[1].until == 16.0 and s.starts[0].until == math.inf
    assert s.starts[0].text == "agent 0 crashed at t=12 s (injected)"


def test_injected_names_the_plan_in_its_order():
    """What a run's status names: every fault, in the order the scenario lists them."""
    assert ProcessSchedule(PLAN).injected == [p.describe() for p in PLAN.processes]
    assert ProcessSchedule(FaultPlan()).injected == [] and ProcessSchedule(FaultPlan()).empty


def test_windows_are_open_before_and_closed_after():
    s = ProcessSchedule(PLAN)
    assert [(e.t, e.role) for e in s.starts_in(0.0, 12.0)] == [(12.0, "0"), (12.0, "2"), (12.0, "field")]
    assert s.starts_in(12.0, 30.0)[0].t == 30.0 and len(s.starts_in(12.0, 30.0)) == 1
    assert s.starts_in(30.0, 39.9) == []
    assert s.next_start(0.0) == 12.0 and s.next_start(12.0) == 30.0 and s.next_start(40.0) == math.inf


def test_paused_at_t_means_from_the_start_up_to_but_not_at_the_end():
    s = ProcessSchedule(PLAN)
    assert not s.paused("2", 11.999) and s.paused("2", 12.0) and s.paused("2", 15.999) and not s.paused("2", 16.0)
    assert not s.paused("1", 20.0)
    # a pause still to end at t includes its end instant (its resume may be due then)
    assert s.pause_open(16.0) and not s.pause_open(16.001) and not s.pause_open(11.0)


def test_what_reaches_a_paused_role_is_taken_when_it_resumes_and_never_once_it_crashed():
    s = ProcessSchedule(PLAN)
    assert s.taken_at("field", 5.0) == 5.0
    assert s.taken_at("field", 12.0) == 13.5 and s.taken_at("field", 13.5) == 13.5
    assert s.taken_at("field", 29.9) == 29.9 and s.taken_at("field", 30.0) is None
    assert s.crash_time("field") == 30.0 and s.crash_time("2") == math.inf
    assert s.crashed_by("1", 40.0) and not s.crashed_by("1", 39.0)
    assert s.concerns("field") and not ProcessSchedule(FaultPlan(processes=(PLAN.processes[1],))).concerns("field")


def test_a_pause_that_a_crash_ends_early_takes_nothing_after_the_crash():
    s = ProcessSchedule(FaultPlan(processes=(ProcessFault("field", "pause", at=10.0, duration=5.0),
                                             ProcessFault("field", "crash", at=12.0))))
    assert s.taken_at("field", 9.0) == 9.0 and s.taken_at("field", 11.0) is None


def test_a_cursor_hands_out_each_fault_once_and_keeps_what_it_injected():
    s = ProcessSchedule(PLAN)
    c = Cursor(s)
    assert c.next_time == 12.0 and c.take(11.0) == [] and c.injected == []
    assert [e.role for e in c.take(12.0)] == ["0", "2", "field"]
    assert c.take(12.0) == [] and c.next_time == 30.0
    assert [e.role for e in c.take(math.inf)] == ["field", "1"] and c.next_time == math.inf
    assert c.injected == [e.text for e in s.starts]


@given(st.lists(st.tuples(st.sampled_from(["0", "1", "2", "field"]), st.floats(0.0, 100.0),
                          st.floats(0.01, 10.0)), max_size=6))
def test_every_event_is_in_order_and_every_pause_ends(faults):
    plan = FaultPlan(processes=tuple(ProcessFault(r, "pause", at=a, duration=d) for r, a, d in faults))
    s = ProcessSchedule(plan)
    assert [e.t for e in s.events] == sorted(e.t for e in s.events)
    assert len([e for e in s.events if e.action == RESUME]) == len(faults) == len(s.starts)
    for r, a, d in faults:
        assert s.paused(r, a)


def test_a_mailbox_holds_in_order_while_paused_and_drops_once_crashed():
    got = []
    box = Mailbox()
    deliver = lambda n: box.deliver(lambda key, payload: got.append((key, payload)), "k", n)
    deliver(b"1")
    assert box.pause() and not box.pause()  # already paused: the second takes no effect
    deliver(b"2")
    deliver(b"3")
    assert got == [("k", b"1")]
    box.resume()
    assert got == [("k", b"1"), ("k", b"2"), ("k", b"3")]
    box.pause()
    deliver(b"4")
    box.crash()
    box.resume()
    deliver(b"5")
    assert got[-1] == ("k", b"3") and not box.pause()


def _state(pid: int) -> str | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return None


def test_the_supervisor_signals_the_schedules_events_on_the_runs_clock(tmp_path):
    """The wall world's executor: SIGSTOP, SIGCONT and SIGKILL of a real child at the events'
    times (a virtual clock stands in for the wall clock: the signals are the same)."""
    sup = Supervisor(tmp_path)
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"], start_new_session=True)
    try:
        sup.children.append(Child("1", proc, tmp_path / "agent1.log"))
        said = []
        clock = VirtualClock()
        plan = FaultPlan(processes=(ProcessFault("1", "pause", at=5.0, duration=2.0), ProcessFault("1", "crash", at=9.0)))
        sup.schedule_process_faults(plan, clock, lambda text, level: said.append(text))
        clock.run_events(5.0)
        assert _wait_state(proc.pid, "T") and len(said) == 1 and "signal SIGSTOP" in said[0]
        clock.run_events(7.0)
        assert _wait_state(proc.pid, "S")
        clock.run_events(9.0)
        assert proc.wait(10) == -signal.SIGKILL
        assert sup.injected == [p.describe() for p in plan.processes] and sup.crashed == {"1"}
        sup.check()  # the crash was ours: no failure
        with pytest.raises(ValueError, match="did not start"):
            sup.schedule_process_faults(FaultPlan(processes=(ProcessFault("2", "crash", at=1.0),)), clock, print)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)


def _wait_state(pid: int, want: str, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if _state(pid) == want:
            return True
        time.sleep(0.01)
    return False
