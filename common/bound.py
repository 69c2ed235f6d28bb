r"""Theorem 1's bound (eq. thMain): the JSON report of ``triseek bound`` and the bound a trace caches.

Lemma 2 bounds the uncertainties with :math:`\alpha_1 = 2 G_H k_0` and
:math:`\alpha_2^* \le \tfrac{k_0 M_H}{2} \|R^{*-1}\| (\|r_1^*\|^2 + \|r_2^*\|^2)`; if eq. (LMI)
holds for some :math:`\lambda > 0` (:mod:`common.lmi`), Theorem 1 gives

.. math::

    \limsup_{t\to\infty} \|x_0(t) - x^*\| \le \alpha_2^* \sqrt{\frac{\gamma_1}{\lambda\, \sigma_{min}(P)}} .

``bound_m`` is that, with the paper's :math:`\alpha_2^*`; ``bound_l2_m`` the same theorem with the
tighter :func:`alpha2_l2_bound` (the delay-aware bound's :math:`\epsilon`, docs/delay-bound.md, step 3).
"""

from __future__ import annotations

import numpy as np
from scipy import optimize

from common.field_constants import field_constants
from common.lmi import LmiResult, LmiSolver
from common.scenario import Scenario

def alpha2_star_bound(scenario: Scenario, m_h: float) -> float:
    r""":math:`\frac{k_0 M_H}{2} \|R^{*-1}\| (\|r_1^*\|^2 + \|r_2^*\|^2)` (Lemma 2, eq. constraints1)."""
    r = scenario.formation
    inv_norm = 1.0 / float(np.linalg.svd(r, compute_uv=False)[-1])
    return 0.5 * scenario.gains.k0 * m_h * inv_norm * float(np.sum(r * r))


def alpha2_l2_bound(scenario: Scenario, m_h: float) -> float:
    r""":math:`\frac{k_0 M_H}{2} \|R^{*-1}\| \sqrt{\|r_1^*\|^4 + \|r_2^*\|^4}`: Lemma 2's bound with the
    vector of the two Taylor remainders :math:`h_i = \tfrac12 r_i^{*T} \nabla^2 f(\xi_i) r_i^*` taken
    in the 2-norm. Each :math:`|h_i| \le \tfrac{M_H}{2} \|r_i^*\|^2`, so
    :math:`\|h\| \le \tfrac{M_H}{2}\sqrt{\sum_i \|r_i^*\|^4}`, which the paper bounds further by the sum
    of squares (:func:`alpha2_star_bound`; equal only when a row is zero)."""
    r = scenario.formation
    inv_norm = 1.0 / float(np.linalg.svd(r, compute_uv=False)[-1])
    return 0.5 * scenario.gains.k0 * m_h * inv_norm * float(np.sqrt(np.sum(np.sum(r * r, axis=1) ** 2)))


def bound_report(
    scenario: Scenario,
    lam: float | None = 0.01,
    best_lambda: bool = False,
    disc_radius: float | None = None,
    gh: float | None = None,
) -> dict:
    r"""The JSON report of ``triseek bound`` (its keys: docs/commands.md, *triseek bound*).

    Parameters
    ----------
    scenario : Scenario
        Field, source, formation and gains.
    lam : float or None
        The decay rate :math:`\lambda` of eq. (LMI), 1/s (ignored with ``best_lambda``).
    best_lambda : bool
        Search :math:`\lambda \in (0, 2\min(k_1, k_2, k_0 \min|\mathrm{eig}\,\nabla^2 f(x^*)|))`
        for the smallest bound of eq. (thMain) instead.
    disc_radius : float, optional
        The field constants (Assumption 1) over the disc :math:`\|x - x^*\| \le` this, metres;
        ``None``: over the plane.
    gh : float, optional
        :math:`G_H` given instead of computed (signal units per m^2).

    Returns
    -------
    dict
        ``bound_m`` (``None`` when there is none), ``status`` and ``reason``, the constants,
        :math:`\alpha_1`, :math:`\alpha_2^*`, the certificate's figures and
        ``max_feasible_gh``; every non-finite number as ``None``.
    """
    consts = field_constants(scenario.field, scenario.source, disc_radius)
    g_h = consts.G_H if gh is None else float(gh)
    k0, k1, k2 = scenario.gains.k0, scenario.gains.k1, scenario.gains.k2
    hess_star = scenario.field.hessian(scenario.source)
    alpha1 = 2.0 * g_h * k0
    # alpha2* must be an upper bound: use the certified M_H bound, not the attained estimate
    alpha2 = alpha2_star_bound(scenario, consts.M_H_analytic_upper)
    alpha2_l2 = alpha2_l2_bound(scenario, consts.M_H_analytic_upper)
    constants = {"M_H": consts.M_H, "L_H": consts.L_H, "G_H": g_h, "region": consts.region,
                 "M_H_analytic_upper": consts.M_H_analytic_upper,
                 "G_H_source": "--gh" if gh is not None else "computed"}
    out = {
        "feasible": False,
        "disc_radius_m": disc_radius,
        "lambda": None if best_lambda else lam,
        "constants": constants,
        "alpha1": alpha1,
        "alpha2_star": alpha2,
        "alpha2_l2": alpha2_l2,
        "sigma_min_over_gamma1": None,
        "tau_over_gamma1": None,
        "gamma2_over_gamma1": None,
        "bound_m": None,
        "bound_l2_m": None,
        "certificate": {"lmi_max_eig": None, "p_min_eig": None},
        "max_feasible_gh": None,
        "solver": "CLARABEL",
        "status": None,
        "reason": None,
    }
    eig = np.linalg.eigvalsh(hess_star)
    if not eig[-1] < 0:  # a scenario's source is a strict maximum, unless it is one only to rounding
        out.update(status="not_a_strict_maximum",
                   reason=f"the Hessian at the source is not negative definite (eigenvalues {eig.tolist()}): "
                          "Theorem 1 does not apply")
        return _json_ready(out)
    solver = LmiSolver(hess_star, k0, k1, k2)

    def bound_at(res: LmiResult, lam_: float) -> float:
        return alpha2 * float(np.sqrt(res.gamma1 / (lam_ * res.p_min_eig)))

    if best_lambda:
        lam, res = _best_lambda(solver, alpha1, bound_at)
    else:
        res = solver.solve(alpha1, lam)

    out.update(feasible=res.feasible, status=res.status, certificate={"lmi_max_eig": res.lmi_max_eig,
                                                                      "p_min_eig": res.p_min_eig})
    out["lambda"] = lam
    if res.feasible:
        out.update(
            sigma_min_over_gamma1=res.p_min_eig / res.gamma1,
            tau_over_gamma1=res.tau / res.gamma1,
            gamma2_over_gamma1=res.gamma2 / res.gamma1,
            bound_m=bound_at(res, lam),
            bound_l2_m=bound_at(res, lam) * alpha2_l2 / alpha2,
        )
        return _json_ready(out)
    a1_max = solver.max_feasible_alpha1(lam) if lam is not None else None
    out["max_feasible_gh"] = None if a1_max is None else a1_max / (2.0 * k0)
    out["reason"] = _infeasibility_reason(solver, res, alpha1, lam, a1_max)
    return _json_ready(out)


def _json_ready(out: dict) -> dict:
    """``out`` with every non-finite number replaced by ``None`` (JSON has no NaN or infinity) and
    the reason saying which: extreme scenarios can push a constant or the bound out of float range."""
    nulled = []

    def clean(d: dict, prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                clean(v, f"{prefix}{k}.")
            elif isinstance(v, float) and not np.isfinite(v):
                d[k] = None
                nulled.append(f"{prefix}{k}")

    clean(out, "")
    if nulled:
        note = f"not finite, reported as null: {', '.join(nulled)}"
        out["reason"] = f"{out['reason']}; {note}" if out.get("reason") else note
    return out


def _infeasibility_reason(solver: LmiSolver, res: LmiResult, alpha1: float, lam: float | None, a1_max) -> str:
    if lam is None:
        return "no lambda in (0, 2 min(k1, k2, k0 min|eig H*|)) gives a feasible LMI"
    k_min = min(solver.k1, solver.k2)
    if lam / 2 >= k_min:
        return f"lambda/2 = {lam / 2:.4g} >= min(k1, k2) = {k_min:.4g}: the formation error cannot decay at rate lambda/2"
    if lam / 2 >= solver.scale:
        return (f"lambda/2 = {lam / 2:.4g} >= k0 min|eig H*| = {solver.scale:.4g}: the leader's nominal "
                f"dynamics cannot decay at rate lambda/2")
    if res.status == "certificate_failed":
        return (f"the solver returned a certificate that fails the eigenvalue re-check "
                f"(LMI max eigenvalue {res.lmi_max_eig:.3g}, P min eigenvalue {res.p_min_eig:.3g})")
    if res.status not in ("infeasible", "infeasible_inaccurate"):
        return f"solver status {res.status}: no bound is claimed"
    limit = solver.scale - lam / 2
    msg = (f"alpha1 = 2 G_H k0 = {alpha1:.4g} is too large for the S-procedure: the leader's nominal "
           f"decay margin k0 min|eig H*| - lambda/2 is {limit:.4g}")
    if a1_max is not None:
        msg += f"; the LMI is feasible at this lambda for alpha1 < {a1_max:.4g}, i.e. G_H < {a1_max / (2 * solver.k0):.4g}"
    return msg


def _best_lambda(solver: LmiSolver, alpha1: float, bound_at) -> tuple[float | None, LmiResult]:
    """Search lambda in (0, 2 min(k1, k2, s)) for the smallest bound: log grid, then bounded Brent."""
    lam_max = 2.0 * min(solver.k1, solver.k2, solver.scale)
    cache: dict[float, LmiResult] = {}

    def objective(lam):
        res = cache.setdefault(lam, solver.solve(alpha1, lam))
        return bound_at(res, lam) if res.feasible else np.inf

    grid = lam_max * np.geomspace(1e-4, 0.999, 25)
    values = np.array([objective(l) for l in grid])
    if not np.isfinite(values).any():
        return None, LmiResult(False, "no_feasible_lambda")
    j = int(np.argmin(values))
    lo, hi = grid[max(j - 1, 0)], grid[min(j + 1, len(grid) - 1)]
    optimize.minimize_scalar(objective, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6 * lam_max})
    best = min(cache, key=lambda l: objective(l))
    return float(best), cache[best]


def bound_of(scenario) -> dict:
    """``bound_m``, ``status``, ``reason`` of ``triseek bound`` at its default lambda: what a
    trace caches and a review compares a run with."""
    rep = bound_report(scenario)
    return {"bound_m": rep["bound_m"], "status": rep["status"], "reason": rep["reason"],
            "lambda": rep["lambda"], "max_feasible_gh": rep["max_feasible_gh"]}

