"""The in-process networked world: the three agents and the field service on an in-memory bus,
driven by a discrete-event scheduler in virtual time, with the scenario's faults.

Same :class:`agents.step.Agent` code as the distributed world; only the transport
(:class:`~common.transport.InMemoryTransport`) and the clock (:class:`~common.clock.VirtualClock`)
differ. A link without faults delivers at once, in a fixed order, so a fault-free run is
deterministic and exactly the forward-Euler recursion. A link with faults (:mod:`common.faults`)
turns each delivery into a timed event -- delayed, reordered, duplicated or dropped by the same
per-message decisions the distributed receivers make -- and process faults crash or pause an
agent or the field service at their simulated time. The recorder (when a trace is asked for)
sees every publication as it is sent, like the distributed recorder, which no fault touches.
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

from agents.step import AGENTS, Agent, Query, SleepUntil, WaitFor
from common import keys, messages
from common.clock import VirtualClock
from common.faults import Links
from common.scenario import Scenario
from common.trace import TraceWriter
from common.transport import InMemoryBus, InMemoryTransport
from field_service.service import FieldService

#: Simulated seconds between flushes of an in-process run's trace (a crash loses at most these).
TRACE_FLUSH_EVERY_S = 10.0


@dataclass
class InprocRun:
    agents: list[Agent]
    positions: np.ndarray  # (N + 1, 3, 2): agent positions at each step's measurement (NaN: none)
    final_error_m: float
    status: str  # "ok", or "degraded: ..." naming the injected process faults


class World(InMemoryBus):
    """The in-memory bus plus timed events: faulty deliveries, crashes and pauses."""

    def __init__(self, scenario: Scenario, clock: VirtualClock):
        super().__init__()
        self.clock = clock
        self.plan = scenario.faults
        self.links = Links(self.plan, scenario.run.seed)
        self.events: list = []
        self._n = itertools.count()
        self.crashed: dict[str, float] = {}  # role -> time
        self.paused: dict[str, float] = {}  # role -> resume time
        self.held: dict[str, list] = {}  # deliveries to a paused role, in order
        self.agents: dict[str, Agent] = {}
        for p in self.plan.processes:
            if p.action == "crash":
                self.at(p.at, self._crash, p.role)
            else:
                self.at(p.at, self._pause, p.role, p.end)

    # -- events ----------------------------------------------------------------------------
    def at(self, t: float, fn, *args) -> None:
        heapq.heappush(self.events, (t, next(self._n), fn, args))

    def next_event(self) -> float:
        return self.events[0][0] if self.events else math.inf

    def run_events(self, until: float) -> None:
        while self.events and self.events[0][0] <= until:
            t, _n, fn, args = heapq.heappop(self.events)
            self.clock.advance_to(t)
            fn(*args)

    def _crash(self, role: str) -> None:
        self.crashed[role] = self.clock.now()
        self.held.pop(role, None)
        if role in self.agents:  # liveliness: the others see the token go
            for other, agent in self.agents.items():
                if other != role and other not in self.crashed:
                    agent.peer_gone(int(role))

    def _pause(self, role: str, until: float) -> None:
        if role not in self.crashed:
            self.paused[role] = until
            self.at(until, self._resume, role)

    def _resume(self, role: str) -> None:
        self.paused.pop(role, None)
        for key, payload, callback in self.held.pop(role, []):
            callback(key, payload)

    def active(self, role: str) -> bool:
        return role not in self.crashed and role not in self.paused

    # -- deliveries ------------------------------------------------------------------------
    def route(self, sender: str, receiver: str, key: str, payload: bytes, callback) -> None:
        if receiver in self.crashed:
            return
        link = self.links.get(sender, receiver)
        if link is None:
            self._deliver(receiver, key, payload, callback)
            return
        now = self.clock.now()
        for delay in link.decide(_seq(payload), now):
            if delay == 0.0:
                self._deliver(receiver, key, payload, callback)
            else:
                self.at(now + delay, self._deliver, receiver, key, payload, callback)

    def _deliver(self, receiver: str, key: str, payload: bytes, callback) -> None:
        if receiver in self.crashed:
            return
        if receiver in self.paused:
            self.held.setdefault(receiver, []).append((key, payload, callback))
            return
        callback(key, payload)

    def query(self, agent: str, field: FieldService, payload: bytes, deadline: float) -> tuple[float, bytes | None]:
        """``(t, reply)``: when agent ``agent``'s query is answered (``reply``), or gives up at
        its ``deadline`` (``None``): query link, field crashes and pauses, reply link.

        The rule both worlds apply: a reply counts if the injected delays (both links, a pause
        of the field service) end by the step's deadline -- for a query issued after its
        deadline (an agent catching up), only a reply without injected delay counts."""
        now = self.clock.now()
        deadline = max(deadline, now)
        give_up = (deadline, None)
        q_link = self.links.get(agent, "field")
        delays = [0.0] if q_link is None else q_link.decide(_seq(payload), now)
        if not delays:
            return give_up
        t_arr = now + min(delays)
        for p in self.plan.pauses("field"):
            if p.at <= t_arr < p.end:
                t_arr = p.end  # answered when the service resumes
        if t_arr >= self.plan.crash_time("field"):
            return give_up
        reply = field.reply(payload, at=t_arr)
        r_link = self.links.get("field", agent)
        back = [0.0] if r_link is None else r_link.decide(_seq(reply), t_arr)
        if not back or t_arr + min(back) > deadline + 1e-12:
            return give_up
        return t_arr + min(back), reply


def _seq(payload: bytes) -> int:
    try:
        seq = msgpack.unpackb(payload).get("seq", 0)
        return seq if isinstance(seq, int) and seq >= 0 else 0
    except Exception:  # garbage is delivered (and rejected by the receiver) like any message
        return 0


def run_inproc(scenario: Scenario, run_id: str = "inproc", trace: Path | None = None, tap=None,
               bound: dict | None = None) -> InprocRun:
    """Run ``scenario`` in the in-process world and return the agents and their trajectories.

    With ``trace``, the bus is recorded into an MCAP trace there, as the recorder would;
    ``tap(key, payload, t)`` sees every message on the bus too; ``bound`` (from
    :func:`common.review.bound_of`) saves the trace writer computing it."""
    clock = VirtualClock()
    world = World(scenario, clock)
    writer = None
    listeners = [tap] if tap is not None else []
    if trace is not None:
        writer = TraceWriter(trace, run_id, scenario, engine="inproc", flush_every_sim_s=TRACE_FLUSH_EVERY_S)
        listeners.append(writer.add)
    if listeners:
        InMemoryTransport(world, "recorder").subscribe(
            keys.everything(run_id), lambda key, payload: [f(key, payload, clock.now()) for f in listeners])
    field_transport = InMemoryTransport(world, "field")
    field = FieldService(scenario, run_id, publish=field_transport.publish, clock=clock)
    field_transport.serve(keys.field_sample(run_id), field.reply)
    agents = []
    for i in AGENTS:
        transport = InMemoryTransport(world, str(i))
        agent = Agent(i, scenario, run_id, publish=transport.publish, clock=clock)
        for expr in agent.subscriptions():
            transport.subscribe(expr, agent.on_message)
        agents.append((agent, transport))
        world.agents[agent.role] = agent
    try:
        schedule(agents, clock, world, field)
        for agent, transport in agents:
            if agent.role in world.crashed:
                continue  # a crashed process reports nothing more
            agent.flush_report(clock.now())  # what arrived after its last step
        if "field" not in world.crashed:
            field.flush_report()
        if listeners:
            for agent, transport in agents:
                if agent.role not in world.crashed:
                    transport.publish(keys.diag(run_id, agent.role), messages.encode(agent.diag("ok", clock.now())))
    finally:
        if writer is not None:
            writer.finish(bound)
    steps = agents[0][0].n_steps + 1
    positions = np.full((steps, 3, 2), np.nan)
    for agent, _ in agents:
        for k, x, y in agent.trajectory:
            positions[k, agent.id] = (x, y)
    error = float(np.linalg.norm(agents[0][0].position - scenario.source))  # where the leader ended
    injected = [p.describe() for p in scenario.faults.processes]
    status = "ok" if not injected else "degraded: " + "; ".join(injected)
    return InprocRun([a for a, _ in agents], positions, error, status)


def schedule(agents: list[tuple[Agent, InMemoryTransport]], clock: VirtualClock, world: World | None = None,
             field: FieldService | None = None) -> None:
    """Run the agents' operation generators to completion in virtual time.

    Each round resumes, in agent order, every active agent whose operation can complete now
    (a sleep that is due, a query whose answer -- or give-up time -- has come, a wait whose
    condition holds or whose deadline has come); when none can, virtual time jumps to the
    earliest of those times and of the world's events (deliveries, crashes, pauses), which run
    first. Without a ``world`` (tests), queries are answered at once by the bus's server.
    """
    gens = {a.id: a.run() for a, _ in agents}
    roles = {a.id: a.role for a, _ in agents}
    transports = {a.id: t for a, t in agents}
    pending = {i: next(g) for i, g in gens.items()}
    answers: dict[int, tuple[float, bytes | None]] = {}
    while pending:
        progressed = False
        for i in sorted(pending):
            if world is not None and roles[i] in world.crashed:
                gens[i].close()
                del pending[i]
                answers.pop(i, None)
                continue
            if world is not None and roles[i] in world.paused:
                continue
            op = pending[i]
            while True:
                now = clock.now()
                if isinstance(op, SleepUntil) and op.t <= now:
                    result = None
                elif isinstance(op, Query):
                    if i not in answers:
                        answers[i] = (world.query(roles[i], field, op.payload, op.deadline) if world is not None
                                      else (now, transports[i].query(op.key, op.payload, timeout=0.0)))
                    t_ready, result = answers[i]
                    if t_ready > now:
                        break
                    del answers[i]
                elif isinstance(op, WaitFor) and (op.ready() or op.deadline <= now):
                    result = op.ready()
                else:
                    break
                progressed = True
                try:
                    op = gens[i].send(result)
                except StopIteration:
                    op = None
                    break
            if op is None:
                del pending[i]
            else:
                pending[i] = op
        if pending and not progressed:
            times = []
            for i, op in pending.items():
                if world is not None and roles[i] in world.paused:
                    continue
                if isinstance(op, Query):
                    times.append(answers[i][0] if i in answers else clock.now())
                else:
                    times.append(op.t if isinstance(op, SleepUntil) else op.deadline)
            nxt = min(times, default=math.inf)
            if world is not None:
                nxt = min(nxt, world.next_event())
            if not math.isfinite(nxt) or nxt < clock.now() or (nxt == clock.now() and world is None):
                raise RuntimeError("in-process scheduler is stuck: no operation can complete")
            if world is not None:
                world.run_events(nxt)
            clock.advance_to(nxt)
