"""The in-process networked world: the three agents and the field service on an in-memory bus,
driven by a discrete-event scheduler in virtual time.

Same :class:`agents.step.Agent` code as the distributed world; only the transport
(:class:`~common.transport.InMemoryTransport`) and the clock (:class:`~common.clock.VirtualClock`)
differ. With no faults, delivery is instantaneous and in a fixed order, so a run is
deterministic and takes no wall time beyond the arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.step import AGENTS, Agent, Query, SleepUntil, WaitFor
from common import keys, messages
from common.clock import VirtualClock
from common.scenario import Scenario
from common.trace import TraceWriter
from common.transport import InMemoryBus, InMemoryTransport
from field_service.service import FieldService


#: Simulated seconds between flushes of an in-process run's trace (a crash loses at most these).
TRACE_FLUSH_EVERY_S = 10.0


@dataclass
class InprocRun:
    agents: list[Agent]
    positions: np.ndarray  # (N + 1, 3, 2): agent positions at each step's measurement
    final_error_m: float


def run_inproc(scenario: Scenario, run_id: str = "inproc", trace: Path | None = None, tap=None,
               bound: dict | None = None) -> InprocRun:
    """Run ``scenario`` in the in-process world and return the agents and their trajectories.

    With ``trace``, the bus is recorded into an MCAP trace there, as the recorder would;
    ``tap(key, payload, t)`` sees every message on the bus too; ``bound`` (from
    :func:`common.review.bound_of`) saves the trace writer computing it."""
    bus = InMemoryBus()
    clock = VirtualClock()
    writer = None
    listeners = [tap] if tap is not None else []
    if trace is not None:
        writer = TraceWriter(trace, run_id, scenario, engine="inproc", flush_every_sim_s=TRACE_FLUSH_EVERY_S)
        listeners.append(writer.add)
    if listeners:
        InMemoryTransport(bus, "recorder").subscribe(
            keys.everything(run_id), lambda key, payload: [f(key, payload, clock.now()) for f in listeners])
    field_transport = InMemoryTransport(bus, "field")
    field = FieldService(scenario, run_id, publish=field_transport.publish, clock=clock)
    field_transport.serve(keys.field_sample(run_id), field.reply)
    agents = []
    for i in AGENTS:
        transport = InMemoryTransport(bus, str(i))
        agent = Agent(i, scenario, run_id, publish=transport.publish, clock=clock)
        for expr in agent.subscriptions():
            transport.subscribe(expr, agent.on_message)
        agents.append((agent, transport))
    try:
        schedule(agents, clock)
        for agent, _ in agents:
            agent.flush_report(clock.now())  # what arrived after its last step
        field.flush_report()
        if listeners:
            for agent, transport in agents:
                transport.publish(keys.diag(run_id, agent.role), messages.encode(agent.diag("ok", clock.now())))
    finally:
        if writer is not None:
            writer.finish(bound)
    steps = agents[0][0].n_steps + 1
    positions = np.full((steps, 3, 2), np.nan)
    for agent, _ in agents:
        for k, x, y in agent.trajectory:
            positions[k, agent.id] = (x, y)
    return InprocRun([a for a, _ in agents], positions,
                     float(np.linalg.norm(positions[-1, 0] - scenario.source)))


def schedule(agents: list[tuple[Agent, InMemoryTransport]], clock: VirtualClock) -> None:
    """Run the agents' operation generators to completion in virtual time.

    Each round resumes, in agent order, every agent whose operation can complete now
    (a sleep that is due, a query, a wait whose condition holds or whose deadline has come);
    when none can, virtual time jumps to the earliest pending sleep or deadline.
    """
    gens = {a.id: a.run() for a, _ in agents}
    transports = {a.id: t for a, t in agents}
    pending = {i: next(g) for i, g in gens.items()}
    while pending:
        progressed = False
        for i in sorted(pending):
            op = pending[i]
            while True:
                now = clock.now()
                if isinstance(op, SleepUntil) and op.t <= now:
                    result = None
                elif isinstance(op, Query):
                    result = transports[i].query(op.key, op.payload, timeout=0.0)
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
            times = [op.t if isinstance(op, SleepUntil) else op.deadline for op in pending.values()]
            nxt = min(times)
            if not math.isfinite(nxt) or nxt <= clock.now():
                raise RuntimeError("in-process scheduler is stuck: no operation can complete")
            clock.advance_to(nxt)
