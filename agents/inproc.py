"""The in-process networked world: the three agents and the field service on an in-memory bus,
driven by a discrete-event scheduler in virtual time, with the scenario's faults.

Same :class:`agents.step.Agent` code and the same network layer (:mod:`common.io.netem`) as
the distributed world; only the transport under it
(:class:`~common.io.transport.InMemoryTransport`) and the clock
(:class:`~common.io.clock.VirtualClock`) differ. A link without faults delivers at once, in a
fixed order, so a fault-free run is deterministic and exactly the forward-Euler recursion. A link with faults (:mod:`common.faults`)
turns each delivery into a timed event -- delayed, reordered, duplicated or dropped by the same
per-message decisions the distributed receivers make -- and process faults crash or pause an
agent or the field service at their simulated time. The recorder (when a trace is asked for)
sees every publication as it is sent, like the distributed recorder, which no fault touches.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.step import Agent, Query, SleepUntil, WaitFor
from common import keys, messages, roster
from common.io.clock import VirtualClock
from common.io.netem import FaultyTransport, LinkLayer
from common.io.trace import TraceWriter
from common.io.transport import InMemoryBus, InMemoryTransport
from common.scenario import Scenario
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
    """The in-memory bus plus the processes' lives: crashes and pauses at their simulated times.

    Link faults are not here: each agent's transport is a :class:`~common.io.netem.FaultyTransport`
    on the run's :class:`~common.io.netem.LinkLayer`, as in the distributed world, and deliveries
    that survive it come to :meth:`deliver`, which holds them for a paused receiver and drops
    them for a crashed one."""

    def __init__(self, scenario: Scenario, clock: VirtualClock):
        super().__init__()
        self.clock = clock
        self.plan = scenario.faults
        self.layer = LinkLayer(self.plan, scenario.run.seed)
        self.crashed: dict[str, float] = {}  # role -> time
        self.paused: dict[str, float] = {}  # role -> resume time
        self.held: dict[str, list] = {}  # deliveries to a paused role, in order
        self.agents: dict[str, Agent] = {}
        for p in self.plan.processes:
            if p.action == "crash":
                clock.at(p.at, self._crash, p.role)
            else:
                clock.at(p.at, self._pause, p.role, p.end)

    # -- process faults --------------------------------------------------------------------
    def _crash(self, role: str) -> None:
        self.crashed[role] = self.clock.now()
        self.held.pop(role, None)
        if role in self.agents:  # liveliness: the others see the token go
            for other, agent in self.agents.items():
                if other != role and other not in self.crashed:
                    agent.peer_gone(role)

    def _pause(self, role: str, until: float) -> None:
        if role not in self.crashed:
            self.paused[role] = until
            self.clock.at(until, self._resume, role)

    def _resume(self, role: str) -> None:
        self.paused.pop(role, None)
        for callback, key, payload in self.held.pop(role, []):
            callback(key, payload)

    # -- deliveries ------------------------------------------------------------------------
    def deliver(self, receiver: str, callback, key: str, payload: bytes) -> None:
        if receiver in self.crashed:
            return
        if receiver in self.paused:
            self.held.setdefault(receiver, []).append((callback, key, payload))
            return
        callback(key, payload)

    def query(self, agent: str, field: FieldService, payload: bytes, deadline: float) -> tuple[float, bytes | None]:
        """``(t, reply)``: when agent ``agent``'s query is answered (``reply``), or gives up at
        its ``deadline`` (``None``), by the rule of both worlds (:meth:`LinkLayer.query_arrival`):
        a reply counts if the injected delays end by the step's deadline -- for a query issued
        after its deadline (an agent catching up), only a reply without injected delay counts."""
        now = self.clock.now()
        deadline = max(deadline, now)
        give_up = (deadline, None)
        t_arr = self.layer.query_arrival(agent, messages.peek(payload)[1], now, now)
        if t_arr is None:
            return give_up
        reply = field.reply(payload, at=t_arr)
        back = self.layer.reply_delay(agent, messages.peek(reply)[1], t_arr)
        if back is None or t_arr + back > deadline + 1e-12:
            return give_up
        return t_arr + back, reply


def run_inproc(scenario: Scenario, run_id: str = "inproc", trace: Path | None = None, tap=None,
               bound: dict | None = None) -> InprocRun:
    """Run ``scenario`` in the in-process world and return the agents and their trajectories.

    With ``trace``, the bus is recorded into an MCAP trace there, as the recorder would;
    ``tap(key, payload, t)`` sees every message on the bus too; ``bound`` (from
    :func:`common.theory.bound_of`) saves the trace writer computing it."""
    clock = VirtualClock()
    world = World(scenario, clock)
    writer = None
    listeners = [tap] if tap is not None else []
    if trace is not None:
        writer = TraceWriter(trace, run_id, scenario, engine="inproc", flush_every_sim_s=TRACE_FLUSH_EVERY_S)
        listeners.append(writer.add)
    if listeners:
        InMemoryTransport(world, roster.RECORDER).subscribe(
            keys.everything(run_id), lambda key, payload: [f(key, payload, clock.now()) for f in listeners])
    field_transport = InMemoryTransport(world, roster.FIELD)
    field = FieldService(scenario, run_id, publish=field_transport.publish, clock=clock)
    field_transport.serve(keys.field_sample(run_id), field.reply)
    agents = []
    for role in roster.AGENTS:
        transport = FaultyTransport(InMemoryTransport(world, role), role, world.layer, clock,
                                    deliver=functools.partial(world.deliver, role))
        agent = Agent(role, scenario, run_id, publish=transport.publish, clock=clock)
        for expr in agent.subscriptions():
            transport.subscribe(expr, agent.on_message)
        agents.append((agent, transport))
        world.agents[role] = agent
    try:
        schedule(agents, clock, world, field)
        for agent, transport in agents:
            if agent.role in world.crashed:
                continue  # a crashed process reports nothing more
            agent.flush_report(clock.now())  # what arrived after its last step
        if roster.FIELD not in world.crashed:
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


def schedule(agents: list[tuple[Agent, object]], clock: VirtualClock, world: World | None = None,
             field: FieldService | None = None) -> None:
    """Run the agents' operation generators to completion in virtual time.

    Each round resumes, in agent order, every active agent whose operation can complete now
    (a sleep that is due, a query whose answer -- or give-up time -- has come, a wait whose
    condition holds or whose deadline has come); when none can, virtual time jumps to the
    earliest of those times and of the clock's events (deliveries, crashes, pauses), which run
    first. Without a ``world`` (tests), queries are answered at once by the bus's server.
    """
    gens = {a.role: a.run() for a, _ in agents}
    transports = {a.role: t for a, t in agents}
    pending = {i: next(g) for i, g in gens.items()}
    answers: dict[str, tuple[float, bytes | None]] = {}
    while pending:
        progressed = False
        for i in sorted(pending):
            if world is not None and i in world.crashed:
                gens[i].close()
                del pending[i]
                answers.pop(i, None)
                continue
            if world is not None and i in world.paused:
                continue
            op = pending[i]
            while True:
                now = clock.now()
                if isinstance(op, SleepUntil) and op.t <= now:
                    result = None
                elif isinstance(op, Query):
                    if i not in answers:
                        answers[i] = (world.query(i, field, op.payload, op.deadline) if world is not None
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
                if world is not None and i in world.paused:
                    continue
                if isinstance(op, Query):
                    times.append(answers[i][0] if i in answers else clock.now())
                else:
                    times.append(op.t if isinstance(op, SleepUntil) else op.deadline)
            nxt = min(min(times, default=math.inf), clock.next_event())
            if not math.isfinite(nxt) or nxt < clock.now() or (nxt == clock.now() and world is None):
                raise RuntimeError("in-process scheduler is stuck: no operation can complete")
            clock.run_events(nxt)
            clock.advance_to(nxt)
