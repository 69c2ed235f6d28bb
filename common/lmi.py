r"""The paper's LMI (eq. LMI) for one closed loop, solved with cvxpy + Clarabel and re-checked with numpy.

The stacked error :math:`\chi = [\delta_1; \delta_2; z]` obeys eq. (ChiDot) with
:math:`A = \mathrm{diag}(-K_1, -K_2, K_0 \nabla^2 f(x^*))`, :math:`B = [0; 0; I_2]`,
:math:`C_1 = [0, 0, I_2]`; :class:`LmiSolver` finds the certificate
:math:`(P, \tau, \gamma_1, \gamma_2)` that gives Theorem 1's tightest bound (:mod:`common.bound`).

cvxpy is imported lazily: loading a scenario or running the ideal system does not pay for it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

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
    r"""The 12x12 left-hand side of eq. (LMI) for numeric values (numpy).

    Parameters
    ----------
    a, b, c1 : array ``(6, 6)``, ``(6, 2)``, ``(2, 6)``
        :math:`A, B, C_1` of eq. (ChiDot) (:func:`system_matrices`).
    alpha1 : float
        :math:`\alpha_1 = 2 G_H k_0` of Lemma 2, 1/s.
    lam : float
        The decay rate :math:`\lambda > 0`, 1/s.
    P : array ``(6, 6)``
        The symmetric certificate :math:`P`.
    tau, gamma1, gamma2 : float
        The S-procedure multiplier :math:`\tau` and the weights :math:`\gamma_1, \gamma_2`.

    Returns
    -------
    array ``(12, 12)``
        Negative definite exactly when the certificate proves eq. (LMI).
    """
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

