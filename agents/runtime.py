"""The distributed driver: carries out an :class:`~agents.step.Agent`'s operations on the wall
clock, over a real transport, with messages arriving on another thread."""

from __future__ import annotations

import threading
import time

from agents.step import Agent, Query, SleepUntil, WaitFor
from common.clock import WallClock


#: Wall seconds a field query may always wait, even when its step is already late.
QUERY_MIN_WAIT_S = 0.1


class FaultyLinks:
    """The scenario's link faults as this agent's receivers apply them on the wall clock: states
    from peers (:meth:`on_state`) and replies from the field service (:meth:`query`), with the
    same per-message decisions as the in-process world (:mod:`common.faults`)."""

    def __init__(self, agent: Agent, inbox: "Inbox", transport, links, delay_line):
        self.agent, self.inbox, self.transport, self.links, self.delay_line = agent, inbox, transport, links, delay_line
        self.ts = agent.scenario.run.time_scale

    def _sim(self, wall: float) -> float:
        clock = self.agent.clock
        return clock.sim_of_wall(wall) if clock is not None else 0.0

    def on_state(self, key: str, payload: bytes) -> None:
        from common.faults import peek

        sender, seq, wall = peek(payload)
        link = self.links.get(sender, self.agent.role) if sender else None
        if link is None:
            self.inbox.deliver(key, payload)
            return
        now = time.time()
        for delay in link.decide(seq, self._sim(wall)):
            if delay == 0.0:
                self.inbox.deliver(key, payload)
            else:
                self.delay_line.at(now + delay / self.ts, self.inbox.deliver, key, payload)

    def query(self, key: str, payload: bytes, timeout: float, until_deadline: float) -> bytes | None:
        """The field query under the scenario's faults. ``until_deadline``: wall seconds to the
        step's deadline (negative for a late agent); ``timeout`` (longer, for host stalls) bounds
        the wait for the real reply.

        The rule of the in-process world (:meth:`agents.inproc.World.query`): the reply counts if
        the injected delays -- query link, a pause of the field service, reply link -- end by the
        deadline (for a late agent: only without injected delay). The field service applies the
        query link's delay (and a pause is a real SIGSTOP); the same decisions, made here from the
        same (seed, link, seq, send time) and the same plan, tell the agent when the reply would
        count, so it never waits for one that cannot."""
        from common.faults import peek

        plan = self.agent.scenario.faults
        q_link = self.links.get(self.agent.role, "field")
        r_link = self.links.get("field", self.agent.role)
        field_faults = bool(plan.pauses("field")) or plan.crash_time("field") < float("inf")
        if q_link is None and r_link is None and not field_faults:
            return self.transport.query(key, payload, timeout)
        t0 = time.monotonic()
        now = self._sim(time.time())
        budget = max(until_deadline, 0.0) * self.ts  # simulated seconds of injected delay allowed

        def give_up():  # the agent waits in vain until its deadline, as in-process
            time.sleep(max(until_deadline - (time.monotonic() - t0), 0.0))
            return None

        _me, qseq, qwall = peek(payload)
        d1 = q_link.decide(qseq, self._sim(qwall)) if q_link is not None else [0.0]
        if not d1:
            return give_up()  # lost on the way: the field service never sees it
        t_arr = now + min(d1)
        for p in plan.pauses("field"):
            if p.at <= t_arr < p.end:
                t_arr = p.end
        if t_arr >= plan.crash_time("field"):
            return give_up()
        if t_arr - now > budget + 1e-9:
            # the field service still takes and answers it (its reply numbers advance, as
            # in-process), but the answer cannot count: do not wait for it
            threading.Thread(target=self.transport.query, args=(key, payload, timeout), daemon=True).start()
            return give_up()
        reply = self.transport.query(key, payload, timeout)
        if reply is None:
            return give_up()
        if r_link is not None:
            _sender, seq, wall = peek(reply)
            d2 = r_link.decide(seq, self._sim(wall))
            if not d2 or t_arr - now + min(d2) > budget + 1e-9:
                return give_up()
            time.sleep(min(d2) / self.ts)
        return reply


class Interrupted(Exception):
    """The process was asked to stop (SIGTERM/SIGINT) mid-run."""


class Inbox:
    """Serialises the agent's state: transport callbacks and the agent's own code never overlap.

    The agent's publications are queued (``outbox``) and sent by :func:`drive` after the lock is
    released, so a blocking ``put`` can never wait on a receive callback that waits on the lock.
    """

    def __init__(self, agent: Agent):
        self.agent = agent
        self.cond = threading.Condition(threading.RLock())
        self.outbox: list[tuple[str, bytes]] = []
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
            self.cond.notify_all()


def drive(agent: Agent, inbox: Inbox, transport, clock: WallClock, stop: threading.Event, query=None) -> None:
    """Run ``agent.run()`` to the end; raises :class:`Interrupted` if ``stop`` is set.

    ``query(key, payload, timeout, until_deadline)`` replaces ``transport.query`` (fault
    injection on the field links)."""
    query = query or (lambda key, payload, timeout, _until: transport.query(key, payload, timeout))
    gen = agent.run()
    with inbox.cond:
        op = next(gen)
    inbox.flush(transport)
    while True:
        if stop.is_set():
            raise Interrupted()
        if isinstance(op, SleepUntil):
            remaining = clock.wall_remaining(op.t)
            while remaining > 0:
                if stop.wait(remaining):
                    raise Interrupted()
                remaining = clock.wall_remaining(op.t)
            result = None
        elif isinstance(op, Query):
            # A late agent still wants its measurement: give the query at least QUERY_MIN_WAIT_S
            # (longer than this VM's usual stalls) rather than failing it outright.
            until = clock.wall_remaining(op.deadline)
            result = query(op.key, op.payload, max(until, QUERY_MIN_WAIT_S), until)
        elif isinstance(op, WaitFor):
            with inbox.cond:
                result = inbox.cond.wait_for(op.ready, timeout=max(clock.wall_remaining(op.deadline), 0.0))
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
