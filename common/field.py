r"""Signal fields: sums of anisotropic Gaussians, with analytic derivatives.

The field of a scenario is

.. math::

    f(x) = \sum_k A_k \exp\!\big(-(x - c_k)^T Q_k (x - c_k)\big),

with amplitudes :math:`A_k > 0`, centres :math:`c_k \in \mathbb{R}^2` and symmetric positive
definite :math:`Q_k`. Both fields of the paper have this form: eq. (fieldCirc) is one term,
eq. (field2) three. Every function is vectorised over leading axes: positions are ``(..., 2)``
arrays in metres, values ``(...)``, gradients ``(..., 2)``, Hessians ``(..., 2, 2)`` and third
derivatives ``(..., 2, 2, 2)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GaussianTerm:
    """One term :math:`A \\exp(-(x-c)^T Q (x-c))`.

    Attributes
    ----------
    amplitude : float
        :math:`A > 0`, signal units.
    center : tuple of 2 floats
        :math:`c`, metres.
    q : tuple of 2 tuples of 2 floats
        :math:`Q`, symmetric positive definite, 1/m^2.
    """

    amplitude: float
    center: tuple[float, float]
    q: tuple[tuple[float, float], tuple[float, float]]


@dataclass(frozen=True)
class GaussianField:
    """A sum of Gaussian terms with analytic value, gradient, Hessian and third derivative."""

    terms: tuple[GaussianTerm, ...]

    def __post_init__(self) -> None:
        if not self.terms:
            raise ValueError("a field needs at least one term")
        # Packed arrays for vectorised evaluation; object.__setattr__ because frozen.
        object.__setattr__(self, "_amp", np.array([t.amplitude for t in self.terms], float))
        object.__setattr__(self, "_ctr", np.array([t.center for t in self.terms], float))
        object.__setattr__(self, "_q", np.array([t.q for t in self.terms], float))
        packed = tuple(
            (float(t.amplitude), tuple(map(float, t.center)), (t.q[0][0], 2.0 * t.q[0][1], t.q[1][1]))
            for t in self.terms
        )
        object.__setattr__(self, "_packed", packed)

    # -- helpers ---------------------------------------------------------------------------
    def _parts(self, x: np.ndarray):
        """Per-term ``A e^{-s}`` of shape ``(..., K)`` and ``w = Q (x - c)`` of ``(..., K, 2)``."""
        x = _as_points(x)
        d = x[..., None, :] - self._ctr  # (..., K, 2)
        w = np.einsum("kab,...kb->...ka", self._q, d)
        s = np.einsum("...ka,...ka->...k", d, w)
        return self._amp * np.exp(-s), w

    # -- public ----------------------------------------------------------------------------
    def value(self, x: np.ndarray) -> np.ndarray:
        """:math:`f(x)`, shape ``x.shape[:-1]``.

        Written out per component rather than with ``einsum``: this is the hot path of the
        batch simulator and of every agent step, where elementwise in-place ufuncs are faster
        (docs/benchmarks.md, *Core*).
        """
        x = _as_points(x)
        single = x.ndim == 1
        if single:  # the in-place ufuncs below need arrays, not numpy scalars
            x = x[None, :]
        px, py = x[..., 0], x[..., 1]
        total = None
        for amp, (cx, cy), (qxx, qxy2, qyy) in self._packed:
            # exponent -(d^T Q d), built in place in dx to save temporaries
            dx, dy = px - cx, py - cy
            if qxy2:
                cross = dx * dy
                cross *= -qxy2
            np.multiply(dx, dx, out=dx)
            dx *= -qxx
            np.multiply(dy, dy, out=dy)
            dy *= -qyy
            dx += dy
            if qxy2:
                dx += cross
            np.exp(dx, out=dx)
            dx *= amp
            if total is None:
                total = dx
            else:
                total += dx
        return total[0] if single else total

    def value_at(self, x: float, y: float) -> float:
        """:math:`f` at one point, bit for bit :meth:`value`'s: the same operations in the same
        order on Python floats (IEEE-754 double, as numpy's), and numpy's ``exp`` (``math.exp``
        differs in the last bit for some arguments). The field service's hot path: one query,
        one point, where :meth:`value`'s array machinery would be most of the cost
        (docs/benchmarks.md)."""
        total = 0.0
        for n, (amp, (cx, cy), (qxx, qxy2, qyy)) in enumerate(self._packed):
            dx, dy = x - cx, y - cy
            s = dx * dx * -qxx + dy * dy * -qyy
            if qxy2:
                s += dx * dy * -qxy2
            e = float(np.exp(s)) * amp
            total = e if n == 0 else total + e
        return total

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """:math:`\\nabla f(x) = -2 \\sum_k A_k e_k Q_k (x - c_k)`, shape ``(..., 2)``."""
        ae, w = self._parts(x)
        return -2.0 * np.einsum("...k,...ka->...a", ae, w)

    def hessian(self, x: np.ndarray) -> np.ndarray:
        """:math:`\\nabla^2 f(x) = \\sum_k A_k e_k (4 w_k w_k^T - 2 Q_k)`, ``w_k = Q_k(x - c_k)``.

        Shape ``(..., 2, 2)``, symmetric.
        """
        ae, w = self._parts(x)
        outer = 4.0 * w[..., :, None] * w[..., None, :] - 2.0 * self._q
        return np.einsum("...k,...kab->...ab", ae, outer)

    def third_derivative(self, x: np.ndarray) -> np.ndarray:
        """:math:`\\partial_{abc} f = \\sum_k A_k e_k [-8 w_a w_b w_c + 4 (Q_{ab} w_c + Q_{ac} w_b + Q_{bc} w_a)]`.

        Shape ``(..., 2, 2, 2)``, fully symmetric. Used for the Lipschitz constant ``L_H``.
        """
        ae, w = self._parts(x)
        q = self._q
        www = w[..., :, None, None] * w[..., None, :, None] * w[..., None, None, :]
        qw = (
            q[:, :, :, None] * w[..., :, None, None, :]
            + q[:, :, None, :] * w[..., :, None, :, None]
            + q[:, None, :, :] * w[..., :, :, None, None]
        )
        return np.einsum("...k,...kabc->...abc", ae, -8.0 * www + 4.0 * qw)

    @property
    def centers(self) -> np.ndarray:
        """Term centres, ``(K, 2)`` metres."""
        return self._ctr.copy()

    @property
    def amplitudes(self) -> np.ndarray:
        """Term amplitudes, ``(K,)``."""
        return self._amp.copy()

    def length_scale(self) -> float:
        """Widest Gaussian half-width :math:`\\max_k \\lambda_{min}(Q_k)^{-1/2}` in metres."""
        return float(max(1.0 / np.sqrt(np.linalg.eigvalsh(q)[0]) for q in self._q))

    def hessian_norm_upper_bound(self) -> float:
        """Analytic upper bound :math:`\\sum_k 2 A_k \\|Q_k\\|` on :math:`\\sup_x \\|\\nabla^2 f(x)\\|`.

        With :math:`y = Q^{1/2}(x-c)` and :math:`s = |y|^2` one term's Hessian is
        :math:`2 A e^{-s} Q^{1/2} (2 y y^T - I) Q^{1/2}`, whose norm is at most
        :math:`2 A \\|Q\\| e^{-s} \\max(1, |2s - 1|) \\le 2 A \\|Q\\|`; the triangle inequality sums
        the terms. Tight for a single isotropic term (attained at its centre).
        """
        return float(sum(2.0 * a * np.linalg.eigvalsh(q)[-1] for a, q in zip(self._amp, self._q)))


def _as_points(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim == 0 or x.shape[-1] != 2:
        raise ValueError(f"positions must have shape (..., 2), got {x.shape}")
    return x
