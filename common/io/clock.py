"""Clocks: the one owner of a run's time.

Simulated time ``t`` counts from the run's common start. Everything that waits, schedules or
converts between wall and simulated time asks a :class:`Clock`:

- :meth:`Clock.now` -- simulated seconds since the start;
- :meth:`Clock.at` -- run a callable at a simulated time (process faults, a pause's end);
- :meth:`Clock.deliver_at` -- the same for a delayed delivery to a role, which on a virtual clock
  wakes nobody by itself (:meth:`VirtualClock.next_wake`);
- :meth:`Clock.wait` -- block until a condition holds, a simulated time passes, or a stop event.

:class:`WallClock` maps simulated time to the wall through ``time_scale`` (simulated seconds per
wall second); this module is the only place in triseek that divides or multiplies by
``time_scale`` (the packet emulator too reads its times from a :class:`WallClock`).
:class:`VirtualClock` only moves when the in-process scheduler moves it (it owns that
scheduler's event heap), so a run takes no wall time. :class:`LockstepClock` is virtual time
agreed over Zenoh: it moves when the run's coordinator says so.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from typing import Callable

log = logging.getLogger("triseek.clock")

#: Longest single wall wait (s) inside :meth:`WallClock.wait`: how soon a stop event set by
#: another thread is noticed by a waiter that nothing else wakes.
STOP_POLL_S = 0.1


#: Wall seconds a wall-clock agent's field query may always wait, even when its step is
#: already late (:func:`agents.drive.wall.drive`; the judge follows the same rule).
QUERY_MIN_WAIT_S = 0.1


def sim_span(wall_seconds: float, time_scale: float) -> float:
    """Simulated seconds that ``wall_seconds`` of wall time cover at ``time_scale`` (a finished
    run's, judged from its trace)."""
    return wall_seconds * time_scale


def wall_span(sim_seconds: float, time_scale: float) -> float:
    """Wall seconds that ``sim_seconds`` of simulated time last at ``time_scale``, for a run that
    has no clock yet (a benchmark's pacing before the run)."""
    return sim_seconds / time_scale


class Interrupted(Exception):
    """A wait ended because the process was asked to stop (SIGTERM/SIGINT, or the run's stop)."""


class Clock(ABC):
    """Simulated time of one run."""

    @abstractmethod
    def now(self) -> float:
        """Simulated seconds since the run's start."""

    @abstractmethod
    def at(self, t: float, fn: Callable, *args) -> None:
        """Call ``fn(*args)`` at simulated time ``t`` (as soon as possible if ``t`` has passed)."""

    def deliver_at(self, t: float, to: str, fn: Callable, *args) -> None:
        """Call ``fn(*args)``, a delivery to role ``to``, at simulated time ``t``. On the wall it
        is :meth:`at`; a virtual clock runs it in its place among the other calls, but it wakes
        nobody by itself (:meth:`VirtualClock.next_wake`)."""
        self.at(t, fn, *args)

    @abstractmethod
    def wait(self, ready: Callable[[], bool] | None, until: float, stop: threading.Event | None = None,
             cond: threading.Condition | None = None) -> bool:
        """Block until ``ready()`` holds (``True``) or simulated time ``until`` comes (``False``).

        ``cond``: the condition variable whose ``notify`` signals that ``ready`` may have changed
        (held by the caller when given). Raises :class:`Interrupted` when ``stop`` is set."""

    @abstractmethod
    def wall(self) -> float:
        """The stamp a sender puts in a message's ``wall`` field."""

    @abstractmethod
    def sim_of_wall(self, wall: float) -> float:
        """Simulated time of a message's ``wall`` stamp."""

    def close(self) -> None:
        """Release what the clock holds (threads); pending calls are dropped."""


class WallClock(Clock):
    """Simulated time ``(wall - start) * time_scale``; ``start_wall`` is a Unix time (s).

    The start is converted once to the monotonic clock, so later steps of the system clock do
    not move the run's grid. :meth:`at` runs its calls on one thread of its own, started on
    first use (no periodic wake-ups: it sleeps until the next call is due); a call that raises
    is counted in :attr:`errors` and logged, never silently lost, and never stops the others.
    """

    def __init__(self, start_wall: float, time_scale: float, name: str = "clock"):
        if not (isinstance(time_scale, (int, float)) and math.isfinite(time_scale) and time_scale > 0):
            raise ValueError(f"time_scale must be a positive finite number, got {time_scale!r}")
        self.time_scale = float(time_scale)
        self.start_wall = float(start_wall)
        self.name = name
        self._start_mono = time.monotonic() + (self.start_wall - time.time())
        self.errors = 0  # scheduled calls that raised
        self.late_calls = 0  # calls scheduled after close (dropped)
        self._timers: _Timers | None = None
        self._closed = False
        self._lock = threading.Lock()

    # -- conversions: the only place time_scale is applied --------------------------------
    def now(self) -> float:
        return self.sim_of_mono(time.monotonic())

    def mono_of(self, t: float) -> float:
        """The :func:`time.monotonic` reading at simulated time ``t``."""
        return self._start_mono + self.wall_span(t)

    def wall_remaining(self, t: float) -> float:
        """Wall seconds from now until simulated time ``t`` (negative if past)."""
        return self.mono_of(t) - time.monotonic()

    def sim_of_mono(self, mono: float) -> float:
        """Simulated time at ``mono``, a :func:`time.monotonic` reading (a packet's arrival)."""
        return (mono - self._start_mono) * self.time_scale

    def wall_span(self, sim_seconds: float) -> float:
        """Wall seconds that ``sim_seconds`` of simulated time last (a link's emulated delay)."""
        return wall_span(sim_seconds, self.time_scale)

    def sim_of_wall(self, wall: float) -> float:
        return (wall - self.start_wall) * self.time_scale

    def wall(self) -> float:
        return time.time()

    # -- waiting and scheduling ---------------------------------------------------------------
    def wait(self, ready, until, stop=None, cond=None) -> bool:
        while True:
            if ready is not None and ready():
                return True
            if stop is not None and stop.is_set():
                raise Interrupted()
            remaining = self.wall_remaining(until)
            if remaining <= 0:
                return bool(ready is not None and ready())
            if cond is not None:  # a stop does not notify cond: look at it now and then
                cond.wait(min(remaining, STOP_POLL_S) if stop is not None else remaining)
            elif stop is not None:
                stop.wait(remaining)  # returns at once when stop is set: no periodic wake-up
            else:
                time.sleep(remaining)

    def at(self, t: float, fn, *args) -> None:
        with self._lock:
            if self._closed:  # a delivery after the end: counted and logged, never run
                self.late_calls += 1
                log.info("%s: closed; a call scheduled for t=%.3f s is dropped", self.name, t)
                return
            if self._timers is None:
                self._timers = _Timers(self, f"{self.name}-timers")
            self._timers.push(self.mono_of(t), fn, args)

    def run_pending(self) -> None:
        """Close, running every call still scheduled now (a service's last answers before it reports)."""
        self._close(run_pending=True)

    def close(self) -> None:
        self._close(run_pending=False)

    def _close(self, run_pending: bool) -> None:
        with self._lock:
            self._closed = True
            timers, self._timers = self._timers, None
        if timers is not None:
            timers.close(run_pending=run_pending)

    def _failed(self, fn, err: Exception) -> None:
        self.errors += 1
        log.error("%s: a scheduled call %s failed: %s: %s", self.name, getattr(fn, "__qualname__", fn),
                  type(err).__name__, err)


class _Timers:
    """One thread and a heap of (monotonic time, call): the wall clock's :meth:`WallClock.at`."""

    def __init__(self, clock: WallClock, name: str):
        self._clock = clock
        self._n = itertools.count()
        self._heap: list = []
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def push(self, mono: float, fn, args) -> None:
        with self._cond:
            heapq.heappush(self._heap, (mono, next(self._n), fn, args))
            self._cond.notify()

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._closed and (not self._heap or self._heap[0][0] > time.monotonic()):
                    self._cond.wait(None if not self._heap else self._heap[0][0] - time.monotonic())
                if self._closed:
                    return
                _t, _n, fn, args = heapq.heappop(self._heap)
            self._call(fn, args)

    def _call(self, fn, args) -> None:
        try:
            fn(*args)
        except Exception as err:  # counted and logged; one failing call must not stop the others
            self._clock._failed(fn, err)

    def close(self, run_pending: bool = False) -> None:
        with self._cond:
            self._closed = True
            pending = [heapq.heappop(self._heap) for _ in range(len(self._heap))] if run_pending else []
            self._cond.notify()
        self._thread.join(5.0)  # let a call already running finish
        for _t, _n, fn, args in pending:
            self._call(fn, args)


class VirtualClock(Clock):
    """Simulated time that only the in-process scheduler advances; it owns the scheduler's
    events (:meth:`at`, :meth:`deliver_at`), run in time order, ties in the order they were
    scheduled.

    A delivery changes what its receiver does only if the receiver is waiting for a condition
    (:class:`~agents.step.WaitFor`): any other operation -- a sleep, a field query -- ends at a time
    fixed when it began. So the time to move to next (:meth:`next_wake`) counts a delivery only
    for the receivers that wait; the others take theirs, each at its own time and in order, when
    time next moves past it (:meth:`run_events`)."""

    def __init__(self) -> None:
        self.t = 0.0
        self._events: list = []  # (t, n, fn, args, to): every call, in the order they run
        self._n = itertools.count()
        self._loud: list = []  # (t, n) of the calls that are not deliveries
        self._mail: dict[str, list] = {}  # receiver -> (t, n) of its deliveries

    def now(self) -> float:
        return self.t

    def wall(self) -> float:
        """In the virtual world a message's ``wall`` stamp is simulated time itself."""
        return self.t

    def sim_of_wall(self, wall: float) -> float:
        return wall

    def at(self, t: float, fn, *args) -> None:
        self._push(t, None, fn, args)

    def deliver_at(self, t: float, to: str, fn, *args) -> None:
        self._push(t, to, fn, args)

    def _push(self, t: float, to: str | None, fn, args) -> None:
        entry = (max(t, self.t), next(self._n), fn, args, to)
        heapq.heappush(self._events, entry)
        heapq.heappush(self._loud if to is None else self._mail.setdefault(to, []), entry[:2])

    def _pop(self):
        """The earliest call, out of its own heap too (it is that heap's earliest as well)."""
        t, _n, fn, args, to = heapq.heappop(self._events)
        heapq.heappop(self._loud if to is None else self._mail[to])
        return t, fn, args

    def next_event(self) -> float:
        """Simulated time of the earliest scheduled call (``inf`` if none)."""
        return self._events[0][0] if self._events else math.inf

    def next_wake(self, waiting=()) -> float:
        """Simulated time of the earliest call that can change what a process does: any call
        but a delivery, and a delivery to one of the roles ``waiting`` (``inf`` if none)."""
        t = self._loud[0][0] if self._loud else math.inf
        for role in waiting:
            mail = self._mail.get(role)
            if mail and mail[0][0] < t:
                t = mail[0][0]
        return t

    def run_events(self, until: float, inclusive: bool = True) -> None:
        """Run, in order, every call due by ``until`` (before it, if not ``inclusive``), moving
        time to each one's."""
        while self._events and (self._events[0][0] <= until if inclusive else self._events[0][0] < until):
            t, fn, args = self._pop()
            self.advance_to(t)
            fn(*args)

    def advance_to(self, t: float) -> None:
        if t > self.t:
            self.t = t

    def wait(self, ready, until, stop=None, cond=None) -> bool:
        """Run the scheduled calls in order until ``ready()`` holds or ``until`` comes: a single
        thread cannot block, so waiting is letting the world happen."""
        while not (ready is not None and ready()):
            if self.next_event() > until:
                self.advance_to(until)
                return bool(ready is not None and ready())
            t, fn, args = self._pop()
            self.advance_to(t)
            fn(*args)
        return True


class LockstepClock(VirtualClock):
    """Virtual time agreed over Zenoh: this process's simulated time moves only when the
    coordinator's tick says so (:mod:`deploy.run.coordinator`, :mod:`agents.drive.lockstep`). Like the
    in-process clock it owns this process's scheduled calls (delayed deliveries, its pause's
    end), which the driver runs, each at its own time, at the first tick at or after it; nothing
    here reads the wall."""

    def follow(self, t: float) -> None:
        """Time is now ``t`` (a tick, or a message stamped later than the last tick seen)."""
        self.advance_to(t)

    @contextlib.contextmanager
    def showing(self, t: float):
        """Inside the ``with``, :meth:`now` and :meth:`wall` say ``t``; after it, the time again
        (a step's publication run ahead of its time, :mod:`agents.drive.lockstep`)."""
        saved, self.t = self.t, t
        try:
            yield
        finally:
            self.t = saved

    def wait(self, ready, until, stop=None, cond=None) -> bool:
        raise RuntimeError("a process on the lockstep clock does not wait: it reports done and the "
                           "coordinator moves time (agents.drive.lockstep)")
