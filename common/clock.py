"""Clocks: simulated time of a run, measured on the wall (scaled) or jumped (virtual).

Simulated time ``t`` counts from the run's common start. A :class:`WallClock` maps it to wall
time through ``time_scale`` (simulated seconds per wall second); a :class:`VirtualClock` only
moves when the in-process scheduler moves it, so a run takes no wall time at all.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Simulated seconds since the run's start."""

    def sleep_until(self, t: float) -> None:
        """Block until simulated time ``t`` (returns at once if it has passed)."""

    def wall_remaining(self, t: float) -> float:
        """Wall seconds from now until simulated time ``t`` (negative if past)."""


class WallClock:
    """Simulated time ``(wall - start) * time_scale``; ``start_wall`` is a Unix time (s).

    The start is converted once to the monotonic clock, so later steps of the system clock do
    not move the run's grid.
    """

    def __init__(self, start_wall: float, time_scale: float):
        if not time_scale > 0:
            raise ValueError(f"time_scale must be positive, got {time_scale}")
        self.time_scale = float(time_scale)
        self.start_wall = float(start_wall)
        self._start_mono = time.monotonic() + (self.start_wall - time.time())

    def now(self) -> float:
        return (time.monotonic() - self._start_mono) * self.time_scale

    def wall_remaining(self, t: float) -> float:
        return self._start_mono + t / self.time_scale - time.monotonic()

    def sleep_until(self, t: float) -> None:
        while True:
            remaining = self.wall_remaining(t)
            if remaining <= 0:
                return
            time.sleep(remaining)

    def to_wall(self, t: float) -> float:
        """Unix time of simulated time ``t``."""
        return self.start_wall + t / self.time_scale

    def sim_of_wall(self, wall: float) -> float:
        """Simulated time of a Unix time."""
        return (wall - self.start_wall) * self.time_scale

    @staticmethod
    def wall() -> float:
        """The stamp a sender puts in a message's ``wall``: Unix time."""
        return time.time()


class VirtualClock:
    """Simulated time that only the in-process scheduler advances (``advance_to``)."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def wall_remaining(self, t: float) -> float:
        return t - self.t

    def sleep_until(self, t: float) -> None:
        self.advance_to(t)

    def wall(self) -> float:
        """In the virtual world a message's ``wall`` stamp is simulated time itself."""
        return self.t

    @staticmethod
    def sim_of_wall(wall: float) -> float:
        return wall

    def advance_to(self, t: float) -> None:
        if t > self.t:
            self.t = t
