"""Statistics of a sweep's results, per cell (a cell: all the axis values but the seed), with
percentile-bootstrap intervals -- the numbers ``triseek sweep`` writes as ``cells.csv`` and
``triseek sweep-stats`` prints, from any ``results.json`` (the old ones, whose axes are
``delay``, ``loss`` and ``estimator``, too).

The bootstrap (Efron & Tibshirani, *An Introduction to the Bootstrap*, 1993, ch. 13, the
percentile interval) resamples a cell's runs with replacement :data:`RESAMPLES` times from a
generator seeded with :data:`BOOTSTRAP_SEED`, so every number here is the same on every run.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

RESAMPLES = 4000
BOOTSTRAP_SEED = 20240614
LEVEL = 0.95
DIVERGED_M = 10.0
WITHIN_M = 1.0
#: |sin θ12| below which the flown triangle counts as flat: eq. (g) no longer holds it up.
FLAT_SINE = 0.05
OLD_AXES = ("delay", "loss", "estimator")
ALIASES = {"network.estimator": "estimator"}


class StatsError(ValueError):
    """Results that cannot be read as a sweep's, or a comparison that does not fit them."""


def axes_of(summary: dict) -> list[str]:
    """The axis columns of a sweep's results (``results.json`` before axes were recorded: the old three)."""
    if not isinstance(summary, dict) or not isinstance(summary.get("results"), list):
        raise StatsError("not a sweep's results.json (no results)")
    axes = summary.get("axes", list(OLD_AXES))
    missing = [a for a in axes for r in summary["results"] if a not in r]
    if missing:
        raise StatsError(f"a result row has no {missing[0]!r} (expected the axes {', '.join(axes)})")
    return list(axes)


def median_interval(values, rng: np.random.Generator | None = None, resamples: int = RESAMPLES,
                    level: float = LEVEL) -> tuple[float, float, float] | None:
    """The median of ``values`` (1-D, finite) and its percentile-bootstrap interval at ``level``:
    ``(median, low, high)``; ``None`` for no values. One value gives the interval ``[v, v]``."""
    v = np.asarray(values, dtype=float)
    if v.ndim != 1 or not np.all(np.isfinite(v)):
        raise ValueError(f"expected a 1-D array of finite numbers, got {values!r}")
    if v.size == 0:
        return None
    rng = rng or np.random.default_rng(BOOTSTRAP_SEED)
    meds = np.median(v[rng.integers(0, v.size, (resamples, v.size))], axis=1)
    lo, hi = np.percentile(meds, [50 * (1 - level), 50 * (1 + level)])
    return float(np.median(v)), float(lo), float(hi)


def _key(row: dict, axes) -> str:
    return json.dumps([row[a] for a in axes])


def _final(row: dict) -> float | None:
    v = row.get("final_error_m")
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) and not str(row.get("status", "")).startswith("error") else None


def flattened(row: dict) -> bool:
    """The triangle the robots flew went flat after it formed (``min_sine_after_10s`` below
    :data:`FLAT_SINE`; rows from before that column: never)."""
    v = row.get("min_sine_after_10s")
    return isinstance(v, (int, float)) and v < FLAT_SINE


def diverged(row: dict) -> bool:
    """A run diverged: no final error (an error row), a flat triangle after the first 10 s
    (:func:`flattened`), or a final error over :data:`DIVERGED_M` and above the leader's initial
    distance from the source (``initial_error_m``; a run that ends farther than it started but
    within 10 m began near the source). Rows from before those columns: the final error over
    :data:`DIVERGED_M` alone."""
    v = _final(row)
    if v is None or flattened(row):
        return True
    start = row.get("initial_error_m")
    return v > DIVERGED_M and (not isinstance(start, (int, float)) or v > start)


def outcome(row: dict) -> str:
    """``"diverged"`` (:func:`diverged`), ``"converged"`` (not diverged, the final error within
    :data:`WITHIN_M`), or ``"approaching"``: neither, as a run slowed by a cap that has not
    got there in its time."""
    if diverged(row):
        return "diverged"
    return "converged" if _final(row) <= WITHIN_M else "approaching"


def cells(summary: dict) -> list[dict]:
    """One row per cell, in the order the results have them: the axis values, ``n`` runs,
    ``seeds``, ``median_final_error_m`` with its bootstrap interval (``ci_low``, ``ci_high``;
    over the runs that have a final error, ``n_final``), the fractions of each :func:`outcome`
    (``diverged_fraction``, ``converged_fraction``, ``approaching_fraction``) and
    ``flattened_fraction`` (:func:`flattened`, a part of the diverged),
    ``never_within_1m_fraction``, ``median_time_to_1m_s`` (over the runs that got there) and the
    ideal run's final error for the cell's scenario."""
    axes = axes_of(summary)
    groups: dict[str, list[dict]] = {}
    for r in summary["results"]:
        groups.setdefault(_key(r, axes), []).append(r)
    refs = summary.get("references") or []
    extra = [a for a in axes if a not in OLD_AXES]
    out = []
    for rows in groups.values():
        finals = [v for v in map(_final, rows) if v is not None]
        med = median_interval(finals)
        outcomes = [outcome(r) for r in rows]
        t1 = [r["time_to_1m_s"] for r in rows if isinstance(r.get("time_to_1m_s"), (int, float))]
        ref = next((x for x in refs if all(x.get(a) == rows[0][a] for a in extra)), summary.get("ideal") or {})
        out.append({**{a: rows[0][a] for a in axes}, "n": len(rows), "seeds": [r.get("seed") for r in rows],
                    "n_final": len(finals),
                    "median_final_error_m": med[0] if med else None,
                    "ci_low": med[1] if med else None, "ci_high": med[2] if med else None,
                    **{f"{kind}_fraction": outcomes.count(kind) / len(rows) for kind in OUTCOMES},
                    "flattened_fraction": sum(map(flattened, rows)) / len(rows),
                    "never_within_1m_fraction": sum(not isinstance(r.get("time_to_1m_s"), (int, float))
                                                    for r in rows) / len(rows),
                    "median_time_to_1m_s": float(np.median(t1)) if t1 else None,
                    "ideal_final_error_m": ref.get("final_error_m")})
    return out


OUTCOMES = ("diverged", "converged", "approaching")
CELL_FIELDS = ("n", "n_final", "median_final_error_m", "ci_low", "ci_high", "diverged_fraction",
               "converged_fraction", "approaching_fraction", "flattened_fraction",
               "never_within_1m_fraction", "median_time_to_1m_s", "ideal_final_error_m")


def write_cells_csv(summary: dict, table: list[dict], path: str | Path) -> Path:
    """``cells.csv``: the axes in the results' order, then :data:`CELL_FIELDS`."""
    path = Path(path)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[*axes_of(summary), *CELL_FIELDS], extrasaction="ignore")
        w.writeheader()
        w.writerows(table)
    return path


def resolve_axis(summary: dict, axis: str) -> str:
    """``axis`` as the results name it (``network.estimator`` is the column ``estimator``)."""
    axes = axes_of(summary)
    name = axis if axis in axes else ALIASES.get(axis, axis)
    if name not in axes:
        raise StatsError(f"{axis!r} is not an axis of these results (axes: {', '.join(axes)})")
    return name


def level_of(summary: dict, axis: str, text: str):
    """The value of ``axis`` in the results that ``text`` names (``0.3`` for ``0.3``, ``latest``,
    ``[0.4, 0.0]``); :class:`StatsError` listing the levels when none does."""
    levels = []
    for r in summary["results"]:
        if r[axis] not in levels:
            levels.append(r[axis])
    for v in levels:
        if text == str(v) or text == json.dumps(v):
            return v
        try:
            if isinstance(v, (int, float)) and not isinstance(v, bool) and float(text) == v:
                return v
            if isinstance(v, list) and json.loads(text) == v:
                return v
        except ValueError:
            pass
    raise StatsError(f"{axis}: no level {text!r} in the results (levels: {', '.join(map(json.dumps, levels))})")


def compare(summary: dict, axis: str, a, b, resamples: int = RESAMPLES) -> list[dict]:
    """For every pair of cells that differ only in ``axis`` (``a`` in one, ``b`` in the other),
    ``difference`` = median final error at ``b`` minus at ``a``, with its bootstrap interval.

    Paired by seed when both cells have the same seeds (the seeds are resampled together, a
    seed whose run has no final error in either cell left out); otherwise each cell is resampled
    on its own. ``excludes_zero``: the interval lies wholly on one side of 0.

    Parameters
    ----------
    summary : dict
        A sweep's results (its ``results.json``).
    axis : str
        The axis the two cells differ in.
    a, b
        Its two values.
    resamples : int
        Bootstrap resamples per interval.
    """
    axes = axes_of(summary)
    axis = resolve_axis(summary, axis)
    others = [x for x in axes if x != axis]
    groups: dict[str, dict] = {}
    for r in summary["results"]:
        if r[axis] in (a, b):
            groups.setdefault(_key(r, others), {a: [], b: []})[r[axis]].append(r)
    out = []
    for rows in groups.values():
        ra, rb = rows[a], rows[b]
        if not ra or not rb:
            continue
        rng = np.random.default_rng(BOOTSTRAP_SEED)
        seeds_a, seeds_b = [r["seed"] for r in ra], [r["seed"] for r in rb]
        paired = sorted(seeds_a) == sorted(seeds_b) and len(set(seeds_a)) == len(seeds_a)
        if paired:
            by_b = {r["seed"]: _final(r) for r in rb}
            pairs = [(_final(r), by_b[r["seed"]]) for r in ra]
            pairs = np.array([p for p in pairs if None not in p], dtype=float).reshape(-1, 2)
            va, vb = pairs[:, 0], pairs[:, 1]
        else:
            va = np.array([v for v in map(_final, ra) if v is not None], dtype=float)
            vb = np.array([v for v in map(_final, rb) if v is not None], dtype=float)
        diff = lo = hi = None
        if va.size and vb.size:
            diff = float(np.median(vb) - np.median(va))
            if paired:
                idx = rng.integers(0, va.size, (resamples, va.size))
                boot = np.median(vb[idx], axis=1) - np.median(va[idx], axis=1)
            else:
                boot = (np.median(vb[rng.integers(0, vb.size, (resamples, vb.size))], axis=1)
                        - np.median(va[rng.integers(0, va.size, (resamples, va.size))], axis=1))
            lo, hi = (float(x) for x in np.percentile(boot, [50 * (1 - LEVEL), 50 * (1 + LEVEL)]))
        out.append({**{x: ra[0][x] for x in others}, "axis": axis, "a": a, "b": b, "n_a": int(va.size),
                    "n_b": int(vb.size), "paired": paired,
                    "median_a": float(np.median(va)) if va.size else None,
                    "median_b": float(np.median(vb)) if vb.size else None,
                    "difference": diff, "ci_low": lo, "ci_high": hi,
                    "excludes_zero": bool(lo is not None and (lo > 0 or hi < 0))})
    return out
