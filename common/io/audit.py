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

    ``on_the_wall``: the run's processes followed the wall clock. A failed measurement of an
    agent whose queries the fault plan touches nowhere (no fault on its field links, no pause or
    crash of the field service) is then told by where the trace shows its query went
    (:func:`failed_queries`), and laid at the host's door where nothing else can explain it: on
    a transport that loses nothing (TCP, QUIC streams) always; on a best-effort one (UDP) only
    when every such query was taken by the field service after the agent had stopped waiting."""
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
            why = ""
            if on_the_wall and not plan.touches_queries(r):
                why = "; the fault plan touches none of them: " + _where_they_went(
                    failed_queries(tr, r, scenario, failed), lossless=scenario.transport != "udp")
            out.append(f"{roster.name(r)} could not measure {failed} times (field queries failed{why})")
        if r not in crashed and type(steps) is int and steps < n_steps:
            out.append(f"{roster.name(r)} made {steps} of its {n_steps} steps")
    return out


def failed_queries(tr: TraceContents, agent: str, scenario: Scenario, failed: int) -> tuple[int, int, int] | None:
    """Where the queries of a wall-clock run's agent's ``failed`` failed measurements went: how
    many the field service took after the agent had stopped waiting, how many it took before,
    and how many it has no receipt of -- ``None`` when the trace cannot tell (not as many
    unmeasured step rows as failures, or not as many receipts in the field service's reports as
    its diag says it answered).

    Step ``k``'s row names the query of its measurement (``queries``). The agent waited for its
    reply until ``t_(k+1)``, and at least :data:`~common.io.clock.QUERY_MIN_WAIT_S` of wall time
    from sending it (:meth:`agents.step.Agent.run`, :func:`agents.drive.wall.drive`); the field
    service's receipts give the simulated times each query was sent and taken (the first
    receipt of a query counts)."""
    from common.io.clock import QUERY_MIN_WAIT_S, sim_span

    service, took, rows = tr.service_diags.get(roster.FIELD), tr.received.get(roster.FIELD), tr.steps.get(agent)
    if not (isinstance(service, dict) and type(service.get("answered")) is int and took is not None and rows):
        return None
    if len(took) != service["answered"]:
        return None
    cols = rows.columns()
    unmeasured = cols["published"] == 0
    if int(unmeasured.sum()) != failed:
        return None
    receipts: dict[int, tuple[float, float]] = {}  # query seq -> (sent, taken)
    if agent in took.names:
        rc = took.columns()
        mine = rc["sender"] == took.names.index(agent)
        for q, sent, taken in zip(rc["seq"][mine].tolist(), rc["sent_s"][mine].tolist(), rc["recv_s"][mine].tolist()):
            receipts.setdefault(q, (sent, taken))
    grace = sim_span(QUERY_MIN_WAIT_S, scenario.run.time_scale)
    late = in_time = never = 0
    for k, q in zip(cols["step"][unmeasured].tolist(), cols["queries"][unmeasured].tolist()):
        if q not in receipts:
            never += 1
            continue
        sent, taken = receipts[q]
        if taken > max((k + 1) * scenario.run.dt, sent + grace):
            late += 1
        else:
            in_time += 1
    return late, in_time, never


def _where_they_went(where: tuple[int, int, int] | None, lossless: bool) -> str:
    """The tail of a failed-measurement reason (:func:`shortfalls`)."""
    host = ": the run measured the host"
    if where is None:
        return "the trace cannot tell where they went" + (host if lossless else ", late or lost on a best-effort link")
    late, in_time, never = where
    parts = ([f"the field service took {late} after the agent had stopped waiting"] if late else []) \
        + ([f"{in_time} taken in time had no reply back by then"] if in_time else []) \
        + ([f"the field service has no receipt of {never}"] if never else [])
    if lossless or not (in_time or never):
        return ", ".join(parts) + host
    return ", ".join(parts) + ": late, or lost on a best-effort link"
