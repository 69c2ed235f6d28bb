"""``triseek bound SCENARIO --check RESULTS.json``: every run of a sweep against the delay-aware bound.

For each in-process run the sweep recorded the oldest information its agents used in the run's
final window (:mod:`common.settling`); the bound of :func:`common.theory.delay_bound` at *that*
age (the run's estimator, compensation and gate) is what the derivation promises for it
(docs/delay-bound.md). A run that ends outside a finite bound while its final window satisfies
the derivation's assumptions is a bug in the derivation or the code -- the check names it. Runs
the derivation does not cover (no finite bound at their age, a gate that refused g, a settled
speed above the bound's) are counted by reason.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from common.scenario import Scenario
from common.theory import delay_bound


def _get(row: dict, key: str, default=None):
    """A sweep row's value of scenario key ``network.<key>`` (an axis column) or ``<key>``."""
    for k in (f"network.{key}", key):
        if k in row and row[k] is not None:
            return row[k]
    return default


def check_runs(scenario: Scenario, base: dict, rows: list[dict]) -> dict:
    """Each row of a sweep of ``scenario`` (``base``: its :func:`~common.theory.bound_report`)
    against the bound at its final-window information age: ``a_priori`` (the settling speed
    solved for, D3) and ``given_speed`` (at the speed the run measured in its final window)."""
    cache: dict = {}
    # the bound with D3 solved for (a_priori) and with the speed the run measured once settled
    forms = {"a_priori": {"covered_runs": [], "not_covered": {}}, "given_speed": {"covered_runs": [], "not_covered": {}}}
    for row in rows:
        est = _get(row, "estimator", scenario.estimator)
        comp = _get(row, "compensation", scenario.compensation)
        gate = float(_get(row, "min_sine", scenario.min_sine))
        age = row.get("info_age_final_s")
        err = row.get("final_error_m")
        why = None
        if err is None or "info_age_final_s" not in row:
            why = "no final-window measurements (not an in-process run of this version)"
        elif row.get("no_gradient_final_steps"):
            why = "steps without g in the final window (the leader held: outside D6)"
        elif age is None:
            why = "no information age measured in the final window"
        if why is not None:
            for form in forms.values():
                form["not_covered"][why] = form["not_covered"].get(why, 0) + 1
            continue
        age, speed = float(age), row.get("speed_final_mps")
        sc = dataclasses.replace(scenario, min_sine=gate)
        for name, form in forms.items():
            key = (name, est, comp, gate, round(age, 9), None if name == "a_priori" else speed)
            if key not in cache:
                cache[key] = delay_bound(sc, age, comp, base=base, estimator=est,
                                         speed=None if name == "a_priori" else speed)
            b = cache[key]
            if b["bound_m"] is None:
                why = f"no finite bound at its age ({b['status']})"
            elif name == "a_priori" and speed is not None and speed > b["speed_bound_mps"]:
                why = "settled faster than the bound's speed (outside D3)"
            else:
                why = None
            if why is not None:
                form["not_covered"][why] = form["not_covered"].get(why, 0) + 1
                continue
            form["covered_runs"].append({
                **{k: row.get(k) for k in ("delay", "loss", "seed")}, "estimator": est, "compensation": comp,
                "min_sine": gate, "info_age_final_s": age, "final_error_m": err, "bound_m": b["bound_m"],
                "speed_final_mps": speed, "speed_bound_mps": b["speed_bound_mps"], "inside": bool(err <= b["bound_m"])})
    out = {"runs": len(rows)}
    for name, form in forms.items():
        runs = form["covered_runs"]
        ratio = [r["final_error_m"] / r["bound_m"] for r in runs]
        outside = [r for r in runs if not r["inside"]]
        out[name] = {"covered": len(runs), "inside": len(runs) - len(outside), "outside": outside,
                     "not_covered": form["not_covered"],
                     "largest_error_over_bound": max(ratio) if ratio else None,
                     "median_error_over_bound": float(np.median(ratio)) if ratio else None,
                     "largest_age_covered_s": max((r["info_age_final_s"] for r in runs), default=None),
                     "covered_runs": runs}
    out["outside"] = out["a_priori"]["outside"] + out["given_speed"]["outside"]
    return out


def load_rows(path: str | Path) -> list[dict]:
    data = json.loads(Path(path).read_text())
    if not isinstance(data, dict) or not isinstance(data.get("results"), list):
        raise ValueError(f"{path}: not a sweep's results.json (no results)")
    return data["results"]


def plot_bound_vs_delay(scenario: Scenario, base: dict, rows: list[dict], out: str | Path) -> Path:
    """The a-priori bound against the information age (per estimator and compensation) over every
    run's final error at the oldest information its final window used (log scales; filled: a run
    the bound covers, hollow: one it does not -- no finite bound at its age, or g refused)."""
    from common.io.plotting import _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    colors = {("latest", "none"): "tab:red", ("latest", "predict"): "tab:orange",
              ("aligned", "none"): "tab:blue", ("aligned", "predict"): "tab:green"}
    covered = {(r["delay"], r["loss"], r["seed"], r["estimator"], r["compensation"], r["min_sine"])
               for r in check_runs(scenario, base, rows)["a_priori"]["covered_runs"]}
    ages = [r.get("info_age_final_s") or 0.0 for r in rows]
    x_max = max(ages + [1.0]) * 1.5
    floor = 0.01
    for (est, comp), color in colors.items():
        mine = [r for r in rows if _get(r, "estimator", scenario.estimator) == est
                and _get(r, "compensation", scenario.compensation) == comp and r.get("final_error_m") is not None]
        for filled in (True, False):
            pts = [(max(r.get("info_age_final_s") or 0.0, floor), r["final_error_m"]) for r in mine
                   if ((r.get("delay"), r.get("loss"), r.get("seed"), est, comp,
                        float(_get(r, "min_sine", scenario.min_sine))) in covered) == filled]
            if pts:
                ax.scatter(*zip(*pts), s=8 if filled else 10, alpha=0.5, color=color if filled else "none",
                           edgecolors=color, linewidths=0.6,
                           label=f"runs: {est}, {comp}" + ("" if filled else " (not covered)"))
        margin = delay_margin_of(scenario, base, est, comp)
        if margin:
            ds = np.geomspace(floor, margin, 60)
            b = [delay_bound(scenario, d, comp, base=base, estimator=est)["bound_m"] for d in ds]
            ok = [(d, v) for d, v in zip(ds, b) if v is not None]
            ax.plot(*zip(*ok), color=color, lw=2, label=f"bound: {est}, {comp} (finite to {margin:.3g} s)")
    ax.axhline(base["bound_m"], color="k", ls=":", lw=1, label="Theorem 1 (no delay)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(floor * 0.8, x_max)
    ax.set_xlabel(f"oldest information used in the final window (simulated s; 0 drawn at {floor:g})")
    ax.set_ylabel("final error ‖x0 − x*‖ (m)")
    ax.set_title(f"{scenario.name}: delay-aware bound ({base['constants']['region']}) vs measured runs", fontsize=10)
    ax.legend(fontsize=6, loc="upper left", ncol=2)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def delay_margin_of(scenario: Scenario, base: dict, estimator: str, compensation: str) -> float | None:
    from common.theory import delay_margin

    return delay_margin(scenario, compensation, base=base, estimator=estimator)["delay_margin_s"]
