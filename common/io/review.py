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
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from common import roster
from common.io.judge import judged, sources
from common.io.trace import TraceContents, TraceError, read_trace
from common.io.trace.tables import StateTable, StepTable

WITHIN_RADII = (1.0, 0.3)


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
    verdict, seen = judged(tr, scenario)
    checked, delays = seen["checked"], seen["delays"]
    out = {"trace": str(path), "truncated": tr.truncated, "complete": tr.integrity.complete, **_summary(tr)}
    metrics, series = _metrics(tr, scenario, checked, path, seen["ideal"], with_series)
    out.update(metrics)
    out["packets"] = seen["packets"]  # packet emulation: the link emulator's last counters (None otherwise)
    out["sources"] = sources(tr)
    out["agents"] = checked["agents"]
    if tr.recovered is not None:
        out["recovered"] = {k: v for k, v in tr.recovered.items() if k != "integrity_json"}
    # the review's own metrics (the verdict's numbers are checked by the judge): out of range
    # is said in review_findings, beside the verdict's findings
    review_findings: list[str] = []
    out = _finite(out, review_findings)
    out["review_findings"] = review_findings
    out.update(verdict.as_dict())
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


# -- metrics against the ideal and the bound ---------------------------------------------------


def _positions(states: dict, role: str) -> tuple[np.ndarray, np.ndarray]:
    held = states.get(role) or StateTable()
    return held.steps.astype(np.int64), np.asarray(held.positions, dtype=float).reshape(-1, 2)


#: Rows of the formation error computed at once (its temporaries are a few times this many floats).
_BLOCK = 1 << 16


def _formation_error(held: list[StateTable], formation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The steps where all three agents' states are in the trace, and the formation error
    ``‖(x_1 − x_0 − d_1, x_2 − x_0 − d_2)‖`` (m) at each."""
    common = held[0].steps
    for h in held[1:]:
        if not np.array_equal(common, h.steps):
            common = np.intersect1d(common, h.steps, assume_unique=True)
    at = [None if np.array_equal(common, h.steps) else np.searchsorted(h.steps, common) for h in held]
    out = np.empty(common.size)
    for lo in range(0, common.size, _BLOCK):
        hi = min(lo + _BLOCK, common.size)
        p = [h.positions[lo:hi] if i is None else h.positions[i[lo:hi]] for h, i in zip(held, at)]
        out[lo:hi] = np.linalg.norm(np.concatenate([p[1] - p[0] - formation[0], p[2] - p[0] - formation[1]], axis=1),
                                    axis=1)
    return common, out


def _first_within(t: np.ndarray, err: np.ndarray, radius: float) -> float | None:
    hit = np.nonzero(err <= radius)[0]
    return float(t[hit[0]]) if hit.size else None


def _metrics(tr: TraceContents, scenario, checked: dict, path: Path, ideal: tuple,
             with_series: bool = True) -> tuple[dict, dict]:
    """The review's metrics, and (``with_series``) the time series behind them for the plots."""
    dt, source = scenario.run.dt, scenario.source
    states = checked["states"]
    steps0, x0 = _positions(states, roster.LEADER)
    if not steps0.size:
        raise TraceError(f"{path}: the trace holds no state of the leader (agent 0)" +
                         (" within the run's steps" if tr.states.get(roster.LEADER) else ""))
    t0 = steps0 * dt
    err = np.linalg.norm(x0 - source, axis=1)

    # never beyond the run: the last state's time is at most the stored scenario's duration
    ref, ideal_reason = ideal
    if ref is not None:
        ideal_x0 = np.stack([np.interp(t0, ref.t, ref.positions[:, 0, k]) for k in (0, 1)], axis=1)
        deviation = np.linalg.norm(x0 - ideal_x0, axis=1)

    # formation error at the steps where all three states are in the trace
    common_steps, f_err = _formation_error([states.get(r) or StateTable() for r in roster.AGENTS],
                                           np.asarray(scenario.formation))

    grad_series, grad_stats = {}, {}
    steps = checked["steps"]
    for role in roster.AGENTS:
        c = steps[role].columns() if role in steps else StepTable().columns()
        k, has_g = c["step"].astype(np.int64), ~np.isnan(c["gx"])
        # the last step only measures: never a g
        without = int(np.count_nonzero(~has_g[:-1]))
        at = np.searchsorted(steps0, k)
        rows = has_g & (at < steps0.size) & (steps0[np.minimum(at, steps0.size - 1)] == k)
        if not rows.any():
            grad_stats[role] = {"peak": None, "median": None, "final": None, "steps_without_estimate": without}
            continue
        k = k[rows]
        g = np.stack([c["gx"][rows], c["gy"][rows]], axis=1)
        true_g = scenario.field.gradient(x0[at[rows]])
        e = np.linalg.norm(g - true_g, axis=1)
        if with_series:
            grad_series[role] = (k * dt, e, np.linalg.norm(true_g, axis=1))
        grad_stats[role] = {"peak": float(e.max()), "median": float(np.median(e)), "final": float(e[-1]),
                            "steps_without_estimate": without}

    bound = _bound(tr, scenario)
    metrics = {
        "scenario": scenario.name,
        "final_step": int(steps0[-1]),
        "ideal_reason": ideal_reason,
        "max_deviation_from_ideal_m": float(deviation.max()) if ref is not None else None,
        "final_deviation_from_ideal_m": float(deviation[-1]) if ref is not None else None,
        "time_to_within_s": {str(r): _first_within(t0, err, r) for r in WITHIN_RADII},
        "ideal_time_to_within_s": {str(r): ref.time_to_within[r] if ref is not None else None for r in WITHIN_RADII},
        "formation_error_m": {"initial": float(f_err[0]) if f_err.size else None,
                              "final": float(f_err[-1]) if f_err.size else None,
                              "max_second_half": float(f_err[len(f_err) // 2:].max()) if f_err.size else None},
        "gradient_error": grad_stats,
        "bound_m": bound.get("bound_m"),
        "bound_reason": bound.get("reason"),
        "bound_status": bound.get("status"),
    }
    if not with_series:
        return metrics, {}
    series = {"t": t0, "error": err, "x0": x0, "ideal": ref, "formation_t": common_steps.astype(np.int64) * dt,
              "formation_error": f_err, "gradient": grad_series,
              "positions": {r: _positions(states, r) for r in roster.AGENTS}}
    return metrics, series


def _bound(tr: TraceContents, scenario) -> dict:
    """Theorem 1's bound: the writer's cached copy when it reads as one and its record's checksum
    vouches for it (an older triseek's trace has none: a damaged digit would go unseen), else
    computed."""
    from common.io.memo import bound_of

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
