r"""The paper's guarantee: field constants (Assumption 1), the LMI (eq. LMI), Theorem 1's bound.

Notation follows the paper. The stacked error :math:`\chi = [\delta_1; \delta_2; z]` obeys
eq. (ChiDot) with :math:`A = \mathrm{diag}(-K_1, -K_2, K_0 \nabla^2 f(x^*))`,
:math:`B = [0; 0; I_2]`, :math:`C_1 = [0, 0, I_2]`; Lemma 2 bounds the uncertainties with
:math:`\alpha_1 = 2 G_H k_0` and
:math:`\alpha_2^* \le \tfrac{k_0 M_H}{2} \|R^{*-1}\| (\|r_1^*\|^2 + \|r_2^*\|^2)`; if eq. (LMI)
holds for some :math:`\lambda > 0`, Theorem 1 (eq. thMain) gives

.. math::

    \limsup_{t\to\infty} \|x_0(t) - x^*\| \le \alpha_2^* \sqrt{\frac{\gamma_1}{\lambda\, \sigma_{min}(P)}} .

cvxpy is imported lazily: loading a scenario or running the ideal system does not pay for it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy import optimize

from common.field import GaussianField
from common.scenario import Scenario

#: Margin that makes the LMI's strict inequalities explicit, in the time-scaled problem
#: (:class:`LmiSolver` divides rates by the leader's slowest nominal decay rate, so O(1) units).
LMI_MARGIN = 1e-5
#: Caps on gamma2/gamma1, tried in turn. gamma2 only weighs the exponentially vanishing phi_3
#: and does not enter the bound; its supremum is infinite, so it must be capped to keep the SDP
#: well conditioned (a cap costs at most a factor 1 + 1/cap on sigma_min(P)/gamma1). Clarabel
#: sometimes stops at "almost solved" on this degenerate problem; an equivalent problem with
#: another cap usually solves cleanly, so the next cap is tried before giving up.
GAMMA2_CAPS = (1e2, 1e3, 1e1)
#: How far past the small-gain condition alpha1 + lambda/2 < s an LMI is refused unsolved.
FAR_OUTSIDE = 1e3


# -- field constants ----------------------------------------------------------------------------


@dataclass(frozen=True)
class FieldConstants:
    """Constants of Assumption 1 over a region (``"global"`` or ``"disc(rho=...)"``)."""

    M_H: float
    L_H: float
    G_H: float
    region: str
    M_H_analytic_upper: float


def _sym_norm(m: np.ndarray) -> np.ndarray:
    """Spectral norm of symmetric 2x2 matrices ``(..., 2, 2)``: ``|tr|/2 + sqrt(((a-d)/2)^2 + b^2)``."""
    a, b, d = m[..., 0, 0], m[..., 0, 1], m[..., 1, 1]
    return np.abs(a + d) / 2 + np.hypot((a - d) / 2, b)


def _sample_points(field: GaussianField, source: np.ndarray, disc_radius: float | None) -> np.ndarray:
    """Sample points resolving every term: a grid in each term's own coordinates
    :math:`x = c_k + Q_k^{-1/2} y`, :math:`|y_i| \\le 5.5` (beyond it :math:`e^{-|y|^2}` < 1e-13),
    plus, for a disc, a polar grid of the disc; points outside the region are dropped."""
    y = np.linspace(-5.5, 5.5, 121)
    yy = np.stack(np.meshgrid(y, y), -1).reshape(-1, 2)
    parts = []
    for c, q in zip(field.centers, field._q):
        w, v = np.linalg.eigh(q)
        parts.append(c + yy @ (v / np.sqrt(w)).T)
    if disc_radius is not None:
        r = np.linspace(0, disc_radius, 81)
        th = np.linspace(0, 2 * np.pi, 241)[:-1]
        rr, tt = np.meshgrid(r, th)
        parts.append(source + np.stack([rr * np.cos(tt), rr * np.sin(tt)], -1).reshape(-1, 2))
    pts = np.concatenate(parts)
    if disc_radius is not None:
        pts = pts[np.linalg.norm(pts - source, axis=-1) <= disc_radius]
    return pts


#: Sample points evaluated at once by :func:`_sample_maxima`: about 6 kB each for the 180 directions and
#: 0.4 kB each per term, so some 50 MB for 16 terms.
SAMPLE_CHUNK = 4096


def _sample_maxima(field: GaussianField, pts: np.ndarray, u: np.ndarray) -> dict:
    """Over the points ``pts`` (N, 2) and directions ``u`` (K, 2): the largest Hessian norm and where,
    the largest norm of the Hessian's derivative along a direction and where (direction, point),
    and per direction the extremes of :math:`u^T H u` and where. Evaluated in chunks of
    :data:`SAMPLE_CHUNK` points, so memory does not grow with the number of terms times points."""
    m_h, m_h_at, l_h, l_h_at = -np.inf, 0, -np.inf, (0, 0)
    quad_max, quad_min = np.full(len(u), -np.inf), np.full(len(u), np.inf)
    quad_max_at, quad_min_at = np.zeros(len(u), int), np.zeros(len(u), int)
    for start in range(0, len(pts), SAMPLE_CHUNK):
        chunk = pts[start:start + SAMPLE_CHUNK]
        hess = field.hessian(chunk)
        norms = _sym_norm(hess)
        i = int(np.argmax(norms))
        if norms[i] > m_h:
            m_h, m_h_at = float(norms[i]), start + i
        dn = _sym_norm(np.einsum("kc,nabc->knab", u, field.third_derivative(chunk)))  # (K, n)
        k, i = np.unravel_index(int(np.argmax(dn)), dn.shape)
        if dn[k, i] > l_h:
            l_h, l_h_at = float(dn[k, i]), (int(k), start + int(i))
        quad = np.einsum("ka,nab,kb->kn", u, hess, u)
        hi, lo = quad.argmax(axis=1), quad.argmin(axis=1)
        rows = np.arange(len(u))
        up, down = quad[rows, hi] > quad_max, quad[rows, lo] < quad_min
        quad_max[up], quad_max_at[up] = quad[rows, hi][up], start + hi[up]
        quad_min[down], quad_min_at[down] = quad[rows, lo][down], start + lo[down]
    return {"m_h": m_h, "m_h_at": m_h_at, "l_h": l_h, "l_h_at": l_h_at, "quad_max": quad_max,
            "quad_min": quad_min, "quad_max_at": quad_max_at, "quad_min_at": quad_min_at}


def field_constants(field: GaussianField, source: np.ndarray, disc_radius: float | None = None) -> FieldConstants:
    r"""Estimate :math:`M_H`, :math:`L_H`, :math:`G_H` of Assumption 1 (iii), (v), (vi).

    Over the plane (``disc_radius=None``) or the disc :math:`\|x - x^*\| \le \rho`:

    - :math:`M_H = \sup_x \|\nabla^2 f(x)\|`;
    - :math:`L_H = \sup_x \sup_{|u|=1} \|\sum_j u_j \partial_j \nabla^2 f(x)\|` (the mean value
      theorem makes it the Lipschitz constant of the Hessian on a convex region);
    - :math:`G_H = \sup_{x_1,x_2} \|\nabla^2 f(x_1) - \nabla^2 f(x_2)\|
      = \sup_{|u|=1} (\max_x u^T \nabla^2 f u - \min_x u^T \nabla^2 f u)`, since the difference
      is symmetric and its norm is attained as :math:`|u^T(\cdot)u|` for some unit ``u``.

    How: the analytic derivatives are evaluated on sample points that resolve every Gaussian term
    (see :func:`_sample_points`) and 180 directions; the best sample is then polished by
    Nelder-Mead over points (projected into the disc) and direction. Every value returned is
    *attained* at some point, so each is a lower estimate of the supremum that is exact up to the
    polish's tolerance (tests check it against the closed forms of an isotropic Gaussian); it is not
    a certified upper bound. For :math:`M_H` a certified upper bound,
    :math:`\sum_k 2 A_k \|Q_k\|`, is reported alongside (``M_H_analytic_upper``).
    """
    source = np.asarray(source, float)

    def project(x):
        if disc_radius is None:
            return x
        d = x - source
        n = np.linalg.norm(d)
        return x if n <= disc_radius else source + d * (disc_radius / n)

    pts = _sample_points(field, source, disc_radius)
    theta = np.linspace(0.0, np.pi, 181)[:-1]
    u = np.stack([np.cos(theta), np.sin(theta)], -1)  # (K, 2)
    best = _sample_maxima(field, pts, u)

    # M_H
    i = best["m_h_at"]
    res = optimize.minimize(lambda x: -_sym_norm(field.hessian(project(x))), pts[i], method="Nelder-Mead",
                            options={"xatol": 1e-9, "fatol": 1e-15, "maxiter": 2000})
    m_h = max(best["m_h"], -float(res.fun))

    # L_H: the largest norm of the Hessian's derivative along a direction u
    k, i = best["l_h_at"]

    def neg_lh(p):
        c, s = np.cos(p[2]), np.sin(p[2])
        t = field.third_derivative(project(p[:2]))
        return -float(_sym_norm(c * t[..., 0] + s * t[..., 1]))

    res = optimize.minimize(neg_lh, np.r_[pts[i], theta[k]], method="Nelder-Mead",
                            options={"xatol": 1e-9, "fatol": 1e-15, "maxiter": 4000})
    l_h = max(best["l_h"], -float(res.fun))

    # G_H: the largest spread of u^T H u over the points, for a direction u
    spread = best["quad_max"] - best["quad_min"]
    k = int(np.argmax(spread))
    x_hi, x_lo = pts[best["quad_max_at"][k]], pts[best["quad_min_at"][k]]

    def neg_gh(p):
        return -float(_sym_norm(field.hessian(project(p[:2])) - field.hessian(project(p[2:]))))

    res = optimize.minimize(neg_gh, np.r_[x_hi, x_lo], method="Nelder-Mead",
                            options={"xatol": 1e-9, "fatol": 1e-15, "maxiter": 8000})
    g_h = max(float(spread[k]), -float(res.fun))

    region = "global" if disc_radius is None else f"disc(rho={disc_radius:g} m)"
    return FieldConstants(m_h, l_h, g_h, region, field.hessian_norm_upper_bound())


# -- the LMI ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LmiResult:
    """Outcome of :func:`solve_lmi`, in the paper's (unscaled) units."""

    feasible: bool
    status: str
    P: np.ndarray | None = None
    tau: float | None = None
    gamma1: float | None = None
    gamma2: float | None = None
    lmi_max_eig: float | None = None
    p_min_eig: float | None = None


def system_matrices(hess_star: np.ndarray, k0: float, k1: float, k2: float):
    """``A, B, C1`` of eq. (ChiDot) for :math:`\\nabla^2 f(x^*)` = ``hess_star`` (2x2)."""
    a = np.zeros((6, 6))
    a[0:2, 0:2] = -k1 * np.eye(2)
    a[2:4, 2:4] = -k2 * np.eye(2)
    a[4:6, 4:6] = k0 * np.asarray(hess_star, float)
    b = np.zeros((6, 2))
    b[4:6] = np.eye(2)
    c1 = np.zeros((2, 6))
    c1[:, 4:6] = np.eye(2)
    return a, b, c1


def lmi_matrix(a, b, c1, alpha1, lam, P, tau, gamma1, gamma2) -> np.ndarray:
    """The 12x12 left-hand side of eq. (LMI) for numeric values (numpy)."""
    pb = P @ b
    z = np.zeros((2, 2))
    i2 = np.eye(2)
    top = P @ a + a.T @ P + tau * alpha1**2 * (c1.T @ c1) + lam * P
    return np.block([
        [top, pb, pb, pb],
        [pb.T, -tau * i2, z, z],
        [pb.T, z, -gamma1 * i2, z],
        [pb.T, z, z, -gamma2 * i2],
    ])


class LmiSolver:
    r"""eq. (LMI) for one closed loop (``A`` fixed), re-solvable for many ``alpha1`` and ``lambda``.

    The LMI is homogeneous in :math:`(P, \tau, \gamma_1, \gamma_2)`, so :math:`\gamma_1 = 1` is
    fixed and :math:`t` with :math:`P \succeq t I` is maximised: that minimises
    :math:`\gamma_1 / \sigma_{min}(P)` and so gives the tightest bound of eq. (thMain).
    Strict inequalities become :math:`\preceq -\epsilon I`, :math:`t, \tau, \gamma_2 \ge \epsilon`.
    Rates are divided by :math:`s`, the leader's slowest nominal decay rate
    :math:`k_0 \min|\mathrm{eig}\,\nabla^2 f(x^*)|`: with :math:`\hat A = A/s`,
    :math:`\hat\alpha_1 = \alpha_1/s`, :math:`\hat\lambda = \lambda/s`, a solution
    :math:`(\hat P, \tau, \gamma)` of the scaled LMI gives :math:`(s \hat P, \tau, \gamma)` of the
    original one (a congruence with ``diag(s I_6, I_6)``), and the scaled SDP is well conditioned.
    The problem is built once with cvxpy parameters (DPP), so repeated solves skip most of
    cvxpy's compilation.
    """

    def __init__(self, hess_star: np.ndarray, k0: float, k1: float, k2: float):
        import cvxpy as cp

        self.cp = cp
        eig = np.linalg.eigvalsh(np.asarray(hess_star, float))
        if eig[-1] >= 0:
            raise ValueError(f"the Hessian at the source must be negative definite, eigenvalues {eig.tolist()}")
        self.k0, self.k1, self.k2 = k0, k1, k2
        self.scale = k0 * float(-eig[-1])
        self.a, self.b, self.c1 = system_matrices(hess_star, k0, k1, k2)
        self._a2 = cp.Parameter(nonneg=True)  # (alpha1 / s)^2
        self._lam = cp.Parameter(nonneg=True)  # lambda / s
        self._a_hat = a_hat = self.a / self.scale
        self._problems: dict[float, tuple] = {}
        z, i2 = np.zeros((2, 2)), np.eye(2)

        # Feasibility margin: max mu with LMI <= -mu I, P >= mu I, tau, gamma_i >= mu, under a
        # normalisation that keeps it bounded. Always solvable (mu may be negative), and its sign
        # decides feasibility robustly near the boundary, where the bound problem degenerates.
        Pf = cp.Variable((6, 6), symmetric=True)
        tf, g1f, g2f, mu = cp.Variable(), cp.Variable(), cp.Variable(), cp.Variable()
        pbf = Pf @ self.b
        topf = Pf @ a_hat + a_hat.T @ Pf + (self.c1.T @ self.c1) * (self._a2 * tf) + self._lam * Pf
        lmif = cp.bmat([[topf, pbf, pbf, pbf], [pbf.T, -tf * i2, z, z], [pbf.T, z, -g1f * i2, z],
                        [pbf.T, z, z, -g2f * i2]])
        self._margin_vars = (Pf, tf, g1f, g2f, mu)
        self._margin_problem = cp.Problem(cp.Maximize(mu), [
            (lmif + lmif.T) / 2 << -mu * np.eye(12), Pf >> mu * np.eye(6),
            tf >= mu, g1f >= mu, g2f >= mu, cp.trace(Pf) + tf + g1f + g2f <= 1,
        ])

    def _bound_problem(self, cap: float):
        """The tightest-bound SDP with gamma2 <= cap (gamma1 = 1), built once per cap."""
        if cap not in self._problems:
            cp = self.cp
            P = cp.Variable((6, 6), symmetric=True)
            tau, g2, t = cp.Variable(), cp.Variable(), cp.Variable()
            pb = P @ self.b
            z, i2 = np.zeros((2, 2)), np.eye(2)
            top = P @ self._a_hat + self._a_hat.T @ P + (self.c1.T @ self.c1) * (self._a2 * tau) + self._lam * P
            lmi = cp.bmat([[top, pb, pb, pb], [pb.T, -tau * i2, z, z], [pb.T, z, -i2, z], [pb.T, z, z, -g2 * i2]])
            eps = LMI_MARGIN
            cons = [
                (lmi + lmi.T) / 2 << -eps * np.eye(12),
                P >> t * np.eye(6),
                t >= eps, tau >= eps, g2 >= eps, g2 <= cap,
            ]
            self._problems[cap] = (cp.Problem(cp.Maximize(t), cons), (P, tau, g2))
        return self._problems[cap]

    def _set(self, alpha1: float, lam: float) -> None:
        self._a2.value = (alpha1 / self.scale) ** 2
        self._lam.value = lam / self.scale

    def _run(self, problem) -> str:
        cp = self.cp
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # inaccuracy is reported through the status
                problem.solve(solver=cp.CLARABEL)
        except (cp.error.SolverError, ValueError) as err:  # ValueError: data cvxpy refuses (not finite)
            return f"solver_error: {err}"
        finally:
            stats = problem.solver_stats
            self.last_solver_s = stats.solve_time if stats is not None and stats.solve_time else None
        return problem.status

    def _certify(self, alpha1, lam, p_scaled, tau, gamma1, gamma2):
        p = self.scale * np.array(p_scaled)
        p = (p + p.T) / 2
        m = lmi_matrix(self.a, self.b, self.c1, alpha1, lam, p, tau, gamma1, gamma2)
        lmi_max = float(np.linalg.eigvalsh((m + m.T) / 2)[-1])
        p_min = float(np.linalg.eigvalsh(p)[0])
        return p, lmi_max, p_min, bool(lmi_max < 0 and p_min > 0 and tau > 0 and gamma1 > 0 and gamma2 > 0)

    def solve(self, alpha1: float, lam: float) -> LmiResult:
        """Tightest-bound certificate for ``alpha1`` and ``lambda``, re-checked with numpy.

        ``feasible`` is true only for a certificate whose eigenvalues pass the re-check in the
        paper's units, from solver status ``optimal``, or ``optimal_inaccurate`` when no cap gives
        ``optimal`` (the re-check, not the solver's tolerance, is the proof; Clarabel's last
        digits, and so which of the two it says near a boundary, vary with the CPU's instruction
        set); anything else is reported by status.
        """
        if self.far_outside(alpha1, lam):
            return LmiResult(False, "infeasible")
        self._set(alpha1, lam)
        first = None
        for cap in GAMMA2_CAPS:
            problem, (P, tau, g2) = self._bound_problem(cap)
            status = self._run(problem)
            if status not in (self.cp.OPTIMAL, self.cp.OPTIMAL_INACCURATE) or P.value is None:
                result = LmiResult(False, status)
            else:
                tau_v, g2_v = float(tau.value), float(g2.value)
                p, lmi_max, p_min, ok = self._certify(alpha1, lam, P.value, tau_v, 1.0, g2_v)
                result = LmiResult(ok, status if ok else "certificate_failed", p, tau_v, 1.0, g2_v, lmi_max, p_min)
            if result.feasible and status == self.cp.OPTIMAL:
                return result
            if result.status in ("infeasible", "infeasible_inaccurate"):
                return result  # infeasibility does not depend on the cap
            if first is None or (result.feasible and not first.feasible):
                first = result  # an inaccurate optimum is a valid, maybe looser, bound: kept only if no cap gives better
        return first

    def far_outside(self, alpha1: float, lam: float) -> bool:
        r"""Whether the necessary condition :math:`\alpha_1 + \lambda/2 < s` (small gain:
        :math:`w = \alpha_1 z` is an admissible uncertainty, and it leaves the leader's slowest
        rate :math:`s - \alpha_1`) fails by more than :data:`FAR_OUTSIDE`: then the LMI is
        infeasible without a solve, whose scaled data :math:`\alpha_1/s`, :math:`\lambda/s`
        could overflow (a field of tiny amplitude). Near the boundary the SDP decides (tests check
        it there against closed forms)."""
        return not alpha1 + lam / 2 < FAR_OUTSIDE * self.scale

    def is_feasible(self, alpha1: float, lam: float) -> bool:
        """Whether eq. (LMI) has a strictly feasible point, proven by a numpy-checked certificate."""
        if self.far_outside(alpha1, lam):
            return False
        self._set(alpha1, lam)
        status = self._run(self._margin_problem)
        Pf, tf, g1f, g2f, mu = self._margin_vars
        if status not in (self.cp.OPTIMAL, self.cp.OPTIMAL_INACCURATE) or mu.value is None or mu.value <= 0:
            return False
        return self._certify(alpha1, lam, Pf.value, float(tf.value), float(g1f.value), float(g2f.value))[3]

    def max_feasible_alpha1(self, lam: float, rel_tol: float = 1e-4) -> float | None:
        """Largest alpha1 for which the LMI is feasible at ``lam`` (bisection), or ``None``."""
        # Necessary (small-gain) condition: alpha1 < s - lam/2 for a symmetric leader block.
        hi = self.scale - lam / 2
        if hi <= 0 or min(self.k1, self.k2) <= lam / 2 or not self.is_feasible(0.0, lam):
            return None
        lo = 0.0
        while hi - lo > rel_tol * hi:
            mid = (lo + hi) / 2
            if self.is_feasible(mid, lam):
                lo = mid
            else:
                hi = mid
        return lo


# -- Theorem 1 ----------------------------------------------------------------------------------


def alpha2_star_bound(scenario: Scenario, m_h: float) -> float:
    r""":math:`\frac{k_0 M_H}{2} \|R^{*-1}\| (\|r_1^*\|^2 + \|r_2^*\|^2)` (Lemma 2, eq. constraints1)."""
    r = scenario.formation
    inv_norm = 1.0 / float(np.linalg.svd(r, compute_uv=False)[-1])
    return 0.5 * scenario.gains.k0 * m_h * inv_norm * float(np.sum(r * r))


def bound_report(
    scenario: Scenario,
    lam: float | None = 0.01,
    best_lambda: bool = False,
    disc_radius: float | None = None,
    gh: float | None = None,
) -> dict:
    """The JSON report of ``triseek bound`` (keys documented in README)."""
    consts = field_constants(scenario.field, scenario.source, disc_radius)
    g_h = consts.G_H if gh is None else float(gh)
    k0, k1, k2 = scenario.gains.k0, scenario.gains.k1, scenario.gains.k2
    hess_star = scenario.field.hessian(scenario.source)
    alpha1 = 2.0 * g_h * k0
    # alpha2* must be an upper bound: use the certified M_H bound, not the attained estimate
    alpha2 = alpha2_star_bound(scenario, consts.M_H_analytic_upper)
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
        "sigma_min_over_gamma1": None,
        "tau_over_gamma1": None,
        "gamma2_over_gamma1": None,
        "bound_m": None,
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


# -- Theorem 1 with delayed information (docs/delay-bound.md) ----------------------------------

#: Iterations of the settling fixed point (it converges geometrically where it converges).
DELAY_FIXED_POINT_ITERATIONS = 10_000
#: The fixed point is taken as converged when no quantity moves by more than this, relatively.
DELAY_FIXED_POINT_RTOL = 1e-12
#: Speeds (m/s) beyond which the fixed point is taken to have no solution.
DELAY_FIXED_POINT_MAX_SPEED = 1e6


def delay_bound(scenario: Scenario, delay: float, compensation: str | None = None, *, base: dict | None = None,
                estimator: str | None = None, speed: float | None = None, hold: float | None = None) -> dict:
    r"""Theorem 1's bound when every sample an agent uses is up to ``delay`` s old when it is used.

    The derivation, each assumption named (D1-D6), is docs/delay-bound.md. ``hold`` is how long
    each step's decision is held (the sample-and-hold of a discrete run: the scenario's ``dt`` by
    default; 0 for the continuous law of the paper): information is then up to
    :math:`D = d + h` old at any instant, and the leader's own base point up to ``h`` (``latest``)
    or ``d + h`` (``aligned``). With :math:`\kappa = \sqrt{\gamma_1/(\lambda\,\sigma_{min}(P))}`
    from the paper's LMI (``base``: a :func:`bound_report`, whose region, lambda and G_H are
    used), iterate from zero to the least fixed point:

    - the triangle's rows are at most :math:`\rho = \bar\Delta + \bar v\, d` (``latest``) or
      :math:`\bar\Delta` (``aligned``) off the design rows; :math:`\sigma = \sigma_{min}(R^*) -
      \sqrt 2 \rho > 0` (the non-degeneracy that replaces Lemma 1), :math:`\bar r_i = |r_i^*| + \rho`;
    - the remainder of eq. (g): :math:`\epsilon = \frac{M_H}{2\sigma} \sum_i \bar r_i^2`, its
      Lipschitz constant in the samples :math:`L_b`;
    - :math:`\alpha_2 = k_0 (\epsilon + M_H \bar v d_b)`, :math:`b = \kappa\, \alpha_2`;
    - the followers' aim error :math:`e = \bar v D` (stale leader) or, with ``predict``,
      :math:`\min(2 \bar v d,\ k_0 \bar v d (M_H c_b + L_b c_s)) + \bar v h`; their formation
      error :math:`\bar\Delta = e + \bar v h + \frac{k_0}{k_{min}} (M_H + L_b) \bar v d`;
    - the speeds :math:`\bar v = \max(k_0(M_H(b + \bar v d_b) + \epsilon),
      k_{max}(\bar\Delta + e) + k_0(M_H(b + \bar v D) + \epsilon))`,

    which gives :math:`\limsup \|x_0 - x^*\| \le b` for a run whose settled speeds and formation
    errors are at most the fixed point's (D3). At ``delay = hold = 0`` it is Theorem 1's bound
    exactly. With ``speed``, D3's speed is given (e.g. what a run measured once settled) and only
    the rest is iterated. Where the iteration finds no bound (the triangle can degenerate, the
    speeds grow without limit) or Theorem 1 has none: ``bound_m`` is ``None`` and ``reason`` says why."""
    compensation = compensation or scenario.compensation
    estimator = estimator or scenario.estimator
    hold = scenario.run.dt if hold is None else float(hold)
    if compensation not in ("none", "predict"):
        raise ValueError(f"compensation: expected 'none' or 'predict', got {compensation!r}")
    for name, value in (("delay", delay), ("hold", hold), ("speed", 0.0 if speed is None else speed)):
        if not (value >= 0 and np.isfinite(value)):
            raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
    base = base if base is not None else bound_report(scenario)
    out = {"delay_s": float(delay), "hold_s": hold, "compensation": compensation, "estimator": estimator,
           "theorem1_bound_m": base["bound_m"], "region": base["constants"]["region"], "lambda": base["lambda"],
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
    out.update(kappa=kappa, sigma_min_R_star=sigma_star)
    v, delta, b = (0.0 if speed is None else float(speed)), 0.0, 0.0
    for n in range(1, DELAY_FIXED_POINT_ITERATIONS + 1):
        rho = delta + (v * d if latest else 0.0)
        sigma = sigma_star - float(np.sqrt(2.0)) * rho
        if not sigma > 0:
            out.update(status="degenerate", iterations=n,
                       reason=f"the derivation gives no bound here: the sample triangle's rows can be {rho:.3g} m "
                              f"off the design formation's, and sigma_min(R*) = {sigma_star:.3g} m (Lemma 1 is lost)")
            return out
        r_bar = r_star + rho
        w = 0.5 * m_h * float(np.sum(r_bar**2))
        eps = w / sigma
        l_b = (float(np.sum(2 * m_h * r_bar + (5 / 6) * l_h * r_bar**2)) / sigma
               + 2 * float(np.sqrt(2.0)) * w / sigma**2)
        alpha2 = k0 * (eps + m_h * v * d_b)
        b_new = kappa * alpha2
        if compensation == "none":
            e_aim = v * (d + h)
        else:
            e_aim = min(2 * v * d, k0 * v * d * (m_h * c_b + l_b * c_s)) + v * h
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
    rho = delta + (v * d if latest else 0.0)
    r_bar = r_star + rho
    reach = b + float(r_bar.max()) + v * (d + h)  # how far from x* the samples it uses can be (D1)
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
    return out


def delay_margin(scenario: Scenario, compensation: str | None = None, *, base: dict | None = None,
                 estimator: str | None = None, hold: float | None = None, hi: float = 3600.0,
                 tol: float = 1e-4) -> dict:
    """The largest delay (s, to ``tol``) with a finite :func:`delay_bound`, by bisection (the
    bound's finiteness is monotone in the delay: every term grows with it), and the bound there;
    ``delay_margin_s`` is ``None`` when there is none even at no delay. Near the margin the
    iteration converges slowly, and one that hits its cap counts as no bound: the margin found
    errs low, never high."""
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
