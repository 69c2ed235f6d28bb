"""The numbers of docs/delay-bound.md, *What it gives*, *Where the looseness is* and the
throttle's table, from the bound itself.

    python -m deploy.study.bound_tables [SCENARIO] [--disc-radius R]

prints them as Markdown (default: paper-field1 on the 20 m disc): the factors between Theorem 1
and the linear estimate of the ideal run's error; the delay-aware bound at a few information
ages, its margin and the fixed point's speed and formation error per hold, estimator and
compensation; and the throttle's bound, fixed point and time to the ball at every delay of the
shipped study. Every number is :mod:`common.theory`'s, so the page can be checked against the code.
"""

from __future__ import annotations

import argparse
import sys

from common.theory import bound_report, delay_bound, delay_margin

AGES = (0.0, 0.05, 0.1)
THROTTLE_DELAYS = (0.0, 0.05, 0.1, 1.0, 5.0, 10.0, 20.0, 30.0)


def _m(v) -> str:
    return "none" if v is None else f"{v:.3f} m"


def _mm(v) -> str:
    return "–" if v is None else f"{1e3 * v:.1f} mm"


def looseness(scenario, base) -> list[str]:
    """Theorem 1's bound against the linear estimate of the ideal run's error at x*, factor by
    factor (the 2-norm of the remainders, their worst direction, kappa against the linear gain)."""
    import numpy as np

    r, k0 = scenario.formation, scenario.gains.k0
    m_h = base["constants"]["M_H_analytic_upper"]
    sq = np.sum(r * r, axis=1)
    sigma = float(np.linalg.svd(r, compute_uv=False)[-1])
    hess = scenario.field.hessian(scenario.source)
    bias = np.linalg.solve(r, 0.5 * np.einsum("ij,jk,ik->i", r, hess, r))  # R*^-1 w at x*
    z_lin = float(np.linalg.norm(np.linalg.solve(hess, bias)))
    worst_dir = 0.5 * float(np.sqrt(np.sum(sq**2))) / sigma  # |w| / sigma*, per unit of M_H
    kappa = base["bound_m"] / base["alpha2_star"]
    mu = float(np.min(np.abs(np.linalg.eigvalsh(hess))))
    return [f"- Theorem 1 (paper's alpha2*): {_m(base['bound_m'])}; with the 2-norm remainder: {_m(base['bound_l2_m'])}",
            f"- sum |r_i*|^2 / sqrt(sum |r_i*|^4): {float(np.sum(sq) / np.sqrt(np.sum(sq**2))):.3f}",
            f"- the worst direction |w|/sigma* = {worst_dir:.3f} M_H against |R*^-1 w(x*)| = "
            f"{float(np.linalg.norm(bias)) / m_h:.3f} M_H: {worst_dir * m_h / float(np.linalg.norm(bias)):.3f}",
            f"- kappa k0 M_H = {kappa * k0 * m_h:.3f} (kappa {kappa:.2f}; min |eig H*| = {mu:.5g}, M_H = {m_h:.5g})",
            f"- the linear estimate |H*^-1 R*^-1 w(x*)| = {z_lin:.4f} m"]


def delay_table(scenario, base) -> list[str]:
    out = ["| hold | estimator | compensation | " + " | ".join(f"age {a:g} s" for a in AGES)
           + " | margin | bound at the margin | v̄, Δ̄ at age 0 |", "|" + " --- |" * (len(AGES) + 6)]
    for hold in (0.0, scenario.run.dt):
        for est in ("latest", "aligned"):
            for comp in ("none", "predict"):
                at = [delay_bound(scenario, a, comp, base=base, estimator=est, hold=hold) for a in AGES]
                m = delay_margin(scenario, comp, base=base, estimator=est, hold=hold)
                zero, margin = at[0], m["delay_margin_s"]
                speed = "–" if zero["speed_bound_mps"] is None else f"{1e3 * zero['speed_bound_mps']:.1f} mm/s"
                out.append(f"| {hold:g} s | `{est}` | `{comp}` | " + " | ".join(_m(r["bound_m"]) for r in at)
                           + f" | {'–' if margin is None else f'{margin:.4f} s'} | "
                           f"{_m((m.get('at_margin') or {}).get('bound_m'))} | "
                           f"{speed}, {_mm(zero['formation_error_bound_m'])} |")
    return out


def throttle_table(scenario, base) -> list[str]:
    out = ["| D (s) | " + " | ".join(f"`{e}` bound | v̄0, Δ̄ | σ | time to 1.1 b (uncapped)" for e in ("latest", "aligned"))
           + " |", "|" + " --- |" * 9]
    for d in THROTTLE_DELAYS:
        cols = []
        for est in ("latest", "aligned"):
            r = delay_bound(scenario, d, "throttle", base=base, estimator=est)
            t, t0 = r.get("time_to_ball_s"), r.get("time_to_ball_uncapped_s")
            speed = "–" if r["speed_bound_mps"] is None else f"{1e3 * r['speed_bound_mps']:.1f} mm/s"
            cols += [_m(r["bound_m"]), f"{speed}, {_mm(r['formation_error_bound_m'])}",
                     "–" if r["sigma_min_R"] is None else f"{r['sigma_min_R']:.3f} m",
                     "–" if t is None else f"{t:,.0f} s".replace(",", " ") + ("" if t0 is None or t0 == t else
                                                                             f" ({t0:,.0f} s)".replace(",", " "))]
        out.append(f"| {d:g} | " + " | ".join(cols) + " |")
    return out


def main(argv: list[str] | None = None) -> int:
    from deploy.catalog import load

    p = argparse.ArgumentParser(prog="python -m deploy.study.bound_tables", description=__doc__.split("\n\n")[0])
    p.add_argument("scenario", nargs="?", default="paper-field1")
    p.add_argument("--disc-radius", type=float, default=20.0)
    args = p.parse_args(argv)
    scenario = load(args.scenario)
    base = bound_report(scenario, disc_radius=args.disc_radius)
    if base["bound_m"] is None:
        print(f"python -m deploy.study.bound_tables: {scenario.name}: Theorem 1 gives no bound on this disc: "
              f"{base['reason']}", file=sys.stderr)
        return 1
    print("\n".join(looseness(scenario, base)))
    print()
    print("\n".join(delay_table(scenario, base)))
    print()
    print("\n".join(throttle_table(scenario, base)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
