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
  from the same initial state, and the largest deviation of the run's leader from it; the LMI
  bound of Theorem 1 (cached in the trace by the writer, else computed) or the reason there is none.

``series`` (not in the JSON) carries the time series the plots need.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from common import roster
from common.io.trace import TraceContents, TraceError, read_trace
from common.theory import bound_of

WITHIN_RADII = (1.0, 0.3)


def scenario_of(tr: TraceContents, path: Path):
    """The scenario stored in a trace's metadata (or a :class:`TraceError` saying why not)."""
    import tomllib

    from common.scenario import ScenarioError, parse_scenario

    text = tr.metadata.get("scenario_toml")
    if not text:
        raise TraceError(f"{path}: the trace's metadata has no scenario")
    try:
        return parse_scenario(tomllib.loads(text), f"{path} (metadata scenario_toml)")
    except (tomllib.TOMLDecodeError, ScenarioError) as err:
        raise TraceError(f"{path}: the trace's scenario is not valid: {err}") from None


def review(path: str | Path, with_series: bool = False) -> dict:
    path = Path(path)
    tr = read_trace(path)
    scenario = scenario_of(tr, path)
    out = {"trace": str(path), "truncated": tr.truncated, **_summary(tr)}
    links, delays = link_stats(tr)
    metrics, series = _metrics(tr, scenario)
    out.update(metrics)
    out["links"] = links
    out["packets"] = tr.netem  # packet emulation: the link emulator's last counters (None otherwise)
    out["sources"] = sources(tr)
    out["agents"] = {r: {k: d.get(k) for k in ("status", "steps", "deadline_misses", "wait_timeouts", "late_steps",
                                               "field_failures", "no_data_steps", "bad_messages", "implausible",
                                               "conflicts")}
                     for r, d in sorted(tr.diags.items())}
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


# -- links -----------------------------------------------------------------------------------


def link_stats(tr: TraceContents) -> tuple[dict, dict]:
    """``({"i->j": stats}, {"i->j": delays array})`` from the receivers' own reports.

    Lost = messages the sender sent on the link that the receiver never got: for states, the
    steps the sender reports as published (up to the receiver's own last step but one: the last
    step only measures and publishes, nobody waits for the others' last states); for queries,
    up to the number the agent reports having issued; for replies, one per query the field
    service took from that agent."""
    rows_by_link: dict[str, list] = {}
    for receiver, rows in tr.received.items():
        for row in rows:
            rows_by_link.setdefault(f"{row.sender}->{receiver}", []).append(row)
    field_got: dict[str, set] = {}
    for row in tr.received.get(roster.FIELD, []):
        field_got.setdefault(row.sender, set()).add(row.seq)
    published = {r: {k for k, row in steps.items() if row.published} for r, steps in tr.steps.items()}
    queries = {r: max((row.queries for row in steps.values()), default=0) for r, steps in tr.steps.items()}
    last_step = {r: max(steps) for r, steps in tr.steps.items() if steps}
    links, delays = {}, {}
    for link in sorted(rows_by_link):
        rows = rows_by_link[link]
        sender, receiver = link.split("->")
        first: dict[int, float] = {}
        for _frm, seq, sent, recv in rows:
            if seq not in first:
                first[seq] = recv - sent
        got = set(first)
        if receiver == roster.FIELD:
            expected = set(range(1, max(max(got), queries.get(sender, 0)) + 1))
        elif sender == roster.FIELD:
            expected = set(range(1, max(max(got), len(field_got.get(receiver, ()))) + 1))
        else:
            sent_steps = published.get(sender) or set(tr.states.get(sender, {}))
            last = last_step.get(receiver, max(sent_steps, default=0))
            expected = {k for k in sent_steps if k <= last - 1} | got
        d = np.fromiter(first.values(), dtype=float)
        delays[link] = d
        links[link] = {
            "expected": len(expected),
            "delivered": len(got),
            "lost": len(expected - got),
            "duplicates": len(rows) - len(first),
            "delay_p50_s": float(np.percentile(d, 50)),
            "delay_p99_s": float(np.percentile(d, 99)),
            "delay_max_s": float(d.max()),
        }
    return links, delays


# -- metrics against the ideal and the bound ---------------------------------------------------


def _positions(tr: TraceContents, role: str) -> tuple[np.ndarray, np.ndarray]:
    held = tr.states.get(role, {})
    steps = np.array(sorted(held), dtype=np.int64)
    pos = np.array([held[k].position for k in steps], dtype=float).reshape(-1, 2)
    return steps, pos


def _first_within(t: np.ndarray, err: np.ndarray, radius: float) -> float | None:
    hit = np.nonzero(err <= radius)[0]
    return float(t[hit[0]]) if hit.size else None


def _metrics(tr: TraceContents, scenario) -> tuple[dict, dict]:
    from common import ideal

    dt, source = scenario.run.dt, scenario.source
    steps0, x0 = _positions(tr, roster.LEADER)
    if not steps0.size:
        raise TraceError("the trace holds no state of the leader (agent 0)")
    t0 = steps0 * dt
    err = np.linalg.norm(x0 - source, axis=1)

    ref = ideal.simulate(scenario, duration=max(float(t0[-1]), dt))
    ideal_x0 = np.stack([np.interp(t0, ref.t, ref.positions[:, 0, k]) for k in (0, 1)], axis=1)
    deviation = np.linalg.norm(x0 - ideal_x0, axis=1)

    # formation error at the steps where all three states are in the trace
    common_steps = sorted(set.intersection(*(set(tr.states.get(r, {})) for r in roster.AGENTS)))
    formation = np.asarray(scenario.formation)
    f_err = np.full(len(common_steps), np.nan)
    for n, k in enumerate(common_steps):
        p = [np.array(tr.states[r][k].position) for r in roster.AGENTS]
        f_err[n] = np.linalg.norm(np.concatenate([p[1] - p[0] - formation[0], p[2] - p[0] - formation[1]]))

    grad_series, grad_stats = {}, {}
    last_step = {r: max(steps) for r, steps in tr.steps.items() if steps}  # only measures: never a g
    leader_at = dict(zip(steps0.tolist(), x0))
    for role in roster.AGENTS:
        rows = [r for k, r in sorted(tr.steps.get(role, {}).items()) if r.gx is not None and k in leader_at]
        if not rows:
            grad_stats[role] = {"peak": None, "median": None, "final": None, "steps_without_estimate":
                                sum(1 for k, r in tr.steps.get(role, {}).items()
                                    if r.gx is None and k != last_step.get(role))}
            continue
        k = np.array([r.step for r in rows])
        g = np.array([[r.gx, r.gy] for r in rows], dtype=float)
        true_g = scenario.field.gradient(np.array([leader_at[s] for s in k]))
        e = np.linalg.norm(g - true_g, axis=1)
        grad_series[role] = (k * dt, e, np.linalg.norm(true_g, axis=1))
        grad_stats[role] = {"peak": float(e.max()), "median": float(np.median(e)), "final": float(e[-1]),
                            "steps_without_estimate": sum(1 for k, r in tr.steps[role].items()
                                                          if r.gx is None and k != last_step.get(role))}

    bound = _bound(tr, scenario)
    misses = [d.get("deadline_misses") for d in tr.diags.values() if d.get("deadline_misses") is not None]
    metrics = {
        "scenario": scenario.name,
        "status": _status(tr, scenario),
        "final_error_m": float(err[-1]),
        "final_step": int(steps0[-1]),
        "ideal_final_error_m": float(ref.error[-1]),
        "max_deviation_from_ideal_m": float(deviation.max()),
        "final_deviation_from_ideal_m": float(deviation[-1]),
        "time_to_within_s": {str(r): _first_within(t0, err, r) for r in WITHIN_RADII},
        "ideal_time_to_within_s": {str(r): ref.time_to_within[r] for r in WITHIN_RADII},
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
              "positions": {r: _positions(tr, r) for r in roster.AGENTS}}
    return metrics, series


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
    parts = topic.split("/")
    if len(parts) >= 4 and parts[2] == "agent":
        return parts[3]
    if len(parts) >= 4 and parts[2] in ("report", "log"):
        return parts[3]
    if len(parts) >= 3 and parts[2] == "control":
        return roster.LAUNCHER
    if len(parts) >= 3 and parts[2] == "field":
        return roster.FIELD
    return None


def _status(tr: TraceContents, scenario) -> str:
    if tr.truncated:
        return "truncated"
    foreign = sources(tr)["foreign"]
    if foreign:
        return f"degraded: {len(foreign)} topics carry messages from a session that is not their role's"
    crashed = {p.role for p in scenario.faults.processes if p.action == "crash"}
    statuses = {d.get("status") for d in tr.diags.values()}
    missing = set(roster.AGENTS) - set(tr.diags)
    if missing - crashed:
        return "incomplete: no final report from agent " + ", ".join(sorted(missing - crashed))
    if statuses - {"ok"}:
        return ",".join(sorted(str(s) for s in statuses))
    suspect = sum(int(d.get("implausible") or 0) + int(d.get("conflicts") or 0) for d in tr.diags.values()
                  if isinstance(d.get("implausible", 0), int) and isinstance(d.get("conflicts", 0), int))
    if suspect:
        return f"degraded: {suspect} implausible or conflicting states dropped by the agents"
    injected = [p.describe() for p in scenario.faults.processes]
    return "degraded: " + "; ".join(injected) if injected else "ok"


def _bound(tr: TraceContents, scenario) -> dict:
    """Theorem 1's bound: the writer's cached copy when the trace has one for this scenario."""
    cached = tr.metadata.get("bound_json")
    if cached:
        try:
            return json.loads(cached)
        except ValueError:
            pass
    return bound_of(scenario)
