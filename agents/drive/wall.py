"""The distributed driver: carries out an :class:`~agents.step.Agent`'s operations on a clock,
over a real transport, with messages arriving on another thread."""

from __future__ import annotations

import threading
import time

from agents.step import Agent, Published, Query, SleepUntil, WaitFor
from common.io.clock import QUERY_MIN_WAIT_S, Interrupted, WallClock

__all__ = ["Inbox", "Interrupted", "drive"]


class Inbox:
    """Serialises the agent's state: transport callbacks and the agent's own code never overlap.

    The agent's publications are queued (``outbox``) and sent by :func:`drive` after the lock is
    released, so a blocking ``put`` can never wait on a receive callback that waits on the lock.
    """

    def __init__(self, agent: Agent):
        self.agent = agent
        self.cond = threading.Condition(threading.RLock())
        self.outbox: list[tuple[str, bytes]] = []
        #: what the driver waits for (a WaitFor's ``ready``), if it waits: a message that leaves
        #: it false does not wake the driver (each wake-up costs the host more than the check)
        self.waiting = None
        agent.publish = lambda key, payload: self.outbox.append((key, payload))

    def flush(self, transport) -> None:
        with self.cond:
            pending, self.outbox = self.outbox, []
        for key, payload in pending:
            transport.publish(key, payload)

    def deliver(self, key: str, payload: bytes) -> None:
        recv = time.time()
        with self.cond:
            self.agent.on_message(key, payload, recv)
            if self.waiting is None or self.waiting():
                self.cond.notify_all()


def drive(agent: Agent, inbox: Inbox, transport, clock: WallClock, stop: threading.Event) -> None:
    """Run ``agent.run()`` to the end on ``clock``.

    Parameters
    ----------
    agent : Agent
        The agent whose operations are carried out.
    inbox : Inbox
        Serialises the agent with the transport's callbacks and sends its queued publications.
    transport : FaultyTransport
        The agent's :class:`~common.io.netem.FaultyTransport`: its ``query`` takes the step's
        deadline and applies the field links' faults.
    clock : WallClock
        The run's clock, from the launcher's start time.
    stop : threading.Event
        Set to end the run early.

    Raises
    ------
    Interrupted
        If ``stop`` is set.
    """
    gen = agent.run()
    with inbox.cond:
        op = next(gen)
    inbox.flush(transport)
    while True:
        if stop.is_set():
            raise Interrupted()
        if isinstance(op, Published):
            result = None  # the same instant: no wait, no wake-up to measure
        elif isinstance(op, SleepUntil):
            clock.wait(None, op.t, stop)
            agent.stats.wake_lateness_s.append(-clock.wall_remaining(op.t))  # the host, measured beside the run
            result = None
        elif isinstance(op, Query):
            # A late agent still wants its measurement: give the query at least QUERY_MIN_WAIT_S
            # rather than failing it outright.
            timeout = max(clock.wall_remaining(op.deadline), QUERY_MIN_WAIT_S)
            result = transport.query(op.key, op.payload, timeout, op.deadline)
        elif isinstance(op, WaitFor):
            with inbox.cond:
                inbox.waiting = op.ready
                try:
                    result = clock.wait(op.ready, op.deadline, stop, inbox.cond)
                finally:
                    inbox.waiting = None
        else:
            raise TypeError(f"unknown operation {op!r}")
        with inbox.cond:
            try:
                op = gen.send(result)
            except StopIteration:
                op = None
        inbox.flush(transport)
        if op is None:
            return
