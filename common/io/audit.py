"""What a finished run's trace lacks, and what its processes could not do: the reasons a run
that otherwise went to plan is not ``ok``.

Every agent says in its final diag what it sent -- states published, step rows and reports
(:class:`agents.stats.AgentStats`) -- so the trace can be checked against the senders' own
counts: a recorder that was stopped, starved or killed leaves a record with fewer messages than
were sent, and a run reviewed from such a record would report a wrong final error as if it were
the run's. The diags also say what the agents could not do (measure, step), which the plan may
or may not explain; either way a run where it happened did not measure what a clean one does.
"""

from __future__ import annotations

from common import roster
from common.io.trace import TraceContents
from common.scenario import Scenario


def missing(tr: TraceContents, scenario: Scenario) -> list[str]:
    """What the trace lacks against its senders' own counts, one sentence each (empty: complete)."""
    out = []
    crashed = scenario.faults.crashed
    for r in roster.AGENTS:
        if r in crashed:
            continue
        d = tr.diags.get(r)
        if not isinstance(d, dict):
            out.append(f"the trace has no final diag from {roster.name(r)}")
            continue
        for what, count, held in (("states", d.get("states_published"), len(tr.states.get(r, {}))),
                                  ("step rows", d.get("step_rows"), len(tr.steps.get(r, {})))):
            if type(count) is int and held < count:
                out.append(f"the trace holds {held} of the {count} {what} {roster.name(r)} sent")
    # the field service's diag is owed only by traces whose agents count what they sent: the
    # older traces without those counts may have no field diag from an in-process run
    counted = any("states_published" in d for d in tr.diags.values() if isinstance(d, dict))
    if counted and roster.FIELD not in crashed and roster.FIELD not in tr.service_diags:
        out.append(f"the trace has no final diag from the {roster.name(roster.FIELD)}")
    return out


def shortfalls(tr: TraceContents, scenario: Scenario, on_the_wall: bool = False) -> list[str]:
    """What the agents could not do, from their diags: failed measurements, steps not made.

    ``on_the_wall``: the run's processes followed the wall clock; a failed measurement of an agent
    whose queries the fault plan touches nowhere (no fault on its field links, no pause or crash
    of the field service) is then a reply after its step's deadline -- the host's doing -- and
    said so."""
    from common.io.netem import LinkLayer

    out = []
    crashed = scenario.faults.crashed
    plan = LinkLayer(scenario.faults, scenario.run.seed)  # the plan's faults, whoever applies them
    n_steps = int(round(scenario.run.duration / scenario.run.dt))
    for r, d in sorted(tr.diags.items()):
        if not (roster.is_agent(r) and isinstance(d, dict)):
            continue
        failed, steps = d.get("field_failures"), d.get("steps")
        if type(failed) is int and failed > 0:
            host = on_the_wall and not plan.touches_queries(r)
            out.append(f"{roster.name(r)} could not measure {failed} times (field queries failed"
                       + ("; the fault plan touches none of them: replies after their step's deadline, the run "
                          "measured the host)" if host else ")"))
        if r not in crashed and type(steps) is int and steps < n_steps:
            out.append(f"{roster.name(r)} made {steps} of its {n_steps} steps")
    return out
