"""``triseek bound SCENARIO --check RESULTS.json``: every run of a sweep against the delay-aware bound.

For each in-process run the sweep recorded the oldest information its agents used in the run's
final window (:mod:`common.settling`); the bound of :func:`common.theory.delay_bound` at *that*
age (the run's estimator, compensation and gate) is what the derivation promises for it
(docs/delay-bound.md). A run that ends outside a finite bound while its final window satisfies
the derivation's assumptions is a bug in the derivation or the code -- the check names it. Runs
the derivation does not cover (no finite bound at their age, a g refused or a measurement
missing in the final window, a settled speed or formation error above the bound's) are counted
by reason. With ``throttle`` the bound's speed is the leader's alone (docs/delay-bound.md, step T2): a
throttle row is held to it with its leader's settled speed. And a capped leader is slow anywhere,
so a slow final window is no sign that a throttle run settled: where the cap can act at the
row's age, the row is covered only if the run lasted at least T5's time to the ball.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from common.scenario import Scenario
from common.theory import delay_bound, delay_margin


def _get(row: dict, key: str, default=None):
    """A sweep row's value of scenario key ``network.<key>`` (an axis column) or ``<key>``."""
    for k in (f"network.{key}", key):
        if k in row and row[k] is not None:
            return row[k]
    return default


#: The columns a row of a sweep of SCENARIO may vary and still be checked against its bound: the
#: link faults, the seed and the three keys the bound reads from the row (another axis -- gains,
#: the field, noise -- makes another scenario, which the check does not rebuild).
CHECKED_AXES = {"delay", "loss", "seed", "estimator", "network.estimator", "network.min_sine", "network.compensation"}
#: What a covered row must carry (measured over its final window, common.settling).
NEEDED = ("max_error_final_m", "info_age_final_s", "speed_final_mps", "formation_error_final_m",
          "no_gradient_final_steps", "unmeasured_final_steps")


def _why_not(row: dict) -> str | None:
    """Why the derivation's assumptions exclude ``row`` before any bound is computed, or ``None``."""
    other = sorted(k for k in row if "." in k and k not in CHECKED_AXES)
    if other:
        return f"the axis {other[0]} changes the scenario (the check does not rebuild it)"
    if any(k not in row for k in NEEDED) or row.get("max_error_final_m") is None:
        return "no final-window measurements (not an in-process run of this version)"
    if row["unmeasured_final_steps"]:
        return "steps without a measurement in the final window (outside D6)"
    if row["no_gradient_final_steps"]:
        return "steps without g in the final window (the leader held: outside D6)"
    if row["info_age_final_s"] is None or row["speed_final_mps"] is None or row["formation_error_final_m"] is None:
        return "no information age, speed or formation error measured in the final window"
    return None


def check_runs(scenario: Scenario, base: dict, rows: list[dict], duration: float | None = None) -> dict:
    """Each row of a sweep of ``scenario`` (``base``: its :func:`~common.theory.bound_report`)
    against the bound at its final-window information age, with the scenario's ``dt`` as the
    hold: ``a_priori`` (D3's speeds and formation errors those of the fixed point: a run that
    settled faster or farther from its places is not covered) and ``given_speed`` (the bound for
    the speed the run settled at; a formation error beyond that bound's is not covered), for a
    run that stayed in the disc the constants hold on (D1). A covered run is inside when the
    leader's largest error over the final window is within. ``duration``: the runs' simulated
    length (default the scenario's)."""
    cache: dict = {}
    duration = scenario.run.duration if duration is None else duration
    radius = base.get("disc_radius_m")
    r_star = float(np.linalg.norm(scenario.formation, axis=1).max())
    forms = {"a_priori": {"covered_runs": [], "not_covered": {}}, "given_speed": {"covered_runs": [], "not_covered": {}}}

    def skip(form, why):
        form["not_covered"][why] = form["not_covered"].get(why, 0) + 1

    for row in rows:
        why = _why_not(row)
        if why is not None:
            for form in forms.values():
                skip(form, why)
            continue
        est = _get(row, "estimator", scenario.estimator)
        comp = _get(row, "compensation", scenario.compensation)
        gate = float(_get(row, "min_sine", scenario.min_sine))
        # the speed D3 bounds: every agent's, or with the throttle the leader's (the followers' do not enter)
        speed = row.get("leader_speed_final_mps") if comp == "throttle" else row["speed_final_mps"]
        if speed is None:
            for form in forms.values():
                skip(form, "no leader speed measured in the final window (a throttle row of an older version)")
            continue
        age, formation = float(row["info_age_final_s"]), row["formation_error_final_m"]
        # D1: the leader and the samples it used stayed where the field constants hold
        reach = row["max_error_final_m"] + r_star + formation + speed * (age + scenario.run.dt)
        if radius is not None and reach > radius:
            for form in forms.values():
                skip(form, f"left the disc of {radius:g} m the constants hold on (outside D1)")
            continue
        sc = dataclasses.replace(scenario, min_sine=gate, estimator=est, compensation=comp)
        for name, form in forms.items():
            given = None if name == "a_priori" else speed
            key = (est, comp, gate, round(age, 9), given)
            if key not in cache:
                cache[key] = delay_bound(sc, age, comp, base=base, estimator=est, speed=given)
            b = cache[key]
            if b["bound_m"] is None:
                skip(form, f"no finite bound at its age ({b['status']})")
            elif comp == "throttle" and _capped_unsettled(b, duration):
                skip(form, "a capped run shorter than T5's time to the ball at its age (still approaching, not settled)")
            elif speed > b["speed_bound_mps"] * (1 + 1e-9):
                skip(form, "settled faster than the bound's speed (outside D3)")
            elif formation > b["formation_error_bound_m"]:
                skip(form, "settled farther from its places than the bound's formation error (outside D3)")
            else:
                form["covered_runs"].append({
                    **{k: row.get(k) for k in ("delay", "loss", "seed")}, "estimator": est, "compensation": comp,
                    "min_sine": gate, "info_age_final_s": age, "max_error_final_m": row["max_error_final_m"],
                    "final_error_m": row.get("final_error_m"), "bound_m": b["bound_m"], "speed_final_mps": speed,
                    "speed_bound_mps": b["speed_bound_mps"], "formation_error_final_m": formation,
                    "formation_error_bound_m": b["formation_error_bound_m"],
                    "inside": bool(row["max_error_final_m"] <= b["bound_m"])})
    out = {"runs": len(rows)}
    for name, form in forms.items():
        runs = form["covered_runs"]
        ratio = [r["max_error_final_m"] / r["bound_m"] for r in runs]
        by_age: dict[str, int] = {}
        for r in runs:
            by_age[f"{r['info_age_final_s']:g}"] = by_age.get(f"{r['info_age_final_s']:g}", 0) + 1
        outside = [r for r in runs if not r["inside"]]
        out[name] = {"covered": len(runs), "inside": len(runs) - len(outside), "outside": outside,
                     "not_covered": form["not_covered"], "covered_by_age_s": by_age,
                     "largest_error_over_bound": max(ratio) if ratio else None,
                     "median_error_over_bound": float(np.median(ratio)) if ratio else None,
                     "largest_age_covered_s": max((r["info_age_final_s"] for r in runs), default=None),
                     "covered_runs": runs}
    out["outside"] = out["a_priori"]["outside"] + out["given_speed"]["outside"]
    return out


def _capped_unsettled(b: dict, duration: float) -> bool:
    """Whether a throttle run of ``duration`` s cannot be taken as settled by the bound ``b`` at its
    age: the cap can act there (T5's time is not the uncapped one) and the run is shorter than
    T5's time to the ball; without T5's time (no disc) it cannot be told, so it is not taken."""
    if "time_to_ball_s" not in b:
        return True
    t = b["time_to_ball_s"]
    return t is not None and t != b["time_to_ball_uncapped_s"] and duration < t


def load_results(path: str | Path) -> dict:
    """A sweep's ``results.json``; :class:`ValueError` if it is not one."""
    data = json.loads(Path(path).read_text())
    if not isinstance(data, dict) or not isinstance(data.get("results"), list):
        raise ValueError(f"{path}: not a sweep's results.json (no results)")
    return data


def load_rows(path: str | Path) -> list[dict]:
    return load_results(path)["results"]


def plot_bound_vs_delay(scenario: Scenario, base: dict, rows: list[dict], check: dict, out: str | Path) -> Path:
    """The a-priori bound against the information age (per estimator and compensation) over every
    run's final error at the oldest information its final window used (log scales; filled: a run
    the bound covers, hollow: one it does not -- no finite bound at its age, or g refused);
    ``check``: :func:`check_runs` of those rows.

    Parameters
    ----------
    scenario : Scenario
        The sweep's base scenario (its field and gains give the bound).
    base : dict
        The bound without delay (:func:`common.theory.bound_of`).
    rows : list of dict
        The sweep's rows.
    check : dict
        :func:`check_runs` of ``rows``.
    out : str or Path
        The figure's file.
    """
    from common.io.plotting import _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    colors = {("latest", "none"): "tab:red", ("latest", "predict"): "tab:orange", ("latest", "throttle"): "tab:brown",
              ("aligned", "none"): "tab:blue", ("aligned", "predict"): "tab:green", ("aligned", "throttle"): "tab:purple"}
    covered = {(r["delay"], r["loss"], r["seed"], r["estimator"], r["compensation"], r["min_sine"])
               for r in check["a_priori"]["covered_runs"]}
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
        margin = delay_margin(scenario, comp, base=base, estimator=est)["delay_margin_s"]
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

