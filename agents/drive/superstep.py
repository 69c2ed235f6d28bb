"""Driving an agent in virtual time: as far as its operations can go at one instant.

Both virtual-time worlds -- the in-process scheduler (:func:`agents.inproc.schedule`) and a
process on the lockstep clock (:mod:`agents.drive.lockstep`) -- advance time in *supersteps*: at an
instant ``t`` every agent runs its operations while they can complete at ``t``
(:meth:`Runner.run`), with only the messages delivered before the superstep began; what they
publish is delivered when the superstep ends. Supersteps repeat at ``t`` while they deliver
something, then time jumps to the earliest moment anything can happen (:meth:`Runner.wake_time`,
and the clock's calls that can change what an agent does:
:meth:`~common.io.clock.VirtualClock.next_wake`). Every agent therefore sees the same messages whatever order the agents
run in, which is what lets real processes on the lockstep clock reproduce the in-process run bit
for bit.
"""

from __future__ import annotations

import math
from typing import Callable

from agents.step import Agent, Published, Query, SleepUntil, StepStart, WaitFor

#: ``answer(op) -> (t, reply)``: when a field query is answered (or given up: reply ``None``).
Answer = Callable[[Query], tuple[float, "bytes | None"]]


class Runner:
    """One agent's operation generator, resumed by a virtual-time driver."""

    def __init__(self, agent: Agent, answer: Answer):
        self.agent, self.answer = agent, answer
        self._gen = agent.run()
        self.op = next(self._gen)
        self._answered: tuple[float, bytes | None] | None = None

    @property
    def finished(self) -> bool:
        return self.op is None

    @property
    def waiting(self) -> bool:
        """Whether the pending operation is a :class:`~agents.step.WaitFor`: the only one a
        delivery can end (:meth:`common.io.clock.VirtualClock.next_wake`)."""
        return isinstance(self.op, WaitFor)

    def run(self, now: float) -> bool:
        """Resume the agent while its operation can complete at ``now``; whether it moved."""
        progressed = False
        op = self.op
        while op is not None:
            if isinstance(op, SleepUntil) and op.t <= now:
                result = None
            elif isinstance(op, Query):
                if self._answered is None:
                    self._answered = self.answer(op)  # asked once, when the query is issued
                t_ready, result = self._answered
                if t_ready > now:
                    break
                self._answered = None
            elif isinstance(op, WaitFor) and (op.ready() or op.deadline <= now):
                result = op.ready()
            else:
                break
            progressed = True
            try:
                op = self._gen.send(result)
            except StopIteration:
                op = None
        self.op = op
        return progressed

    def run_ahead(self) -> bool:
        """If the pending operation is a :class:`~agents.step.StepStart`, carry out the step's
        publication now, ahead of its time, up to the :class:`~agents.step.Published` that follows
        (the caller shows the agent the step's time meanwhile). Whether it did."""
        op = self.op
        if type(op) is not StepStart:
            return False
        nxt = self._gen.send(None)
        if not (type(nxt) is Published and nxt.t == op.t):
            raise RuntimeError(f"the agent's {op!r} was followed by {nxt!r}, not by its Published")
        self.op = nxt
        return True

    def wake_time(self, now: float) -> float:
        """The earliest simulated time the pending operation can complete (``inf`` when finished)."""
        op = self.op
        if op is None:
            return math.inf
        if isinstance(op, Query):
            return self._answered[0] if self._answered is not None else now
        return op.t if isinstance(op, SleepUntil) else op.deadline

    def close(self) -> None:
        """The agent's process is gone (crashed): its generator ends here."""
        self._gen.close()
        self.op = None
        self._answered = None
