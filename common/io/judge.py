"""The one judge of a run: :func:`judge` reads what a trace holds and returns a :class:`Verdict`.

Every place that says how a run went -- ``triseek run``'s summary, ``triseek review``, the
engines of ``triseek sweep`` -- calls :func:`judge` on the run's trace, so they cannot disagree.
A status is ``ok`` only when the run measured what it claims:

- ``failed``: the run did not do what it was asked -- the launcher says so (a process died, a
  start or a stop went wrong), or the trace ends before the recorder finished it;
- ``interrupted``: stopped by Ctrl-C or SIGTERM;
- ``degraded``: it ran to its end, but what it measured is not only the network under the plan:
  a process fault was injected, the trace lacks what its senders sent, the agents dropped states,
  another session spoke for a role, the lockstep coordinator dropped answers to its ticks, the
  host missed its deadlines on the wall clock, or content of the trace cannot be the run's
  (``findings``);
- ``ok``: none of these.

What only the launcher knows (exit codes, the time to start) is not judged here: the
launcher puts its outcome in the trace (:func:`launch_outcome`, on ``launcher/diag``) before it
stops the recorder, and its summary adds those facts beside the verdict.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from common import keys, roster
from common.io import audit
from common.io.memo import ideal_run
from common.process_faults import ProcessSchedule
from common.io.trace import TraceContents, host_lateness
from common.io.trace.links import last_step, link_stats, run_steps
from common.io.trace.tables import StateTable

STATUSES = ("ok", "degraded", "interrupted", "failed")
#: A packet run's radio whose positions are older than this many steps at the median is degraded.
RADIO_STALE_STEPS = 3
#: A wall-clock run whose unexplained deadline misses exceed this fraction of agent-steps is degraded.
MISS_BUDGET = 1e-3
#: Diagnostics counters that count steps: none can exceed the run's steps.
_STEP_COUNTERS = ("steps", "deadline_misses", "wait_timeouts", "late_steps", "field_failures", "no_data_steps")
_AGENT_KEYS = ("status", "steps", "deadline_misses", "wait_timeouts", "late_steps", "field_failures",
               "no_data_steps", "bad_messages", "implausible", "conflicts")
#: The launcher's outcomes, as it puts them in the trace.
OUTCOMES = ("finished", "failed", "interrupted")


@dataclass(frozen=True)
class Verdict:
    """How a run went, from its trace.

    ``status`` is one of :data:`STATUSES`; ``reasons`` say why it is not ``ok`` (empty when it
    is); ``warnings`` say what could not be computed without changing the status. Errors are
    metres from the source; ``steps`` is the leader's last step in the trace; ``links`` the
    per-link table of :func:`link_stats`; the host's figures come from the processes' final
    diags (:func:`host_figures`): wake-up lateness (ms), scheduling, CPU per agent step and per
    field query (ms), the agents' state delivery delays (s)."""

    status: str
    reasons: tuple[str, ...]
    final_error_m: float | None
    ideal_final_error_m: float | None
    steps: int | None
    deadline_misses: int | None
    misses_explained: int | None = None
    simulated_s: float | None = None
    wall_s: float | None = None
    links: dict = field(default_factory=dict)
    host_lateness_ms: dict = field(default_factory=dict)
    realtime: dict = field(default_factory=dict)
    cpu_ms_per_step: dict = field(default_factory=dict)
    field_cpu_ms_per_query: float | None = None
    state_latency_s: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    findings: tuple[str, ...] = ()

    @property
    def reason(self) -> str | None:
        """The reasons as one line (``None`` when ``ok``)."""
        return "; ".join(self.reasons) or None

    def as_dict(self) -> dict:
        """The verdict's fields, JSON-ready: what ``summary.json`` and ``review --json`` both carry."""
        d = asdict(self)
        d["reasons"], d["warnings"], d["findings"] = list(self.reasons), list(self.warnings), list(self.findings)
        d["reason"] = self.reason
        return d


VERDICT_FIELDS = tuple(f for f in Verdict.__dataclass_fields__)


def sentence(verdict: dict, trace: str | None = None) -> str:
    """A verdict's fields (:meth:`Verdict.as_dict`, as a summary or review carries them) in one
    sentence: status, final error against the ideal, simulated time in wall time, the trace."""
    status = verdict.get("status")
    why = "; ".join(verdict.get("reasons") or [])
    head = f"{status}" + (f" ({why})" if why else "")
    parts = []
    err, ideal = verdict.get("final_error_m"), verdict.get("ideal_final_error_m")
    if err is not None:
        parts.append(f"final error {err:.4g} m" + (f" (ideal {ideal:.4g} m)" if ideal is not None else ""))
    sim, wall = verdict.get("simulated_s"), verdict.get("wall_s")
    if sim is not None:
        parts.append(f"{sim:g} simulated s" + (f" in {wall:.3g} s of wall time" if wall is not None else ""))
    text = head + (": " + ", ".join(parts) if parts else "")
    return text + (f"; trace {trace}" if trace else "")


def launch_outcome(outcome: str, error: str | None, injected: list[str], wall_s: float | None,
                   planned_misses: int | None = None, protocol: dict | None = None,
                   zids: dict[str, str] | None = None) -> dict:
    """The launcher's word on the run, as it puts it in the trace (``launcher/diag``): whether
    it saw the run to its end (``finished``), an error that ended it, the process faults it
    injected, the run's wall time from the start (s; negative: not started), on the wall
    clock the deadline misses the fault plan explains (those of the same scenario in virtual
    time, :func:`agents.inproc.planned_misses`; -1: not computed) and, on the lockstep clock,
    the coordinator's ``protocol`` (:meth:`deploy.run.coordinator.Coordinator.protocol`): the
    answers it dropped and those from a second session for a role (``protocol_dropped``,
    ``protocol_foreign``, -1 with no coordinator; ``protocol_roles`` says whose), and the
    digest of the ticks and answers it sent and took (``protocol_digest``, of
    ``protocol_messages`` messages); on a secured run, the Zenoh session id each role was
    given (``zenoh_ids``, ``role=id; ...``: :func:`common.io.security.role_ids`).

    Parameters
    ----------
    outcome : str
        One of :data:`OUTCOMES`.
    error : str or None
        What ended a run that did not finish.
    injected : list of str
        The process faults injected, as the schedule describes them.
    wall_s : float or None
        The run's wall time from the start (s).
    planned_misses : int, optional
        Wall clock: the deadline misses the fault plan explains.
    protocol : dict, optional
        Lockstep clock: the coordinator's counts and digest.
    zids : dict, optional
        Secured run: role -> the Zenoh session id its keystore gave it.
    """
    if outcome not in OUTCOMES:
        raise ValueError(f"outcome must be one of {OUTCOMES}, got {outcome!r}")
    p = protocol if protocol is not None else {"dropped": {}, "foreign": {}, "digest": "", "messages": -1}
    dropped, foreign = p["dropped"], p["foreign"]
    return {"status": outcome, "error": error or "", "injected": "; ".join(injected),
            "wall_s": float(wall_s) if wall_s is not None else -1.0,
            "planned_misses": int(planned_misses) if planned_misses is not None else -1,
            "protocol_dropped": int(sum(dropped.values())) if protocol is not None else -1,
            "protocol_foreign": int(sum(foreign.values())) if protocol is not None else -1,
            "protocol_roles": "; ".join(f"{roster.name(r)}: {dropped.get(r, 0)}, {foreign.get(r, 0)} from another "
                                        "session" for r in sorted({*dropped, *foreign})),
            "protocol_digest": p["digest"], "protocol_messages": int(p["messages"]),
            "zenoh_ids": "; ".join(f"{r}={z}" for r, z in sorted((zids or {}).items()))}


def failed(reason: str) -> Verdict:
    """The verdict on a run that left no trace to judge."""
    return Verdict("failed", (reason,), None, None, None, None)


def judge(tr: TraceContents, scenario, *, ideal=None) -> Verdict:
    """The verdict on the run recorded in ``tr``, whose stored scenario is ``scenario``.

    Parameters
    ----------
    tr : TraceContents
        The trace as :func:`common.io.trace.read_trace` gives it (any integrity).
    scenario : Scenario
        The run's scenario (the one stored in the trace).
    ideal : tuple or False, optional
        ``(IdealRun | None, reason | None)`` over the run's own length, when the caller has it
        (:func:`ideal_run`); ``False``: not wanted (no ideal error, no warning); computed here
        otherwise.

    Returns
    -------
    Verdict
    """
    return judged(tr, scenario, ideal=ideal)[0]


def judged(tr: TraceContents, scenario, *, ideal=None) -> tuple[Verdict, dict]:
    """:func:`judge`, and what it read on the way (``checked``: the content that can be the
    run's; ``delays``: per link, the delays behind the table) for a review to go on from."""
    findings: list[str] = []
    checked = checked_content(tr, scenario, findings)
    links, delays = link_stats(tr, scenario, findings)
    packets = _packets(tr, findings)
    host = host_figures(tr, findings)
    reasons: list[str] = []
    warnings: list[str] = []
    status = "ok"

    def worse(to: str, why: str) -> None:
        nonlocal status
        if STATUSES.index(to) > STATUSES.index(status):
            status = to
        reasons.append(why)

    # the record: a trace the recorder did not finish ends before the run did
    integ = tr.integrity
    if tr.truncated:
        worse("failed", "trace truncated: the recorder did not finish it (killed, or its disk refused); "
                        "the numbers are of the part that was flushed")
    elif not integ.complete:  # damage that was read around (a summary, an index) loses nothing
        worse("degraded", f"trace {integ.headline()}")

    # the launcher's word (runs of separate processes: the in-process world has none)
    engine = tr.metadata.get("engine")
    wall_s = planned_misses = None
    said = tr.service_diags.get(roster.LAUNCHER)
    injected = ProcessSchedule(scenario.faults).injected
    if isinstance(said, dict) and said.get("status") in OUTCOMES:
        if said["status"] == "failed":
            worse("failed", str(said.get("error") or "the launcher ended the run (no reason given)"))
        elif said["status"] == "interrupted":
            worse("interrupted", str(said.get("error") or "stopped by Ctrl-C"))
        injected = [s for s in str(said.get("injected") or "").split("; ") if s]
        m = said.get("planned_misses")
        planned_misses = m if type(m) is int and m >= 0 else None
        w = said.get("wall_s")
        wall_s = float(w) if type(w) in (int, float) and math.isfinite(w) and w >= 0 else None
        why = _protocol_reason(said)
        if why:
            worse("degraded", why)
    elif engine == "zenoh" and not tr.truncated:
        worse("failed", "the trace has no outcome from the launcher: the run was not seen to its end")

    # what happened to the processes, by plan or not
    if injected:
        worse("degraded", "; ".join(injected))
    agents = checked["agents"]
    for role, d in sorted(agents.items()):
        s = d.get("status")
        if s not in (None, "ok") and not (s == "interrupted" and status == "interrupted"):
            worse("degraded", f"{roster.name(role)} ended {str(s)[:80]!r}")

    # the content: others' sessions, what cannot be the run's, what the senders sent and the trace lacks
    src = sources(tr)
    for to, why in [*(("degraded", w) for w in _session_reasons(src)), *_stranger_reasons(src, said)]:
        worse(to, why)
    if findings:
        more = f" (and {len(findings) - 1} more findings)" if len(findings) > 1 else ""
        worse("degraded", f"{findings[0]}{more}")
    if not tr.truncated:  # a truncated trace lacks its tail: said once above
        lacks = audit.missing(tr, scenario)
        if lacks:
            worse("degraded", "trace incomplete: " + "; ".join(lacks))
    for short in audit.shortfalls(tr, scenario, on_the_wall=scenario.run.clock == "wall" and engine != "inproc"):
        worse("degraded", short)
    for role, d in sorted(agents.items()):
        n, c, b = d.get("implausible") or 0, d.get("conflicts") or 0, d.get("bad_messages") or 0
        if n or c or b:
            worse("degraded", f"{roster.name(role)} dropped {n} implausible and {c} conflicting states"
                              + (f", and {b} malformed or oversized messages" if b else ""))
    for role, d in sorted(tr.diags.items()):
        if isinstance(d, dict) and type(d.get("unfaulted")) is int and d["unfaulted"] > 0:
            worse("degraded", f"{d['unfaulted']} messages reached {roster.name(role)} before the start and met "
                              "no link fault")

    # the numbers
    states = checked["states"][roster.LEADER]
    steps = int(states.steps[-1]) if len(states) else None
    final_error = (float(np.linalg.norm(np.array(states.positions[-1], dtype=float) - scenario.source))
                   if steps is not None else None)
    if final_error is not None and not math.isfinite(final_error):
        final_error = None
        worse("degraded", "the leader's last position is out of floating-point range: no final error")
    horizon = max(min(steps * scenario.run.dt, scenario.run.duration), scenario.run.dt) if steps else scenario.run.duration
    ref, ideal_reason = (None, None) if ideal is False else ideal if ideal is not None else ideal_run(scenario, horizon)
    if ideal_reason:
        warnings.append(f"no ideal run to compare with: {ideal_reason}")
    misses_list = [d["deadline_misses"] for d in agents.values() if d.get("deadline_misses") is not None]
    misses = int(sum(misses_list)) if misses_list else None

    # the host, on the wall clock: a miss the plan does not explain is the host's, not the network's
    explained = None
    packet_faults = scenario.link_faults_by(engine) == "packet" and scenario.links_faulted
    if packet_faults and scenario.radio is not None and packets is not None:
        _radio_positions(packets, scenario.run.dt, worse)
    if scenario.run.clock == "wall" and engine != "inproc" and not packet_faults and steps and misses is not None:
        explained = planned_misses if planned_misses is not None else 0 if scenario.plan_empty else None
        if explained is None:
            explained = 0
            worse("degraded", "the launcher did not say how many deadline misses the fault plan explains: the "
                              "misses cannot be told from the host's")
        excess, agent_steps = max(0, misses - explained), len(roster.AGENTS) * steps
        if excess > MISS_BUDGET * agent_steps:
            lat = host["host_lateness_ms"]
            worse("degraded", f"{excess} of {agent_steps} agent-steps missed their deadline beyond the {explained} "
                              f"the fault plan explains, at time_scale {scenario.run.time_scale:g} (host wake-up "
                              f"lateness p99 {_ms(lat.get('p99'))} ms, max {_ms(lat.get('max'))} ms): the run "
                              "measured the host, not only the network; use --clock lockstep or a smaller --time-scale")
    verdict = Verdict(status, tuple(reasons), final_error, float(ref.error[-1]) if ref is not None else None,
                      steps, misses, explained, steps * scenario.run.dt if steps is not None else None, wall_s,
                      links, **host, warnings=tuple(warnings), findings=tuple(findings))
    return verdict, {"checked": checked, "delays": delays, "ideal": (ref, ideal_reason), "packets": packets}


def host_figures(tr: TraceContents, findings: list[str] | None = None) -> dict:
    """The host's figures from the processes' final diags, as :class:`Verdict` names them.

    A diag is data from the wire: a figure that is not what its sender reports (a finite number,
    or the scheduling's text) is left out and said in ``findings``, never carried into a summary."""
    diags = {r: _figures(r, d, findings) for r, d in tr.diags.items() if isinstance(d, dict)}
    services = {r: _figures(r, d, findings) for r, d in tr.service_diags.items()
                if isinstance(d, dict) and r != roster.LAUNCHER}
    fd = services.get(roster.FIELD, {})
    field_cpu = None
    if isinstance(fd.get("serving_cpu_s"), float) and _count(fd.get("served")) and fd["served"] > 1:
        field_cpu = 1e3 * fd["serving_cpu_s"] / (fd["served"] - 1)  # first reply to last
    return {
        "host_lateness_ms": host_lateness(diags),
        "realtime": {r: d.get("realtime") for r, d in sorted({**diags, **services}.items())},
        "cpu_ms_per_step": {r: 1e3 * d["cpu_s"] / tr.diags[r]["steps"] for r, d in sorted(diags.items())
                            if isinstance(d.get("cpu_s"), float) and _count(tr.diags[r].get("steps"))
                            and tr.diags[r]["steps"] > 0},
        "field_cpu_ms_per_query": field_cpu,
        "state_latency_s": {r: {k: d.get(k) for k in ("latency_p50_s", "latency_p99_s", "latency_max_s")}
                            for r, d in sorted(diags.items())},
    }


#: The diag figures :func:`host_figures` reads: the text ones; every other is a number (the
#: counters, ``steps`` among them, are :func:`checked_content`'s).
_TEXT_FIGURES = ("realtime",)
_NUMBER_FIGURES = ("latency_p50_s", "latency_p99_s", "latency_max_s", "wake_lateness_p50_ms", "wake_lateness_p99_ms",
                   "wake_lateness_max_ms", "cpu_s", "serving_cpu_s", "served")


def _figures(role: str, d: dict, findings: list[str] | None) -> dict:
    """``d``'s host figures that are what they should be (absent or ``None``: not reported)."""
    good, bad = {}, []
    for key in (*_TEXT_FIGURES, *_NUMBER_FIGURES):
        v = d.get(key)
        if v is None:
            continue
        if (isinstance(v, str) and len(v) <= 200) if key in _TEXT_FIGURES else _number(v) and abs(v) < 1e300:
            good[key] = float(v) if type(v) is float else v
        else:
            bad.append(key)
    if bad and findings is not None:
        findings.append(f"{roster.name(role)}'s final report has host figures that are not finite numbers or "
                        f"short text ({', '.join(bad)}): not used")
    return good


def _ms(v) -> str:
    return "-" if v is None else f"{v:.3g}"


def _protocol_reason(said: dict) -> str | None:
    """Why the launcher's account of the lockstep protocol (:func:`launch_outcome`) makes the run
    ``degraded``: answers dropped, a second session for a role, or counts that are not counts.
    A launcher that gives no counts (a trace made before it did) is not judged on them."""
    dropped, foreign = said.get("protocol_dropped"), said.get("protocol_foreign")
    if dropped is None and foreign is None:
        return None
    if not (type(dropped) is int and type(foreign) is int and dropped >= -1 and foreign >= -1):
        return "the launcher's counts of the lockstep protocol are not counts"
    if dropped <= 0 and foreign <= 0:
        return None
    roles = said.get("protocol_roles")
    return (f"the lockstep coordinator dropped {max(dropped, 0)} answers to its ticks that were not their role's "
            f"answer to the current tick, {max(foreign, 0)} from a second Zenoh session for a role"
            + (f" ({roles[:200]})" if isinstance(roles, str) and roles else ""))


# -- what of the content can be the run's ------------------------------------------------------


def _count(value, limit: int | None = None) -> bool:
    return type(value) is int and value >= 0 and (limit is None or value <= limit)


def checked_content(tr: TraceContents, scenario, findings: list[str]) -> dict:
    """The states, step rows and final reports that can be the run's; ``findings`` says what
    cannot (it is left out of every number)."""
    n = last_step(scenario)
    states, beyond = {}, {}
    for role in roster.AGENTS:
        held = tr.states.get(role) or StateTable()
        states[role] = held.upto(n)
        if len(states[role]) != len(held):
            beyond[role] = int(held.steps[len(states[role])])
    for role, first in beyond.items():
        findings.append(f"{len(tr.states[role]) - len(states[role])} states of {roster.name(role)} for steps beyond "
                        f"the run's last ({n}), the first for step {first}: not used")
    for role, count in sorted(tr.conflicts.items()):
        findings.append(f"{count} states of {roster.name(role)} differ from the one already in the trace for "
                        "their step (the first is kept)")
    for (topic, schema), count in sorted(tr.misplaced.items()):
        findings.append(f"{count} messages {schema} on {topic}, which is not their sender's key: not used")
    steps, odd_rows = run_steps(tr, n), 0
    for role, rows in steps.items():
        odd_rows += len(tr.steps[role]) - len(rows)
    if odd_rows:
        findings.append(f"{odd_rows} step rows of receive reports for steps beyond the run's last ({n}) or with more "
                        "field queries than a run of that length makes: not used")
    agents = {}
    for role, d in sorted(tr.diags.items()):
        shown, bad = {}, []
        for key in _AGENT_KEYS:
            v = d.get(key)
            ok = v is None or (isinstance(v, str) if key == "status" else
                               _count(v, n + 1 if key in _STEP_COUNTERS else None))
            shown[key] = v if ok else None
            if not ok:
                bad.append(key)
        if bad:
            findings.append(f"{roster.name(role)}'s final report has values no agent of a {n}-step run reports "
                            f"({', '.join(bad)}): not used")
        agents[role] = shown
    return {"states": states, "steps": steps, "agents": agents, "last_step": n}


def _packets(tr: TraceContents, findings: list[str]) -> dict | None:
    stats = tr.netem
    if stats is None:
        return None
    counters = ("packets", "lost", "partitioned", "queue_drops", "duplicated")
    numbers = ("delay_p50_ms", "delay_p99_ms", "delay_max_ms")
    links = stats.get("links", {})
    for name, c in (links.items() if isinstance(links, dict) else [("links", None)]):
        if not (isinstance(c, dict) and all(_count(c.get(k, 0)) for k in counters)
                and all(c.get(k) is None or _number(c.get(k)) for k in numbers)
                and ("radio_packets" not in c or _radio_counters(c))):
            findings.append(f"the link emulator's counters for {name[:40]!r} are not counts: none of its counters shown")
            return None
    try:
        json.dumps(stats, allow_nan=False)
    except (TypeError, ValueError, RecursionError):
        findings.append("the link emulator's report holds values that are not JSON numbers or text: not shown")
        return None
    return stats


def _radio_positions(packets: dict, dt: float, worse) -> None:
    """A packet run's radio decided on the robots' positions, relayed to the emulator as the
    agents publish them: about a step old. A link whose median is older than
    :data:`RADIO_STALE_STEPS` steps, or that had no radio, did not measure what the run claims."""
    stale, missing = [], []
    for a in roster.AGENTS:
        for b in roster.AGENTS:
            c = packets.get("links", {}).get(f"{a}->{b}")
            if a == b or c is None:
                continue
            if "radio_packets" not in c:
                missing.append(f"{a}->{b}")
            elif c["radio_age_p50_ms"] is not None and c["radio_age_p50_ms"] > RADIO_STALE_STEPS * dt * 1e3:
                stale.append(f"{a}->{b} {c['radio_age_p50_ms']:.0f} ms")
    if missing:
        worse("degraded", f"the link emulator applied no radio on {', '.join(missing)}: those links' losses are "
                          "not the radio's")
    if stale:
        worse("degraded", f"the link emulator's radio decided on positions more than {RADIO_STALE_STEPS} steps old "
                          f"at the median ({', '.join(stale)}): its losses are of where the robots were, not are")


def _radio_counters(c: dict) -> bool:
    """Whether a radio link's counters (:meth:`deploy.netem.emulator.LinkState.stats`) are all
    there and can be a link's: counts within its packets, a PER, an expected count and its sd
    that a sum of that many Bernoulli trials can have."""
    n = c.get("radio_packets")
    if not (_count(n, c.get("packets") if _count(c.get("packets")) else None) and _count(c.get("radio_lost"), n)):
        return False
    per, expected, sd = c.get("radio_per"), c.get("radio_lost_expected"), c.get("radio_lost_sd")
    ages = [c.get(k) for k in ("radio_age_p50_ms", "radio_age_max_ms")]
    return ((per is None if n == 0 else _number(per) and 0.0 <= per <= 1.0)
            and _number(expected) and 0.0 <= expected <= n and _number(sd) and 0.0 <= sd <= math.sqrt(n) / 2 + 1e-9
            and all(a is None if n == 0 else _number(a) and a >= 0.0 for a in ages))


def _number(v) -> bool:
    return type(v) in (int, float) and math.isfinite(v)


# -- who sent it ------------------------------------------------------------------------------


def sources(tr: TraceContents) -> dict:
    """Who published on each raw channel, from Zenoh's own session ids and the ACL.

    A raw channel keeps the id in its samples' timestamps (``zenoh_source``). The ACL lets only
    role R's session (R's key and R's id) publish on R's keys (:data:`common.keys.PUBLICATIONS`),
    so the sessions seen on R's keys are R's; no log line enters the map. Returns

    - ``sessions``: role -> the session ids seen on its keys;
    - ``shared``: session id -> the roles whose keys it published on, where more than one;
    - ``by_topic``: topic -> its senders, each a role's name, with the session id beside it where
      that role has several or it spoke for several roles (an id on no role's keys as it is);
    - ``foreign``: a role's topics whose senders are not its one session (their ``by_topic``).
    """
    sessions: dict[str, set[str]] = {}
    roles_of: dict[str, set[str]] = {}
    for topic, zids in tr.sources.items():
        for zid in zids if keys.owner(topic) is not None else ():
            sessions.setdefault(keys.owner(topic), set()).add(zid)
            roles_of.setdefault(zid, set()).add(keys.owner(topic))

    def alone(zid: str) -> bool:  # the one session of the one role it published for
        return len(roles_of.get(zid, ())) == 1 and len(sessions[next(iter(roles_of[zid]))]) == 1

    def label(zid: str) -> str:
        roles = roles_of.get(zid)
        if not roles:
            return zid
        return next(iter(roles)) if alone(zid) else f"{'+'.join(sorted(roles))} ({zid})"

    by_topic = {t: sorted(label(z) for z in zids) for t, zids in sorted(tr.sources.items())}
    foreign = {t: by_topic[t] for t, zids in sorted(tr.sources.items())
               if keys.owner(t) is not None and not all(alone(z) for z in zids)}
    return {"sessions": {r: sorted(z) for r, z in sorted(sessions.items())},
            "shared": {z: sorted(r) for z, r in sorted(roles_of.items()) if len(r) > 1},
            "by_topic": by_topic, "foreign": foreign}


def _session_reasons(src: dict) -> list[str]:
    """Why the run's senders are not one session per role (:func:`sources`)."""
    out = []
    for role, zids in src["sessions"].items():
        if len(zids) > 1:
            both = [_short_topic(t) for t in src["foreign"] if keys.owner(t) == role and len(src["by_topic"][t]) > 1]
            out.append(f"{len(zids)} Zenoh sessions published on {roster.name(role)}'s keys (one role, one "
                       "session)" + (f", on {', '.join(both)} together" if both else ""))
    for roles in src["shared"].values():
        out.append(f"one Zenoh session published on the keys of {len(roles)} roles: "
                   f"{', '.join(roster.name(r) for r in roles)}")
    return out


def _stranger_reasons(src: dict, said) -> list[tuple[str, str]]:
    """``failed``, for each role whose keys carried a session other than the id the launcher says
    the run gave it (``zenoh_ids``): the ACL admits no other, so it did not hold."""
    given = said.get("zenoh_ids") if isinstance(said, dict) else None
    ids = dict(p.split("=", 1) for p in given.split("; ") if "=" in p) if isinstance(given, str) else {}
    return [("failed", f"a Zenoh session not {roster.name(r)}'s own (id {', '.join(sorted(set(z) - {ids[r]}))[:80]}, "
                       f"not {ids[r]}) published on {roster.name(r)}'s keys")
            for r, z in src["sessions"].items() if r in ids and set(z) - {ids[r]}]


def _short_topic(topic: str) -> str:
    """A run's key without ``triseek/<run>/``."""
    return topic.split("/", 2)[-1]
