"""Process faults: the one schedule of a run's crashes and pauses, which every world executes.

A scenario's ``[[faults.processes]]`` (:class:`common.faults.ProcessFault`) say that a role
crashes at ``at``, or is paused over ``[at, at + duration)``. This module is the only place that
turns them into time: the ordered events (:class:`ProcessSchedule`), which of them fall in a
window, what "paused at t" and "crashed by t" mean, what a run names as injected, and how a
paused process's deliveries wait (:class:`Mailbox`). Each world only executes the events, with
its own mechanism:

- in-process (:mod:`agents.inproc`): events on the virtual clock act on the in-memory agents --
  a crash ends the agent's generator and tells its peers, a pause stops scheduling it and holds
  its deliveries in its mailbox until the resume;
- lockstep (:mod:`deploy.run.coordinator`): the coordinator stops virtual time at each fault's instant
  (a :class:`Cursor` through the schedule), the supervisor SIGKILLs a crashed process, and the
  tick tells the agents (:mod:`agents.drive.lockstep`: a paused agent holds its deliveries in its
  mailbox, as in-process);
- wall (:meth:`deploy.run.supervisor.Supervisor.schedule_process_faults`): timers on the run's clock
  send SIGKILL, SIGSTOP and SIGCONT at the events' times.

The field service receives nothing but queries, so its pause and crash act in the field query's
rule of every world (:meth:`common.io.netem.LinkLayer.query_arrival`) through
:meth:`ProcessSchedule.taken_at`: a query arriving while it is paused is taken when it resumes,
one arriving once it has crashed is never taken.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Callable

from common.faults import FaultPlan, ProcessFault

CRASH, PAUSE, RESUME = "crash", "pause", "resume"


@dataclass(frozen=True)
class ProcessEvent:
    """At simulated time ``t``, ``role`` crashes, is paused or resumes (``action``); ``fault`` is
    the plan's entry the event comes from."""

    t: float
    role: str
    action: str
    fault: ProcessFault

    @property
    def until(self) -> float:
        """When the fault ends: a pause's resume time, ``inf`` for a crash."""
        return self.fault.end

    @property
    def text(self) -> str:
        """The fault as a run's status names it (``"agent 2 crashed at t=50 s (injected)"``)."""
        return self.fault.describe()

    @property
    def injects(self) -> bool:
        """Whether this event is a fault's start (a crash or a pause), not a resume."""
        return self.action != RESUME


def _order(e: ProcessEvent) -> tuple:
    # time first; at one instant by role, then crash < pause < resume: every world applies a
    # tie in the same order, which the lockstep run needs to repeat the in-process run
    return (e.t, e.role, e.action, e.until, e.text)


class ProcessSchedule:
    """The process faults of ``plan`` in time order.

    :attr:`events` are every crash, pause and resume; :attr:`starts` the crashes and pauses
    only (the faults as they are injected). Ties are ordered by role, then action."""

    def __init__(self, plan: FaultPlan):
        self.faults: tuple[ProcessFault, ...] = plan.processes  # in the plan's order
        events = [ProcessEvent(p.at, p.role, p.action, p) for p in plan.processes]
        events += [ProcessEvent(p.end, p.role, RESUME, p) for p in plan.processes if p.action == PAUSE]
        self.events: tuple[ProcessEvent, ...] = tuple(sorted(events, key=_order))
        self.starts: tuple[ProcessEvent, ...] = tuple(e for e in self.events if e.injects)
        self._start_times = [e.t for e in self.starts]
        self._pauses = tuple(p for p in plan.processes if p.action == PAUSE)

    @property
    def empty(self) -> bool:
        return not self.faults

    @property
    def injected(self) -> list[str]:
        """What a run that reaches its end has had injected, in the plan's order: the
        descriptions its status names."""
        return [p.describe() for p in self.faults]

    # -- windows ---------------------------------------------------------------------------
    def starts_in(self, after: float, upto: float) -> list[ProcessEvent]:
        """The crashes and pauses that start in ``(after, upto]``, in order."""
        lo = bisect.bisect_right(self._start_times, after)
        hi = bisect.bisect_right(self._start_times, upto)
        return list(self.starts[lo:hi])

    def next_start(self, after: float) -> float:
        """The time of the first crash or pause after ``after`` (``inf``: none)."""
        i = bisect.bisect_right(self._start_times, after)
        return self._start_times[i] if i < len(self._start_times) else math.inf

    # -- one role at one time ----------------------------------------------------------------
    def concerns(self, role: str) -> bool:
        """Whether any fault of the plan crashes or pauses ``role``."""
        return any(p.role == role for p in self.faults)

    def crash_time(self, role: str) -> float:
        """When ``role`` crashes (``inf``: never)."""
        return min((p.at for p in self.faults if p.role == role and p.action == CRASH), default=math.inf)

    def crashed_by(self, role: str, t: float) -> bool:
        return self.crash_time(role) <= t

    def pause_at(self, role: str, t: float) -> ProcessFault | None:
        """The pause of ``role`` that covers ``t`` (``at <= t < end``), or ``None``: ``role`` is
        paused at ``t`` exactly when there is one (a role's pauses never touch)."""
        return next((p for p in self._pauses if p.role == role and p.at <= t < p.end), None)

    def paused(self, role: str, t: float) -> bool:
        return self.pause_at(role, t) is not None

    def pause_open(self, t: float) -> bool:
        """Whether some pause (of any role) has begun by ``t`` and not ended before it -- its
        resume may still be due at ``t``."""
        return any(p.at <= t <= p.end for p in self._pauses)

    def taken_at(self, role: str, t: float) -> float | None:
        """When ``role`` takes what reaches it at ``t``: at ``t``, or when the pause covering ``t``
        ends; ``None`` if it has crashed by then."""
        pause = self.pause_at(role, t)
        if pause is not None:
            t = pause.end
        return None if self.crashed_by(role, t) else t


class Cursor:
    """A world's way through a schedule's crashes and pauses: :meth:`take` hands out those due, in
    order, once each, and :attr:`injected` keeps their descriptions (the run's status)."""

    def __init__(self, schedule: ProcessSchedule):
        self._pending = list(schedule.starts)
        self.injected: list[str] = []

    @property
    def next_time(self) -> float:
        """The time of the next fault not yet taken (``inf``: none)."""
        return self._pending[0].t if self._pending else math.inf

    def take(self, upto: float) -> list[ProcessEvent]:
        """The faults not yet taken that start at or before ``upto``, in order."""
        due = []
        while self._pending and self._pending[0].t <= upto:
            due.append(self._pending.pop(0))
        self.injected.extend(e.text for e in due)
        return due


class Mailbox:
    """The deliveries to one process as its faults leave them: handed on at once while it runs,
    held in order while it is paused and handed on when it resumes, dropped once it has crashed.

    The worlds that pause a process in virtual time (in-process, lockstep) call :meth:`pause`,
    :meth:`resume` and :meth:`crash` at the schedule's events; a real SIGSTOP needs no mailbox."""

    def __init__(self) -> None:
        self.paused = False
        self.crashed = False
        self._held: list[tuple[Callable[[str, bytes], None], str, bytes]] = []

    def deliver(self, callback: Callable[[str, bytes], None], key: str, payload: bytes) -> None:
        if self.crashed:
            return
        if self.paused:
            self._held.append((callback, key, payload))
            return
        callback(key, payload)

    def pause(self) -> bool:
        """Hold deliveries from now on; whether the pause took effect (not when crashed or
        already paused)."""
        if self.crashed or self.paused:
            return False
        self.paused = True
        return True

    def resume(self) -> None:
        """Hand on what was held, in order, and deliver at once again."""
        self.paused = False
        held, self._held = self._held, []
        for callback, key, payload in held:
            callback(key, payload)

    def crash(self) -> None:
        """Drop what is held and everything after."""
        self.crashed = True
        self._held = []
