"""Field constants and the LMI, checked against closed forms on both sides of the boundary.

For an isotropic field, f = A exp(-q |x - c|^2), everything is known in closed form:
M_H = 2 A q, G_H = 2 A q (1 + 2 e^{-3/2}); with h = 2 A q the LMI's leader block is scalar and
(for gamma2 -> inf) it is feasible iff 2 k0 h - lambda > 4 k0 G_H, with
sigma_min(P)/gamma1 = 2 k0 h - lambda - 4 k0 G_H at the optimum. These are derived by hand
(Schur complement, then minimising over tau), independently of the SDP.
"""

import dataclasses

import numpy as np
import pytest

from common import theory
from common.bound import _json_ready
from common.field import GaussianField, GaussianTerm
from common.scenario import parse_scenario


@pytest.fixture
def field1(field1_doc):
    return parse_scenario(field1_doc, "paper-field1.toml")


def _iso_constants(s):
    a, q = s.field.terms[0].amplitude, s.field.terms[0].q[0][0]
    h = 2 * a * q
    return h, h * (1 + 2 * np.exp(-1.5))


def test_constants_match_isotropic_closed_forms(field1):
    c = theory.field_constants(field1.field, field1.source)
    h, gh = _iso_constants(field1)
    assert c.M_H == pytest.approx(h, rel=1e-9)
    assert c.G_H == pytest.approx(gh, rel=1e-7)
    assert c.M_H <= c.M_H_analytic_upper * (1 + 1e-12)


def test_lipschitz_constant_bounds_observed_ratios():
    f = GaussianField((
        GaussianTerm(2.0, (0.0, 0.0), ((0.02, 0.005), (0.005, 0.01))),
        GaussianTerm(1.0, (8.0, -3.0), ((0.05, 0.0), (0.0, 0.08))),
    ))
    c = theory.field_constants(f, np.zeros(2))
    rng = np.random.default_rng(0)
    x1 = rng.uniform(-20, 25, (20000, 2))
    x2 = x1 + rng.normal(0, 0.05, x1.shape)
    diff = np.linalg.norm(f.hessian(x1) - f.hessian(x2), ord=2, axis=(-2, -1))
    ratios = diff / np.linalg.norm(x1 - x2, axis=-1)
    assert ratios.max() <= c.L_H * (1 + 1e-6)
    assert ratios.max() >= 0.9 * c.L_H  # and the estimate is not loose
    pairs = np.linalg.norm(f.hessian(x1) - f.hessian(rng.uniform(-20, 25, x1.shape)), ord=2, axis=(-2, -1))
    assert pairs.max() <= c.G_H * (1 + 1e-9)


def test_disc_constants_shrink_with_the_disc(field1):
    small = theory.field_constants(field1.field, field1.source, disc_radius=5.0)
    large = theory.field_constants(field1.field, field1.source, disc_radius=50.0)
    glob = theory.field_constants(field1.field, field1.source)
    assert small.G_H < large.G_H < glob.G_H
    # on the disc, G_H is attained between the centre and the rim: H(rim) - H(c) in closed form
    a, q = 1000.0, 1 / 70000
    s = q * 5.0**2
    expected = 2 * a * q * max(abs(np.exp(-s) * (2 * s - 1) + 1), abs(1 - np.exp(-s)))
    assert small.G_H == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("lam", [0.005, 0.01, 0.02])
def test_lmi_on_both_sides_of_the_isotropic_boundary(field1, lam):
    k = field1.gains
    h, _ = _iso_constants(field1)
    gh_star = (2 * k.k0 * h - lam) / (4 * k.k0)
    solver = theory.LmiSolver(field1.field.hessian(field1.source), k.k0, k.k1, k.k2)
    inside = solver.solve(2 * 0.95 * gh_star * k.k0, lam)
    outside = solver.solve(2 * 1.05 * gh_star * k.k0, lam)
    assert inside.feasible and inside.status in ("optimal", "optimal_inaccurate")
    assert inside.lmi_max_eig < 0 and inside.p_min_eig > 0
    assert not outside.feasible
    expected = (2 * k.k0 * h - lam - 4 * k.k0 * 0.95 * gh_star)
    # the gamma2 cap costs at most a factor 1 + 1/cap; the margin a little more
    assert inside.p_min_eig / inside.gamma1 == pytest.approx(expected / (1 + inside.gamma1 / inside.gamma2), rel=1e-2)
    assert solver.max_feasible_alpha1(lam) / (2 * k.k0) == pytest.approx(gh_star, rel=1e-3)


def test_max_feasible_gh_matches_small_gain_for_an_anisotropic_leader():
    """For symmetric K0 H*, the LMI is feasible iff alpha1 < k0 min|eig H*| - lambda/2."""
    hess = np.array([[-0.03, 0.01], [0.01, -0.05]])
    k0, lam = 0.5, 0.004
    solver = theory.LmiSolver(hess, k0, 0.05, 0.05)
    expected = k0 * np.abs(np.linalg.eigvalsh(hess)).min() - lam / 2
    assert solver.max_feasible_alpha1(lam) == pytest.approx(expected, rel=1e-3)
    assert solver.solve(0.97 * expected, lam).feasible
    assert not solver.solve(1.03 * expected, lam).feasible


def test_the_2_norm_remainder_bounds_the_gradient_estimates_error_on_quadratic_fields():
    """alpha2_l2 / k0 bounds |g - grad f| of eq. (g) on the design triangle for every field with
    |Hessian| <= M_H; on quadratics (the remainder is exact) the worst found is within 20 % of it
    (attained only for orthogonal rows: paper-field1's are 60 degrees apart), and the paper's
    alpha2* is sqrt(2) looser for paper-field1's two equal rows."""
    from common.bound import alpha2_l2_bound, alpha2_star_bound
    from common.law import gradient_estimate_3
    from deploy.catalog import load

    s = load("paper-field1")
    m_h = 0.03
    limit = alpha2_l2_bound(s, m_h) / s.gains.k0
    assert alpha2_star_bound(s, m_h) / s.gains.k0 == pytest.approx(limit * np.sqrt(2), rel=1e-12)
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(4000):
        q = np.linalg.qr(rng.normal(size=(2, 2)))[0]
        hess = q @ np.diag(rng.choice([-1.0, 1.0], 2) * m_h * rng.uniform(0.5, 1.0, 2) ** 0.1) @ q.T
        x0 = rng.normal(size=2) * 10
        f = lambda x: 0.5 * x @ hess @ x  # noqa: E731
        p = [x0, x0 + s.formation[0], x0 + s.formation[1]]
        g = np.array(gradient_estimate_3(*p, *(f(x) for x in p)))
        err = float(np.linalg.norm(g - hess @ x0))
        assert err <= limit * (1 + 1e-9), err
        worst = max(worst, err)
    assert worst > 0.8 * limit, (worst, limit)


def test_bound_report_reproduces_the_closed_form_bound(field1):
    k = field1.gains
    rep = theory.bound_report(field1, lam=0.01, gh=0.01)
    h, _ = _iso_constants(field1)
    r = field1.formation
    alpha2 = 0.5 * k.k0 * h / np.linalg.svd(r, compute_uv=False)[-1] * np.sum(r * r)
    sigma = 2 * k.k0 * h - 0.01 - 4 * k.k0 * 0.01
    sigma /= 1 + 1 / rep["gamma2_over_gamma1"]  # what the gamma2 cap costs
    assert rep["feasible"] and rep["status"] == "optimal"
    assert rep["alpha2_star"] == pytest.approx(alpha2, rel=1e-12)
    assert rep["bound_m"] == pytest.approx(alpha2 / np.sqrt(0.01 * sigma), rel=1e-2)
    assert rep["tau_over_gamma1"] == pytest.approx(sigma / (2 * k.k0 * 0.01), rel=1e-2)
    assert rep["certificate"]["lmi_max_eig"] < 0


def test_global_field1_is_infeasible_with_a_reason(field1):
    rep = theory.bound_report(field1)
    assert rep["feasible"] is False and rep["bound_m"] is None
    assert rep["status"].startswith("infeasible")
    h, _ = _iso_constants(field1)
    assert rep["max_feasible_gh"] == pytest.approx((2 * 0.7 * h - 0.01) / 2.8, rel=1e-3)
    assert "G_H" in rep["reason"]


def test_best_lambda_is_no_worse_than_the_default(field1):
    default = theory.bound_report(field1, lam=0.01, gh=0.01)
    best = theory.bound_report(field1, lam=None, best_lambda=True, gh=0.01)
    assert best["feasible"] and best["bound_m"] <= default["bound_m"]
    # closed form: bound^2 = alpha2^2 / (lam (c0 - lam)), c0 = 2 k0 h - 4 k0 G_H, least at lam = c0/2
    h, _ = _iso_constants(field1)
    c0 = 2 * 0.7 * h - 4 * 0.7 * 0.01
    assert best["bound_m"] == pytest.approx(best["alpha2_star"] / np.sqrt((c0 / 2) ** 2), rel=2e-3)


def test_lambda_beyond_the_formation_rate_is_explained(field1):
    rep = theory.bound_report(field1, lam=0.2, gh=0.001)
    assert not rep["feasible"] and "min(k1, k2)" in rep["reason"]


# -- what bound reports for extreme scenarios ----------------------------------------------------


def _json_strict(rep):
    import json

    return json.loads(json.dumps(rep, allow_nan=False))


def test_the_report_is_plain_json_numbers(field1):
    """alpha2_star was a numpy float64, on which the text output's `value == []` raised."""
    for rep in (theory.bound_report(field1), theory.bound_report(field1, gh=0.01)):
        assert type(rep["alpha2_star"]) is float and _json_strict(rep) == rep


def test_far_outside_the_small_gain_condition_no_sdp_is_solved(field1_doc):
    """A field of amplitude 1e-100: s = k0 |eig H*| ~ 1e-107, so alpha1/s and lambda/s would be
    ~1e105 in the scaled SDP; the necessary condition decides, with a reason, in valid JSON."""
    field1_doc["field"]["terms"][0]["amplitude"] = 1e-100
    s = parse_scenario(field1_doc, "flat.toml")
    solver = theory.LmiSolver(s.field.hessian(s.source), 0.7, 0.05, 0.05)
    assert solver.far_outside(0.0, 0.01) and solver.solve(0.0, 0.01).status == "infeasible"
    for rep in (theory.bound_report(s), theory.bound_report(s, gh=0.0), theory.bound_report(s, lam=1e-300)):
        _json_strict(rep)
        assert not rep["feasible"] and rep["reason"], rep


def test_sampling_in_chunks_finds_the_same_constants(monkeypatch):
    f = GaussianField((
        GaussianTerm(2.0, (0.0, 0.0), ((0.02, 0.005), (0.005, 0.01))),
        GaussianTerm(1.0, (8.0, -3.0), ((0.05, 0.0), (0.0, 0.08))),
    ))
    monkeypatch.setattr("common.field_constants.SAMPLE_CHUNK", 10**9)
    whole = theory.field_constants(f, np.zeros(2))
    monkeypatch.setattr("common.field_constants.SAMPLE_CHUNK", 997)  # not a divisor of the 2 x 121^2 points
    assert theory.field_constants(f, np.zeros(2)) == whole


def test_non_finite_values_become_null_with_the_reason():
    rep = _json_ready({"bound_m": float("inf"), "certificate": {"p_min_eig": float("nan")}, "reason": None})
    assert rep["bound_m"] is None and rep["certificate"]["p_min_eig"] is None
    assert "bound_m" in rep["reason"] and "certificate.p_min_eig" in rep["reason"]


@pytest.fixture(scope="module")
def field1_disc():
    from deploy.catalog import load

    s = load("paper-field1")
    return s, theory.bound_report(s, disc_radius=20.0)


def test_the_delay_bound_at_no_delay_is_theorem_1s(field1_disc):
    """At no delay and no hold: Theorem 1 with the remainders in the 2-norm, which is the paper's
    bound scaled by sqrt(sum |r_i*|^4) / sum |r_i*|^2 (1/sqrt 2 for paper-field1's equal rows)."""
    s, base = field1_disc
    rows = np.sum(s.formation**2, axis=1)
    assert base["bound_l2_m"] == pytest.approx(base["bound_m"] * np.sqrt(np.sum(rows**2)) / np.sum(rows), rel=1e-12)
    assert base["bound_l2_m"] == pytest.approx(base["bound_m"] / np.sqrt(2), rel=1e-12)
    for est in ("latest", "aligned"):
        for comp in ("none", "predict", "throttle"):
            r = theory.delay_bound(s, 0.0, comp, base=base, estimator=est, hold=0.0)
            assert r["bound_m"] == pytest.approx(base["bound_l2_m"], rel=1e-12), (est, comp)
            held = theory.delay_bound(s, 0.0, comp, base=base, estimator=est)  # a run's: each step held dt
            assert held["hold_s"] == s.run.dt and base["bound_l2_m"] < held["bound_m"] < 1.2 * base["bound_l2_m"]


@pytest.mark.parametrize("hold", [0.0, 0.1])
def test_the_delay_bound_grows_with_delay_until_the_triangle_can_degenerate(field1_disc, hold):
    s, base = field1_disc
    for est in ("latest", "aligned"):
        for comp in ("none", "predict"):
            m = theory.delay_margin(s, comp, base=base, estimator=est, hold=hold)
            d_max = m["delay_margin_s"]
            assert 0 < d_max < 10, (est, comp, m)
            ds = np.linspace(0, d_max, 6)
            b = [theory.delay_bound(s, d, comp, base=base, estimator=est, hold=hold)["bound_m"] for d in ds]
            assert all(x is not None for x in b) and np.all(np.diff(b) > 0), (est, comp, b)
            beyond = theory.delay_bound(s, d_max * 1.01 + 1e-3, comp, base=base, estimator=est, hold=hold)
            assert beyond["bound_m"] is None and beyond["reason"], beyond
            # a given settled speed: slower gives a smaller bound, and the fixed point's own speed gives it back
            at = theory.delay_bound(s, d_max / 2, comp, base=base, estimator=est, hold=hold)
            again = theory.delay_bound(s, d_max / 2, comp, base=base, estimator=est, hold=hold,
                                       speed=at["speed_bound_mps"])
            slow = theory.delay_bound(s, d_max / 2, comp, base=base, estimator=est, hold=hold,
                                      speed=at["speed_bound_mps"] / 10)
            assert again["bound_m"] == pytest.approx(at["bound_m"], rel=1e-9) and slow["bound_m"] < at["bound_m"]


def test_no_delay_bound_without_theorem_1s_or_outside_the_derivation(field1_disc):
    s, base = field1_disc
    glob = theory.delay_bound(s, 0.0, "none")  # global constants: the LMI is infeasible for field 1
    assert glob["bound_m"] is None and glob["status"] == "no_theorem1_bound" and "S-procedure" in glob["reason"]
    noisy = theory.delay_bound(dataclasses.replace(s, noise_std=0.1), 0.0, "none", base=base)
    assert noisy["bound_m"] is None and "noise" in noisy["reason"]
    led = theory.delay_bound(dataclasses.replace(s, gradient_mode="leader"), 0.0, "none", base=base)
    assert led["bound_m"] is None and led["status"] == "gradient_mode"
