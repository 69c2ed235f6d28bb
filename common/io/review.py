"""``triseek review``: what happened in a run and how far it was from the proof, from its trace alone.

:func:`review` reads a trace (:func:`common.io.trace.read_trace`) and returns a JSON-ready dict:

- ``summary``: like ``mcap info`` -- per channel its schema, encoding, message count, rate
  (per simulated second) and time range; the run's metadata.
- ``links``: per directed link ``"from->to"`` (agents ``0 1 2`` and ``field``), as the receiver
  saw it from its own receive reports (:class:`common.messages.Report`): messages delivered
  (distinct sequence numbers), lost (gaps in the sequence numbers up to the highest one the
  sender is known to have sent), duplicates, and the delivery delay publish -> receive in
  simulated seconds (p50/p99/max).
- metrics: final error, time to within 1 m and 0.3 m, formation error, the gradient estimate's
  error ``‖g − ∇f(x_0)‖`` per agent; the ideal closed loop recomputed from the trace's scenario
  from the same initial state over the run's own length (within a bounded computation:
  ``ideal_reason`` says why when it is not computed), and the largest deviation of the run's
  leader from it; the LMI bound of Theorem 1 (cached in the trace by the writer, else
  computed) or the reason there is none.
- ``integrity`` and ``complete``: how the file checked (:class:`common.io.trace.Integrity`).
  A review is of the whole run only when ``complete``; otherwise ``status`` says ``damaged``
  (bad chunks named, exit 2 from the command) or ``truncated``.
- ``findings``: content that decodes but cannot be the run's own (a sender that is no process
  of the run, a state beyond the run's last step, a count that is not a number ...): such
  messages are left out of the numbers, and the status says ``degraded``.

``series`` (not in the JSON) carries the time series the plots need.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from common import roster
from common.io import audit
from common.io.trace import TraceContents, TraceError, read_trace

WITHIN_RADII = (1.0, 0.3)
#: Evaluations of the closed loop the ideal run may take (~1 s here; a 500 s paper-field1 run
#: takes ~400): a stiff stored scenario is said to be stiff, not integrated for hours.
IDEAL_MAX_RHS = 20_000
#: Diagnostics counters that count steps: none can exceed the run's steps.
_STEP_COUNTERS = ("steps", "deadline_misses", "wait_timeouts", "late_steps", "field_failures", "no_data_steps")
_AGENT_KEYS = ("status", "steps", "deadline_misses", "wait_timeouts", "late_steps", "field_failures",
               "no_data_steps", "bad_messages", "implausible", "conflicts")


def scenario_of(tr: TraceContents, path: Path):
    """The scenario stored in a trace's metadata (or a :class:`TraceError` saying why not)."""
    import tomllib

    from common.scenario import MAX_FILE_BYTES, parse_scenario

    text = tr.metadata.get("scenario_toml")
    if not text:
        raise TraceError(f"{path}: the trace's metadata has no scenario")
    if len(text) > MAX_FILE_BYTES:  # the limit a scenario file has
        raise TraceError(f"{path}: the trace's scenario is larger than {MAX_FILE_BYTES // 1024} KiB: not a scenario")
    try:
        return parse_scenario(tomllib.loads(text), f"{path} (metadata scenario_toml)")
    # the stored scenario is data from a file: whatever it holds (a 5000-digit integer, arrays
    # nested 5000 deep, a type the parser does not expect) is a reason to refuse, never a crash
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, ArithmeticError, RecursionError) as err:
        kind = "" if isinstance(err, ValueError) else f"{type(err).__name__}: "
        raise TraceError(f"{path}: the trace's scenario is not valid: {kind}{' '.join(str(err).split())[:300]}") \
            from None


def review(path: str | Path, with_series: bool = False) -> dict:
    path = Path(path)
    tr = read_trace(path)
    integ = tr.integrity
    try:
        scenario = scenario_of(tr, path)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numbers out of range are found and said, not printed
            return _review(tr, scenario, path, with_series)
    except TraceError as err:
        if integ.status == "damaged":
            raise TraceError(f"{err} (and the trace is {integ.headline()})") from None
        raise


def _review(tr: TraceContents, scenario, path: Path, with_series: bool) -> dict:
    findings: list[str] = []
    checked = _checked(tr, scenario, findings)
    out = {"trace": str(path), "truncated": tr.truncated, "complete": tr.integrity.complete, **_summary(tr)}
    links, delays = link_stats(tr, scenario, findings)
    metrics, series = _metrics(tr, scenario, checked, path)
    out.update(metrics)
    out["links"] = links
    out["packets"] = _packets(tr, findings)  # packet emulation: the link emulator's last counters (None otherwise)
    out["sources"] = sources(tr)
    out["agents"] = checked["agents"]
    if tr.recovered is not None:
        out["recovered"] = {k: v for k, v in tr.recovered.items() if k != "integrity_json"}
    out = _finite(out, findings)
    out["status"] = _status(tr, scenario, checked, findings)
    out["findings"] = findings
    out["integrity"] = tr.integrity.as_dict()
    if with_series:
        series["delays"] = delays
        series["scenario"] = scenario
        out["series"] = series
    return out


# -- like mcap info -------------------------------------------------------------------------


def _summary(tr: TraceContents) -> dict:
    first = min(r[0] for r in tr.time_range.values())
    last = max(r[1] for r in tr.time_range.values())
    duration = (last - first) / 1e9
    info = {}
    for topic in sorted(tr.counts):
        schema, encoding = tr.channels.get(topic, ("", ""))
        a, b = tr.time_range[topic]
        # over the whole trace's span: two messages a millisecond apart are not "1000/s"
        info[topic] = {"schema": schema, "encoding": encoding, "messages": tr.counts[topic],
                       "rate_hz": tr.counts[topic] / duration if duration > 0 else None,
                       "first_s": a / 1e9, "last_s": b / 1e9}
    meta = {k: v for k, v in tr.metadata.items() if k not in ("scenario_toml", "bound_json")}
    return {
        "channels": {t: tr.counts[t] for t in sorted(tr.counts)},
        "channel_info": info,
        "schemas": sorted({s for s, _ in tr.channels.values() if s}),
        "start_s": first / 1e9,
        "end_s": last / 1e9,
        "duration_s": duration,
        "messages": int(sum(tr.counts.values())),
        "invalid_messages": tr.invalid,
        "metadata": meta,
    }


# -- what of the content can be the run's ------------------------------------------------------


def _last_step(scenario) -> int:
    """The run's last step ``N = duration / dt`` (its agents step ``0 .. N``)."""
    ratio = scenario.run.duration / scenario.run.dt
    return int(round(ratio)) if math.isfinite(ratio) else 2**63


def _count(value, limit: int | None = None) -> bool:
    return type(value) is int and value >= 0 and (limit is None or value <= limit)


def _checked(tr: TraceContents, scenario, findings: list[str]) -> dict:
    """The states, step rows and final reports that can be the run's; ``findings`` says what
    cannot (it is left out of every number below)."""
    n = _last_step(scenario)
    states, beyond = {}, {}
    for role in roster.AGENTS:
        held = tr.states.get(role, {})
        states[role] = {k: s for k, s in held.items() if k <= n}
        if len(states[role]) != len(held):
            beyond[role] = min(k for k in held if k > n)
    for role, first in beyond.items():
        findings.append(f"{len(tr.states[role]) - len(states[role])} states of {roster.name(role)} for steps beyond "
                        f"the run's last ({n}), the first for step {first}: not used")
    for role, count in sorted(tr.conflicts.items()):
        findings.append(f"{count} states of {roster.name(role)} differ from the one already in the trace for "
                        "their step (the first is kept)")
    for (topic, schema), count in sorted(tr.misplaced.items()):
        findings.append(f"{count} messages {schema} on {topic}, which is not their sender's key: not used")
    steps, odd_rows = {}, 0
    for role, rows in tr.steps.items():
        steps[role] = {k: r for k, r in rows.items() if k <= n and r.queries <= n + 1}
        odd_rows += len(rows) - len(steps[role])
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
    for name, c in stats.get("links", {}).items():
        if not (all(_count(c.get(k, 0)) for k in counters)
                and all(c.get(k) is None or _number(c.get(k)) for k in ("delay_p50_ms", "delay_p99_ms", "delay_max_ms"))):
            findings.append(f"the link emulator's counters for {name[:40]!r} are not counts: none of its counters shown")
            return None
    try:
        json.dumps(stats, allow_nan=False)
    except (TypeError, ValueError, RecursionError):
        findings.append("the link emulator's report holds values that are not JSON numbers or text: not shown")
        return None
    return stats


def _number(v) -> bool:
    return type(v) in (int, float) and math.isfinite(v)


# -- links -----------------------------------------------------------------------------------


def link_stats(tr: TraceContents, scenario=None, findings: list[str] | None = None) -> tuple[dict, dict]:
    """``({"i->j": stats}, {"i->j": delays array})`` from the receivers' own reports.

    Lost = messages the sender sent on the link that the receiver never got: for states, the
    steps the sender reports as published (up to the receiver's own last step but one: the last
    step only measures and publishes, nobody waits for the others' last states); for queries,
    up to the number the agent reports having issued; for replies, one per query the field
    service took from that agent.

    A row that cannot be a message of the run -- from a sender that is no process of the run,
    or (given the ``scenario``) with a sequence number or a time no run of its length has -- is
    left out, and ``findings`` says how many."""
    n = _last_step(scenario) if scenario is not None else None
    span = None
    if scenario is not None:
        d = scenario.run.duration
        span = (-(d + 3600.0), 2 * d + 3600.0)  # generous: wall-clock runs stamp around their start
    ends = set(roster.LINK_ENDS)
    rows_by_link: dict[tuple[str, str], list] = {}
    odd = {"sender": [], "seq": 0, "time": 0}
    for receiver, rows in tr.received.items():
        for row in rows:
            if row.sender not in ends or row.sender == receiver:  # the receiver is one (trace.py sees to it)
                odd["sender"].append((row.sender, receiver))
            elif n is not None and row.seq > n + 1:
                odd["seq"] += 1
            elif span is not None and not (span[0] <= row.sent_s <= span[1] and span[0] <= row.recv_s <= span[1]):
                odd["time"] += 1
            else:
                rows_by_link.setdefault((row.sender, receiver), []).append(row)
    if findings is not None:
        if odd["sender"]:
            sender, receiver = odd["sender"][0]
            findings.append(f"{len(odd['sender'])} receive-report rows name a sender that is no link of the run "
                            f"(e.g. {sender[:40]!r} in {roster.name(receiver)}'s): not used")
        if odd["seq"]:
            findings.append(f"{odd['seq']} receive-report rows have a sequence number beyond what a {n}-step run "
                            "sends: not used")
        if odd["time"]:
            findings.append(f"{odd['time']} receive-report rows have times no message of the run can have: not used")
    steps = {r: {k: row for k, row in s.items() if n is None or (k <= n and row.queries <= n + 1)}
             for r, s in tr.steps.items()}
    field_got: dict[str, set] = {}
    for (sender, receiver), rows in rows_by_link.items():
        if receiver == roster.FIELD:
            field_got.setdefault(sender, set()).update(row.seq for row in rows)
    published = {r: {k for k, row in s.items() if row.published} for r, s in steps.items()}
    queries = {r: max((row.queries for row in s.values()), default=0) for r, s in steps.items()}
    last_step = {r: max(s) for r, s in steps.items() if s}
    states = {r: {k for k in held if n is None or k <= n} for r, held in tr.states.items()}
    links, delays = {}, {}
    for sender, receiver in sorted(rows_by_link):
        rows = rows_by_link[(sender, receiver)]
        first: dict[int, float] = {}
        for _frm, seq, sent, recv in rows:
            if seq not in first:
                first[seq] = recv - sent
        got = set(first)
        if receiver == roster.FIELD or sender == roster.FIELD:
            # queries and replies are numbered 1, 2, ...: the highest known count, counted not listed
            known = queries.get(sender, 0) if receiver == roster.FIELD else len(field_got.get(receiver, ()))
            top = max(max(got), known)
            expected, lost = top, top - sum(1 for s in got if 1 <= s <= top)
        else:
            sent_steps = published.get(sender) or states.get(sender, set())
            last = last_step.get(receiver, max(sent_steps, default=0))
            want = {k for k in sent_steps if k <= last - 1} | got
            expected, lost = len(want), len(want - got)
        d = np.fromiter(first.values(), dtype=float)
        link = f"{sender}->{receiver}"
        delays[link] = d
        links[link] = {
            "expected": expected,
            "delivered": len(got),
            "lost": lost,
            "duplicates": len(rows) - len(first),
            "delay_p50_s": float(np.percentile(d, 50)),
            "delay_p99_s": float(np.percentile(d, 99)),
            "delay_max_s": float(d.max()),
        }
    return links, delays


# -- metrics against the ideal and the bound ---------------------------------------------------


def _positions(states: dict, role: str) -> tuple[np.ndarray, np.ndarray]:
    held = states.get(role, {})
    steps = np.array(sorted(held), dtype=np.int64)
    pos = np.array([held[k].position for k in steps], dtype=float).reshape(-1, 2)
    return steps, pos


def _first_within(t: np.ndarray, err: np.ndarray, radius: float) -> float | None:
    hit = np.nonzero(err <= radius)[0]
    return float(t[hit[0]]) if hit.size else None


def _metrics(tr: TraceContents, scenario, checked: dict, path: Path) -> tuple[dict, dict]:
    dt, source = scenario.run.dt, scenario.source
    states = checked["states"]
    steps0, x0 = _positions(states, roster.LEADER)
    if not steps0.size:
        raise TraceError(f"{path}: the trace holds no state of the leader (agent 0)" +
                         (" within the run's steps" if tr.states.get(roster.LEADER) else ""))
    t0 = steps0 * dt
    err = np.linalg.norm(x0 - source, axis=1)

    # never beyond the run: the last state's time is at most the stored scenario's duration
    ref, ideal_reason = ideal_run(scenario, max(min(float(t0[-1]), scenario.run.duration), dt))
    if ref is not None:
        ideal_x0 = np.stack([np.interp(t0, ref.t, ref.positions[:, 0, k]) for k in (0, 1)], axis=1)
        deviation = np.linalg.norm(x0 - ideal_x0, axis=1)

    # formation error at the steps where all three states are in the trace
    common_steps = sorted(set.intersection(*(set(states.get(r, {})) for r in roster.AGENTS)))
    formation = np.asarray(scenario.formation)
    f_err = np.full(len(common_steps), np.nan)
    for n, k in enumerate(common_steps):
        p = [np.array(states[r][k].position) for r in roster.AGENTS]
        f_err[n] = np.linalg.norm(np.concatenate([p[1] - p[0] - formation[0], p[2] - p[0] - formation[1]]))

    grad_series, grad_stats = {}, {}
    steps = checked["steps"]
    last_step = {r: max(s) for r, s in steps.items() if s}  # only measures: never a g
    leader_at = dict(zip(steps0.tolist(), x0))
    for role in roster.AGENTS:
        mine = steps.get(role, {})
        without = sum(1 for k, r in mine.items() if r.gx is None and k != last_step.get(role))
        rows = [r for k, r in sorted(mine.items()) if r.gx is not None and k in leader_at]
        if not rows:
            grad_stats[role] = {"peak": None, "median": None, "final": None, "steps_without_estimate": without}
            continue
        k = np.array([r.step for r in rows])
        g = np.array([[r.gx, r.gy] for r in rows], dtype=float)
        true_g = scenario.field.gradient(np.array([leader_at[s] for s in k]))
        e = np.linalg.norm(g - true_g, axis=1)
        grad_series[role] = (k * dt, e, np.linalg.norm(true_g, axis=1))
        grad_stats[role] = {"peak": float(e.max()), "median": float(np.median(e)), "final": float(e[-1]),
                            "steps_without_estimate": without}

    bound = _bound(tr, scenario)
    misses = [d["deadline_misses"] for d in checked["agents"].values() if d.get("deadline_misses") is not None]
    metrics = {
        "scenario": scenario.name,
        "final_error_m": float(err[-1]),
        "final_step": int(steps0[-1]),
        "ideal_final_error_m": float(ref.error[-1]) if ref is not None else None,
        "ideal_reason": ideal_reason,
        "max_deviation_from_ideal_m": float(deviation.max()) if ref is not None else None,
        "final_deviation_from_ideal_m": float(deviation[-1]) if ref is not None else None,
        "time_to_within_s": {str(r): _first_within(t0, err, r) for r in WITHIN_RADII},
        "ideal_time_to_within_s": {str(r): ref.time_to_within[r] if ref is not None else None for r in WITHIN_RADII},
        "formation_error_m": {"initial": float(f_err[0]) if f_err.size else None,
                              "final": float(f_err[-1]) if f_err.size else None,
                              "max_second_half": float(f_err[len(f_err) // 2:].max()) if f_err.size else None},
        "gradient_error": grad_stats,
        "deadline_misses": int(sum(misses)) if misses else None,
        "bound_m": bound.get("bound_m"),
        "bound_reason": bound.get("reason"),
        "bound_status": bound.get("status"),
    }
    series = {"t": t0, "error": err, "x0": x0, "ideal": ref, "formation_t": np.array(common_steps) * dt,
              "formation_error": f_err, "gradient": grad_series,
              "positions": {r: _positions(states, r) for r in roster.AGENTS}}
    return metrics, series


class _Budgeted:
    """The scenario's field, counting its evaluations: past ``limit`` the integration is stopped."""

    def __init__(self, field, limit: int):
        self._field, self._left = field, limit

    def value(self, x):
        self._left -= 1
        if self._left < 0:
            raise _OverBudget()
        return self._field.value(x)

    def __getattr__(self, name):
        return getattr(self._field, name)


class _OverBudget(Exception):
    pass


def stiffness(scenario) -> float:
    """An upper estimate of the fastest rate (1/s) of the closed loop: the followers' formation
    gains ``k_i`` (eq. vi) and the leader's ascent ``k0 |H|``, with the field's Hessian bounded by
    ``2 A λ_max(Q)`` per term."""
    hess = sum(2.0 * abs(t.amplitude) * float(np.abs(np.linalg.eigvalsh(np.asarray(t.q))).max())
               for t in scenario.field.terms)
    g = scenario.gains
    return float(max(g.k1, g.k2, g.k0 * hess))


def ideal_run(scenario, horizon: float):
    """``(IdealRun, None)``, or ``(None, reason)`` when it cannot be computed within the review's
    budget (:data:`IDEAL_MAX_RHS` evaluations) or leaves floating-point range."""
    from common import ideal
    from common.law import SingularFormationError

    # DOP853's steps are bounded by stability to ~3.3/rate, 12 evaluations each: ~4 per rate-second
    needed = 4.0 * horizon * stiffness(scenario)
    if not needed <= IDEAL_MAX_RHS:
        return None, (f"not computed: the closed loop is stiff (fastest rate ~{stiffness(scenario):.3g} /s from the "
                      f"gains and the field's curvature; over {horizon:.6g} s an explicit integrator needs "
                      f"~{needed:.2g} evaluations, the review's budget is {IDEAL_MAX_RHS})")
    try:
        run = ideal.simulate(replace(scenario, field=_Budgeted(scenario.field, 2 * IDEAL_MAX_RHS)), duration=horizon)
    except _OverBudget:
        return None, f"not computed: the integration needed more than {2 * IDEAL_MAX_RHS} evaluations (stiff)"
    except (SingularFormationError, RuntimeError, ArithmeticError, ValueError, np.linalg.LinAlgError) as err:
        return None, f"not computed: {type(err).__name__}: {' '.join(str(err).split())[:200]}"
    if not (np.all(np.isfinite(run.error)) and np.all(np.isfinite(run.positions))):
        return None, "not computed: the ideal run leaves floating-point range"
    return run, None


def _bound(tr: TraceContents, scenario) -> dict:
    """Theorem 1's bound: the writer's cached copy when it reads as one and its record's checksum
    vouches for it (an older triseek's trace has none: a damaged digit would go unseen), else
    computed."""
    from common.theory import bound_of

    cached = tr.metadata.get("bound_json")
    if cached is not None and "bound_json" in tr.unverified_metadata:
        tr.integrity.unchecked("metadata bound_json: no checksum, so not used: the bound computed again")
        cached = None
    if cached is not None:
        try:
            value = json.loads(cached)
        except (ValueError, RecursionError):
            value = None
        if _is_bound(value):
            return value
        tr.integrity.damaged(f"metadata bound_json is not Theorem 1's bound as triseek writes it "
                             f"({type(value).__name__ if value is not None else 'not JSON'}): ignored, the bound "
                             "computed again", lost=False)
    try:
        return bound_of(scenario)
    except (RuntimeError, ArithmeticError, ValueError, np.linalg.LinAlgError) as err:
        return {"bound_m": None, "status": "not computed", "reason": f"{type(err).__name__}: {err}"[:300]}


def _is_bound(value) -> bool:
    return (isinstance(value, dict) and isinstance(value.get("status"), str)
            and isinstance(value.get("reason"), (str, type(None)))
            and (value.get("bound_m") is None or (_number(value["bound_m"]) and value["bound_m"] >= 0)))


def _finite(value, findings: list[str]):
    """``value`` with every non-finite number replaced by ``None`` (JSON has none), and said so."""
    bad = []

    def walk(v):
        if isinstance(v, float) and not math.isfinite(v):
            bad.append(v)
            return None
        if isinstance(v, dict):
            return {k: walk(x) for k, x in v.items()}
        if isinstance(v, list):
            return [walk(x) for x in v]
        return v

    out = walk(value)
    if bad:
        findings.append(f"{len(bad)} numbers of the review are out of floating-point range (states far out of "
                        "reach?): shown as none")
    return out


_SESSION = re.compile(r"Zenoh session ([0-9a-f]+)")


def sources(tr: TraceContents) -> dict:
    """Who published on each raw channel: per topic, the roles whose Zenoh session sent on it
    (each process logs its session id when it opens; an id no process of the run logged is
    given as it is), and ``foreign``: topics with a sender that is not the topic's own role."""
    role_of = {}
    for _t, sender, _level, text in tr.logs:
        m = _SESSION.search(text)
        if m:
            role_of[m.group(1)] = sender
    by_topic = {t: sorted(role_of.get(z, z) for z in zids) for t, zids in sorted(tr.sources.items())}
    foreign = {}
    for topic, roles in by_topic.items():
        owner = _owner(topic)
        if owner is not None and any(r != owner for r in roles):
            foreign[topic] = roles
    return {"by_topic": by_topic, "foreign": foreign}


def _owner(topic: str) -> str | None:
    """The role that alone publishes on a run's topic (``None``: not one role's)."""
    from common import keys

    return keys.owner(topic)


def _status(tr: TraceContents, scenario, checked: dict, findings: list[str]) -> str:
    integ = tr.integrity
    if not integ.complete:
        return integ.headline() if integ.status == "damaged" else "truncated"
    foreign = sources(tr)["foreign"]
    if foreign:
        return f"degraded: {len(foreign)} topics carry messages from a session that is not their role's"
    if findings:
        more = f" (and {len(findings) - 1} more findings)" if len(findings) > 1 else ""
        return f"degraded: {findings[0]}{more}"
    agents = checked["agents"]
    crashed = scenario.faults.crashed
    statuses = {d.get("status") for d in agents.values()}
    missing = set(roster.AGENTS) - set(agents)
    if missing - crashed:
        return "incomplete: no final report from agent " + ", ".join(sorted(missing - crashed))
    if statuses - {"ok"}:
        return ",".join(sorted(str(s) for s in statuses))
    gaps = audit.missing(tr, scenario) + audit.shortfalls(tr, scenario)  # what the senders say they sent, could not do
    if gaps:
        more = f" (and {len(gaps) - 1} more)" if len(gaps) > 1 else ""
        return f"degraded: {gaps[0]}{more}"
    suspect = sum((d.get("implausible") or 0) + (d.get("conflicts") or 0) for d in agents.values())
    if suspect:
        return f"degraded: {suspect} implausible or conflicting states dropped by the agents"
    injected = [p.describe() for p in scenario.faults.processes]
    return "degraded: " + "; ".join(injected) if injected else "ok"
