r"""The constants of Assumption 1 of the paper over a region: :math:`M_H`, :math:`L_H`, :math:`G_H`.

:func:`field_constants` estimates them for a :class:`~common.field.GaussianField` over the plane or
over a disc around the source; :mod:`common.bound` turns them into Theorem 1's bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize

from common.field import GaussianField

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
