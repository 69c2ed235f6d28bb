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

from agents.step import Agent
from agents.drive.superstep import Runner
from common import keys, messages, roster
from common.io.clock import VirtualClock
from common.io.netem import FaultyTransport, LinkLayer
from common.io.judge import Verdict, judge
from common.io.trace import Collector, TraceContents, TraceWriter
from common.io.transport import InMemoryBus, InMemoryTransport
from common.process_faults import CRASH, Mailbox, ProcessEvent
from common.scenario import Scenario
from field_service.service import FieldService

#: Simulated seconds between flushes of an in-process run's trace (a crash loses at most these).
TRACE_FLUSH_EVERY_S = 10.0


@dataclass
class InprocRun:
    agents: list[Agent]
    positions: np.ndarray  # (N + 1, 3, 2): agent positions at each step's measurement (NaN: none)
    final_error_m: float
    verdict: Verdict  # the one judge's, of what the run published (common.io.judge)
    record: TraceContents  # what the run published, as read_trace reads the trace of it

    @property
    def status(self) -> str:
        return self.verdict.status


class World(InMemoryBus):
    """The in-memory bus plus the processes' lives: the plan's crashes and pauses
    (:class:`~common.process_faults.ProcessSchedule`) carried out at their simulated times.

    Link faults are not here: each agent's transport is a :class:`~common.io.netem.FaultyTransport`
    on the run's :class:`~common.io.netem.LinkLayer`, as in the distributed world, and deliveries
    that survive it come to :meth:`deliver`, into the receiver's
    :class:`~common.process_faults.Mailbox` (held while it is paused, dropped once it crashed)."""

    def __init__(self, scenario: Scenario, clock: VirtualClock):
        super().__init__()
        self.clock = clock
        self.plan = scenario.faults
        self.layer = LinkLayer(self.plan, scenario.run.seed, radio=scenario.radio)
        self.mailbox = {role: Mailbox() for role in roster.LINK_ENDS}
        self.agents: dict[str, Agent] = {}
        for event in self.layer.schedule.starts:
            clock.at(event.t, self._inject, event)

    # -- process faults --------------------------------------------------------------------
    def crashed(self, role: str) -> bool:
        return self.mailbox[role].crashed

    def paused(self, role: str) -> bool:
        return self.mailbox[role].paused

    def _inject(self, event: ProcessEvent) -> None:
        role = event.role
        if event.action == CRASH:
            self.mailbox[role].crash()
            if role in self.agents:  # liveliness: the others see the token go
                for other, agent in self.agents.items():
                    if other != role and not self.crashed(other):
                        agent.peer_gone(role)
        elif self.mailbox[role].pause():
            self.clock.at(event.until, self.mailbox[role].resume)

    # -- deliveries ------------------------------------------------------------------------
    def deliver(self, receiver: str, callback, key: str, payload: bytes) -> None:
        self.mailbox[receiver].deliver(callback, key, payload)

    def query(self, agent: str, field: FieldService, payload: bytes, deadline: float) -> tuple[float, bytes | None]:
        """``(t, reply)``: when agent ``agent``'s query is answered, or gives up at its
        ``deadline`` (``None``), by the rule of both worlds (:meth:`LinkLayer.answer`)."""
        return self.layer.answer(agent, payload, self.clock.now(), deadline,
                                 lambda query, t_arr: field.reply(query, at=t_arr))


def run_inproc(scenario: Scenario, run_id: str = "inproc", trace: Path | None = None, tap=None,
               bound: dict | None = None) -> InprocRun:
    """Run ``scenario`` in the in-process world and return the agents and their trajectories.

    Parameters
    ----------
    scenario : Scenario
        The run's scenario, faults included.
    run_id : str
        The run id its keys are spelled with (:mod:`common.keys`).
    trace : Path, optional
        Record the bus into an MCAP trace there, as the recorder would.
    tap : callable, optional
        ``tap(key, payload, t)`` sees every message on the bus, at simulated time ``t`` (s).
    bound : dict, optional
        Theorem 1's bound for the trace's metadata (:func:`common.bound.bound_of`), which saves
        the trace writer computing it.

    Returns
    -------
    InprocRun
        The agents, their positions ``(N + 1, 3, 2)`` m at each step, the leader's final
        distance from the source (m), the run's verdict and its record (what a trace of it
        holds, without writing one).
    """
    clock = VirtualClock()
    world = World(scenario, clock)
    writer = None
    record = Collector("inproc")
    listeners = [record.add] + ([tap] if tap is not None else [])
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
        transport.position = agent.position_at  # the receiving end of its radio links
        for expr in agent.subscriptions():
            transport.subscribe(expr, agent.on_message)
        agents.append((agent, transport))
        world.agents[role] = agent
    try:
        schedule(agents, clock, world, world, field)
        for agent, transport in agents:
            if world.crashed(agent.role):
                continue  # a crashed process reports nothing more
            agent.flush_report(clock.now())  # what arrived after its last step
        if not world.crashed(roster.FIELD):
            field.flush_report()
        if listeners:
            for agent, transport in agents:
                if not world.crashed(agent.role):
                    transport.publish(keys.diag(run_id, agent.role), messages.encode(agent.diag("ok", clock.now())))
            if not world.crashed(roster.FIELD):  # as the field service process does
                field_transport.publish(keys.diag(run_id, roster.FIELD), messages.encode(messages.Diag(
                    roster.FIELD, 1, clock.now(), {"status": "ok", "answered": field.answered, "rejected": field.rejected})))
    finally:
        if writer is not None:
            writer.finish(bound)
    steps = agents[0][0].n_steps + 1
    positions = np.full((steps, 3, 2), np.nan)
    for agent, _ in agents:
        for k, x, y in agent.trajectory:
            positions[k, agent.id] = (x, y)
    error = float(np.linalg.norm(agents[0][0].position - scenario.source))  # where the leader ended
    contents = record.contents
    return InprocRun([a for a, _ in agents], positions, error, judge(contents, scenario, ideal=False), contents)


def planned_misses(scenario: Scenario) -> int:
    """The deadline misses of ``scenario`` in virtual time: those its faults cause, against
    which a wall-clock run's misses are the host's (:mod:`common.io.judge`)."""
    if scenario.plan_empty:
        return 0
    return int(sum(a.stats.deadline_misses for a in run_inproc(scenario).agents))


def schedule(agents: list[tuple[Agent, object]], clock: VirtualClock, bus: InMemoryBus, world: World | None = None,
             field: FieldService | None = None) -> None:
    """Run the agents' operation generators to completion in virtual time, in supersteps
    (:mod:`agents.drive.superstep`).

    A superstep resumes every active agent as far as its operations go at the current instant
    (a sleep that is due, a query whose answer -- or give-up time -- has come, a wait whose
    condition holds or whose deadline has come); what they publish reaches the receivers when
    the superstep ends. Supersteps repeat while they deliver something or move an agent; then
    virtual time jumps to the earliest of the agents' wake times and the clock's events that can
    change what an agent does (crashes, pauses, a delivery to an agent that waits for one:
    :meth:`~common.io.clock.VirtualClock.next_wake`); every call due by then runs first, in order,
    the other agents' deliveries included.

    Parameters
    ----------
    agents : list of (Agent, transport)
        Each agent with its transport (the transport answers its queries without a ``world``).
    clock : VirtualClock
        The run's clock; the scheduler moves it.
    bus : InMemoryBus
        The bus whose deliveries are held for the length of a superstep.
    world : World, optional
        The processes' lives and the field query's rule; without it (tests), queries are
        answered at once by the bus's server.
    field : FieldService, optional
        The field service that answers the queries (with ``world``).

    Raises
    ------
    RuntimeError
        If no operation of any agent can ever complete (the scheduler is stuck).
    """
    transports = {a.role: t for a, t in agents}

    def answer_for(role: str):
        if world is not None:
            return lambda op: world.query(role, field, op.payload, op.deadline)
        return lambda op: (clock.now(), transports[role].query(op.key, op.payload, timeout=0.0))

    runners = {a.role: Runner(a, answer_for(a.role)) for a, _ in agents}
    while any(not r.finished for r in runners.values()):
        progressed = False
        bus.hold()
        for role in sorted(runners):
            runner = runners[role]
            if runner.finished:
                continue
            if world is not None and world.crashed(role):
                runner.close()
                continue
            if world is not None and world.paused(role):
                continue
            progressed |= runner.run(clock.now())
        if bus.release() or progressed:
            continue
        active = [r for role, r in runners.items() if not r.finished and not (world is not None and world.paused(role))]
        waiting = [role for role, r in runners.items() if r in active and r.waiting]
        nxt = min(min((r.wake_time(clock.now()) for r in active), default=math.inf), clock.next_wake(waiting))
        if not math.isfinite(nxt) or nxt < clock.now() or (nxt == clock.now() and world is None):
            raise RuntimeError("in-process scheduler is stuck: no operation can complete")
        clock.run_events(nxt)
        clock.advance_to(nxt)
