r"""Theorem 1's bound when the information an agent uses is up to ``delay`` s old (docs/delay-bound.md).

:func:`delay_bound` iterates the derivation's settling fixed point from Theorem 1's LMI
certificate (:func:`common.bound.bound_report`); :func:`delay_margin` finds the largest delay
with a finite bound.
"""

from __future__ import annotations

import numpy as np

from common.bound import bound_report
from common.law import THROTTLE_FREE_STEPS, throttle_budget
from common.scenario import COMPENSATIONS, Scenario

#: Iterations of the settling fixed point (it converges geometrically where it converges).
DELAY_FIXED_POINT_ITERATIONS = 10_000
#: The fixed point is taken as converged when no quantity moves by more than this, relatively.
DELAY_FIXED_POINT_RTOL = 1e-12
#: Speeds (m/s) beyond which the fixed point is taken to have no solution.
DELAY_FIXED_POINT_MAX_SPEED = 1e6
#: The ball of the throttle's time bound: within (1 + this) times the bound of x*.
TIME_TO_BALL_MARGIN = 0.1


def delay_bound(scenario: Scenario, delay: float, compensation: str | None = None, *, base: dict | None = None,
                estimator: str | None = None, speed: float | None = None, hold: float | None = None) -> dict:
    r"""Theorem 1's bound when every sample an agent uses is up to ``delay`` s old when it is used.

    The derivation, each assumption named (D1-D6), is docs/delay-bound.md. With a hold ``h``
    information is up to :math:`D = d + h` old at any instant, and the leader's own base point
    up to ``h`` (``latest``) or ``d + h`` (``aligned``). With
    :math:`\kappa = \sqrt{\gamma_1/(\lambda\,\sigma_{min}(P))}` from the paper's LMI
    (``base``), iterate from zero to the least fixed point:

    - the triangle's rows are at most :math:`\rho = \bar\Delta + \bar v\, d` (``latest``) or
      :math:`\bar\Delta` (``aligned``) off the design rows; :math:`\sigma = \sigma_{min}(R^*) -
      \sqrt 2 \rho > 0` (the non-degeneracy that replaces Lemma 1), :math:`\bar r_i = |r_i^*| + \rho`;
    - the remainder of eq. (g): :math:`\epsilon = \frac{M_H}{2\sigma} \sqrt{\sum_i \bar r_i^4}` (the two
      remainders in the 2-norm; the paper's Lemma 2 sums them), its
      Lipschitz constant in the samples :math:`L_b`;
    - :math:`\alpha_2 = k_0 (\epsilon + M_H \bar v d_b)`, :math:`b = \kappa\, \alpha_2`;
    - the followers' aim error :math:`e = \bar v D` (stale leader) or, with ``predict``,
      :math:`\min(2 \bar v d,\ k_0 \bar v d (M_H c_b + L_b c_s)) + \bar v h`; their formation
      error :math:`\bar\Delta = e + \bar v h + \frac{k_0}{k_{min}} (M_H + L_b) \bar v d`;
    - the speeds :math:`\bar v = \max(k_0(M_H(b + \bar v d_b) + \epsilon),
      k_{max}(\bar\Delta + e) + k_0(M_H(b + \bar v D) + \epsilon))`;
    - with ``throttle`` (docs/delay-bound.md, steps T1-T5) instead: the leader moves at most
      :math:`X = \min(\bar v_0 D, \max(B, \bar v_0 E))` from any leader state in use (its
      budget B, E its free steps), :math:`\rho = \bar\Delta + X` (``latest``),
      :math:`\bar\Delta = X + \min(\bar v_0 D, \bar v_0 E)` (a follower tracks its aim exactly,
      its prediction reaches E ahead), :math:`d_b`'s displacement :math:`\bar v_0 h` or X, and only
      the leader's speed :math:`\bar v_0 = k_0(M_H(b + X_b) + \epsilon)` enters; the result also
      bounds the time to the ball of :math:`(1 + 0.1) b` (:func:`throttle_time_to_ball`),

    which gives :math:`\limsup \|x_0 - x^*\| \le b` for a run whose settled speeds and formation
    errors are at most the fixed point's (D3). At ``delay = hold = 0`` it is Theorem 1's bound
    exactly. Where the iteration finds no bound (the triangle can degenerate, the speeds grow
    without limit) or Theorem 1 has none: ``bound_m`` is ``None`` and ``reason`` says why.

    Parameters
    ----------
    scenario : Scenario
        Field, formation, gains, ``dt`` and the ``[network]`` policy.
    delay : float
        :math:`d`, the largest age (simulated s) of a sample when it is used (D2).
    compensation : str, optional
        ``"none"`` (followers aim at the stale leader), ``"predict"`` or ``"throttle"``; default:
        the scenario's.
    base : dict, optional
        Theorem 1's :func:`~common.bound.bound_report` (its region, lambda and G_H are used);
        default: computed for ``scenario`` over the plane.
    estimator : str, optional
        ``"latest"`` or ``"aligned"``; default: the scenario's.
    speed : float, optional
        D3's speed bound given (m/s: e.g. what a run was seen to move at once settled); only
        the rest is iterated. Default: iterated too.
    hold : float, optional
        :math:`h`, how long each step's decision is held (simulated s; the sample-and-hold of a
        discrete run): default the scenario's ``dt``; 0 for the continuous law of the paper.

    Returns
    -------
    dict
        ``bound_m`` (m, or ``None``), ``status``, ``reason``, the fixed point's speed (with
        ``throttle``: the leader's) and formation-error bounds, :math:`\kappa`, :math:`\alpha_2`,
        ``iterations`` and the inputs; with ``throttle`` and a disc, :func:`throttle_time_to_ball`'s keys.
    """
    compensation = compensation or scenario.compensation
    estimator = estimator or scenario.estimator
    hold = scenario.run.dt if hold is None else float(hold)
    if compensation not in COMPENSATIONS:
        raise ValueError(f"compensation: expected one of {', '.join(map(repr, COMPENSATIONS))}, got {compensation!r}")
    for name, value in (("delay", delay), ("hold", hold), ("speed", 0.0 if speed is None else speed)):
        if not (value >= 0 and np.isfinite(value)):
            raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
    base = base if base is not None else bound_report(scenario)
    out = {"delay_s": float(delay), "hold_s": hold, "compensation": compensation, "estimator": estimator,
           "theorem1_bound_m": base["bound_m"], "theorem1_l2_bound_m": base["bound_l2_m"],
           "region": base["constants"]["region"], "lambda": base["lambda"],
           "bound_m": None, "kappa": None, "alpha2": None, "speed_bound_mps": None, "formation_error_bound_m": None,
           "sigma_min_R": None, "sigma_min_R_star": None, "min_sine": None, "samples_within_m": None,
           "conditional_on_speed_mps": speed, "iterations": 0, "status": None, "reason": None}
    if base["bound_m"] is None:
        out.update(status="no_theorem1_bound", reason=f"Theorem 1 gives no bound here: {base['reason']}")
        return out
    if scenario.noise_std:
        out.update(status="noise", reason="measurement noise is not in the derivation (D6): no bound is claimed")
        return out
    if scenario.gradient_mode != "local":
        out.update(status="gradient_mode", reason=f'[network] gradient = "{scenario.gradient_mode}": the derivation '
                                                   'is for every agent forming its own g ("local")')
        return out
    consts = base["constants"]
    m_h, l_h = consts["M_H_analytic_upper"], consts["L_H"]
    k0, k1, k2 = scenario.gains.k0, scenario.gains.k1, scenario.gains.k2
    k_min, k_max = min(k1, k2), max(k1, k2)
    r_star = np.linalg.norm(scenario.formation, axis=1)
    sigma_star = float(np.linalg.svd(scenario.formation, compute_uv=False)[-1])
    kappa = base["bound_m"] / base["alpha2_star"]
    d, h = float(delay), hold
    latest = estimator == "latest"
    d_b = h if latest else d + h  # how old the leader's base point can be
    c_b, c_s = 3 * d + h + (0.0 if latest else d), 4 * d + h  # predictor: base and sample movement per v
    throttle = compensation == "throttle"
    budget, free = throttle_budget(scenario.formation), THROTTLE_FREE_STEPS * scenario.run.dt

    def travel(v, span):  # how far the leader gets in ``span`` s from a state an agent uses (D2; throttle: T1)
        return min(v * span, max(budget, v * free)) if throttle else v * span

    out.update(kappa=kappa, sigma_min_R_star=sigma_star)
    v, delta, b = (0.0 if speed is None else float(speed)), 0.0, 0.0
    for n in range(1, DELAY_FIXED_POINT_ITERATIONS + 1):
        x_use = travel(v, d + h)
        rho = delta + (travel(v, d) if latest else 0.0)
        sigma = sigma_star - float(np.sqrt(2.0)) * rho
        if not sigma > 0:
            out.update(status="degenerate", iterations=n,
                       reason=f"the derivation gives no bound here: the sample triangle's rows can be {rho:.3g} m "
                              f"off the design formation's, and sigma_min(R*) = {sigma_star:.3g} m (Lemma 1 is lost)")
            return out
        r_bar = r_star + rho
        w = 0.5 * m_h * float(np.sqrt(np.sum(r_bar**4)))  # |the remainders|: each <= M_H r_i^2 / 2 (step 3)
        eps = w / sigma
        l_b = (float(np.sum(2 * m_h * r_bar + (5 / 6) * l_h * r_bar**2)) / sigma
               + 2 * float(np.sqrt(2.0)) * w / sigma**2)
        x_b = (v * h if latest else x_use) if throttle else v * d_b  # the leader's base point's displacement
        alpha2 = k0 * (eps + (m_h * x_b if throttle else m_h * v * d_b))
        b_new = kappa * alpha2
        if throttle:  # T3: tracked exactly, a follower is off by its aim's error only
            delta_new = x_use + min(v * (d + h), v * free)
            v_lead = k0 * (m_h * (b_new + x_b) + eps)
            v_new = v if speed is not None else v_lead
        else:
            e_aim = v * (d + h) if compensation == "none" else (
                min(2 * v * d, k0 * v * d * (m_h * c_b + l_b * c_s)) + v * h)
            delta_new = e_aim + v * h + (k0 / k_min) * (m_h + l_b) * v * d
            v_new = v if speed is not None else max(k0 * (m_h * (b_new + v * d_b) + eps),
                                                    k_max * (delta_new + e_aim) + k0 * (m_h * (b_new + v * (d + h)) + eps))
        if not v_new < DELAY_FIXED_POINT_MAX_SPEED:
            out.update(status="no_fixed_point", iterations=n,
                       reason="the derivation gives no bound here: its speeds grow without limit")
            return out
        moved = max(abs(v_new - v), abs(delta_new - delta), abs(b_new - b))
        v, delta, b = v_new, delta_new, b_new
        if moved <= DELAY_FIXED_POINT_RTOL * max(v, delta, b, 1e-300):
            break
    else:
        out.update(status="no_fixed_point", iterations=n,
                   reason=f"the derivation gives no bound here: no fixed point within {n} iterations")
        return out
    x_use = travel(v, d + h)
    rho = delta + (travel(v, d) if latest else 0.0)
    r_bar = r_star + rho
    reach = b + float(r_bar.max()) + (x_use if throttle else v * (d + h))  # how far from x* the samples can be (D1)
    out.update(bound_m=b, alpha2=alpha2, speed_bound_mps=v, formation_error_bound_m=delta,
               sigma_min_R=sigma_star - float(np.sqrt(2.0)) * rho, samples_within_m=reach, iterations=n,
               min_sine=float((sigma_star - float(np.sqrt(2.0)) * rho) ** 2 / (r_bar[0] * r_bar[1])),
               status="optimal")
    radius = base.get("disc_radius_m")
    if radius is not None and reach > radius:
        out.update(bound_m=None, status="region",
                   reason=f"the samples can be {reach:.3g} m from the source, beyond the disc of radius {radius:g} m "
                          "the field constants hold on (D1)")
        return out
    if scenario.min_sine > out["min_sine"]:
        out.update(bound_m=None, status="gate",
                   reason=f"[network] min_sine = {scenario.min_sine:g} may refuse g from a triangle the derivation "
                          f"allows (|sin θ12| >= {out['min_sine']:.3g}): a held leader is not in the derivation")
    elif throttle and radius is not None:
        out.update(throttle_time_to_ball(b, base["lambda"], radius - float(r_bar.max()) - x_use,
                                         k0 * (m_h * x_b + eps), k0 * m_h, budget, 2 * d + h, h, free))
    return out


def throttle_time_to_ball(bound: float, lam: float, start: float, v_offset: float, v_slope: float, budget: float,
                          lag: float, hold: float, free: float) -> dict:
    r"""How long a throttled leader may take to come from ``start`` m to within (1 + 0.1) ``bound`` m of x*.

    Step T5 of docs/delay-bound.md. With :math:`V = z^T P_{zz} z` of the LMI and
    :math:`V_\infty = \sigma_{min}(P)\, b^2`, the capped leader moves along :math:`k_0 g` scaled by
    :math:`s \in [0, 1]`, so :math:`\dot V \le -s \lambda (V - V_\infty)`: per second at
    :math:`s = 1`, per metre of path :math:`\lambda (V - V_\infty) / v_{max}`. A capped step is
    preceded, within the anchor's lag W, by a path of at least B; so in every two blocks of
    :math:`N = \lceil W/h \rceil + 1` steps, :math:`\ln(V - V_\infty)` drops by
    :math:`q = \lambda \min(N h, B / v_{max})`,
    and where :math:`W <` the free span no step is capped. From the largest level set of V inside
    :math:`|z| \le` ``start`` to :math:`V \le (1.1)^2 V_\infty`, :math:`\ln` drops by
    :math:`L = \ln((start^2/b^2 - 1)/(1.1^2 - 1))`.

    Parameters
    ----------
    bound, lam : float
        b (m) and the LMI's :math:`\lambda` (1/s).
    start : float
        The start set's radius (m): samples stay in the disc of the field constants from there (D1).
    v_offset, v_slope : float
        :math:`v_{max} = v_{offset} + v_{slope}\, |z|`: the uncapped leader speed (m/s) at distance |z|.
    budget, lag, hold, free : float
        B (m), the anchor's lag :math:`W = 2 d + h`, h and the free span :math:`E` (s).

    Returns
    -------
    dict
        ``time_to_ball_s`` (``None`` when the start is inside the ball's radius already: 0 is
        given), ``time_to_ball_uncapped_s`` (the same bound without the cap), ``ball_m``,
        ``start_within_m``, ``speed_max_mps``.
    """
    ball = (1 + TIME_TO_BALL_MARGIN) * bound
    out = {"ball_m": ball, "start_within_m": start, "speed_max_mps": v_offset + v_slope * max(start, 0.0)}
    if not start > ball:
        return {**out, "time_to_ball_s": 0.0, "time_to_ball_uncapped_s": 0.0}
    drop = float(np.log((start**2 / bound**2 - 1) / ((1 + TIME_TO_BALL_MARGIN) ** 2 - 1)))
    uncapped = drop / lam
    if lag < free:  # no leader position is ever protected: the cap never acts
        return {**out, "time_to_ball_s": uncapped, "time_to_ball_uncapped_s": uncapped}
    window = (float(np.ceil(lag / hold - 1e-9)) + 1) * hold if hold > 0 else lag  # whole steps, >= W + h
    q = lam * min(window, budget / out["speed_max_mps"])
    return {**out, "time_to_ball_s": 2 * window * float(np.ceil(drop / q)), "time_to_ball_uncapped_s": uncapped}


def delay_margin(scenario: Scenario, compensation: str | None = None, *, base: dict | None = None,
                 estimator: str | None = None, hold: float | None = None, hi: float = 3600.0,
                 tol: float = 1e-4) -> dict:
    """The largest delay with a finite :func:`delay_bound`, by bisection, and the bound there.

    The bound's finiteness is monotone in the delay (every term grows with it; with ``throttle``
    every term stops growing once the budget bounds the leader's displacement, so where there is
    a bound at all the search's end is returned). Near the margin the iteration converges slowly,
    and one that hits its cap counts as no bound: the margin found errs low, never high.

    Parameters
    ----------
    scenario : Scenario
        As for :func:`delay_bound`.
    compensation, base, estimator, hold
        As for :func:`delay_bound`.
    hi : float
        The end of the search, simulated seconds of delay.
    tol : float
        The bisection's tolerance, simulated seconds.

    Returns
    -------
    dict
        ``delay_margin_s`` (``None`` when there is no bound even at no delay; ``hi`` when the
        bound is finite up to it), ``reason`` and ``at_margin``, the :func:`delay_bound` there.
    """
    base = base if base is not None else bound_report(scenario)

    def at(d):
        return delay_bound(scenario, d, compensation, base=base, estimator=estimator, hold=hold)

    at0 = at(0.0)
    if at0["bound_m"] is None:
        return {"delay_margin_s": None, "reason": at0["reason"], "at_margin": at0}
    if at(hi)["bound_m"] is not None:
        return {"delay_margin_s": hi, "reason": f"finite at least up to {hi:g} s (the search's end)", "at_margin": at(hi)}
    lo = 0.0
    while hi - lo > tol:
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if at(mid)["bound_m"] is not None else (lo, mid)
    return {"delay_margin_s": lo, "reason": None, "at_margin": at(lo)}
