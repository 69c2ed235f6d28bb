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

import numpy as np

from agents.step import AGENTS, Agent, Query, SleepUntil, WaitFor
from common import keys
from common.clock import VirtualClock
from common.scenario import Scenario
from common.transport import InMemoryBus, InMemoryTransport
from field_service.service import FieldService


@dataclass
class InprocRun:
    agents: list[Agent]
    positions: np.ndarray  # (N + 1, 3, 2): agent positions at each step's measurement
    final_error_m: float


def run_inproc(scenario: Scenario, run_id: str = "inproc") -> InprocRun:
    """Run ``scenario`` in the in-process world and return the agents and their trajectories."""
    bus = InMemoryBus()
    clock = VirtualClock()
    field = FieldService(scenario)
    InMemoryTransport(bus, "field").serve(keys.field_sample(run_id), field.reply)
    agents = []
    for i in AGENTS:
        transport = InMemoryTransport(bus, str(i))
        agent = Agent(i, scenario, run_id, publish=transport.publish, now=clock.now)
        for expr in agent.subscriptions():
            transport.subscribe(expr, agent.on_message)
        agents.append((agent, transport))
    schedule(agents, clock)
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
