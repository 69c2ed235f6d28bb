r"""The paper's control law: gradient estimate (eq. g) and velocities (eq. vi).

Pure functions, vectorised over leading axes. Positions are ``(..., 3, 2)`` arrays in metres
(rows: agent 0 = leader, agents 1 and 2), measurements ``(..., 3)`` in signal units.
No clock, no I/O, no randomness: the ideal simulator, the in-process world and the agent
processes all call these same functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: ``|sin(theta_12)|`` below which ``R`` is treated as singular (agents 0, 1, 2 collinear).
SINGULAR_SINE = 1e-9


class SingularFormationError(ValueError):
    """``R(t)`` of eq. (g) is (near-)singular: the three agents are (nearly) collinear."""


@dataclass(frozen=True)
class Gains:
    """Positive scalar gains :math:`K_i = k_i I_2` of eq. (vi), in 1/s (``k0`` also per signal unit)."""

    k0: float
    k1: float
    k2: float


def relative_positions(positions: np.ndarray) -> np.ndarray:
    """:math:`r_i = x_i - x_0` (eq. ri), shape ``(..., 2, 2)``: rows ``r_1``, ``r_2``, i.e. ``R`` of eq. (g)."""
    positions = _check_positions(positions)
    return positions[..., 1:, :] - positions[..., :1, :]


def gradient_estimate(positions: np.ndarray, measurements: np.ndarray) -> np.ndarray:
    r"""Gradient estimate of eq. (g).

    .. math::

        g = R^{-1} \begin{bmatrix} f_1 - f_0 \\ f_2 - f_0 \end{bmatrix},
        \qquad R = \begin{bmatrix} r_1^T \\ r_2^T \end{bmatrix}

    Parameters
    ----------
    positions : array ``(..., 3, 2)``
        :math:`x_0, x_1, x_2`, metres.
    measurements : array ``(..., 3)``
        :math:`f_0, f_1, f_2` taken at those positions.

    Returns
    -------
    g : array ``(..., 2)``
        Estimate of :math:`\nabla f(x_0)`, signal units per metre. Exact when ``f`` is affine.

    Raises
    ------
    SingularFormationError
        If :math:`|\sin\theta_{12}| < 10^{-9}` for any leading index (collinear agents).
    """
    positions = _check_positions(positions)
    measurements = np.asarray(measurements, dtype=float)
    if measurements.shape != positions.shape[:-1]:
        raise ValueError(
            f"measurements must have shape {positions.shape[:-1]} to match positions, "
            f"got {measurements.shape}"
        )
    r1x = positions[..., 1, 0] - positions[..., 0, 0]
    r1y = positions[..., 1, 1] - positions[..., 0, 1]
    r2x = positions[..., 2, 0] - positions[..., 0, 0]
    r2y = positions[..., 2, 1] - positions[..., 0, 1]
    det = r1x * r2y - r1y * r2x
    # |sin theta_12| = |det| / (|r1| |r2|); compared squared to avoid two square roots.
    scale2 = (r1x * r1x + r1y * r1y) * (r2x * r2x + r2y * r2y)
    singular = ~(det * det > (SINGULAR_SINE * SINGULAR_SINE) * scale2)  # also NaN, r_i = 0
    if np.any(singular):
        idx = np.unravel_index(np.argmax(singular), singular.shape) if singular.ndim else ()
        at = f" at index {tuple(int(i) for i in idx)}" if idx else ""
        raise SingularFormationError(
            f"R = [r1^T; r2^T] is singular{at}: det R = {det[idx]:.3g} for |r1| |r2| = "
            f"{np.sqrt(scale2[idx]):.3g} m^2 (agents collinear or coincident)"
        )
    df1 = measurements[..., 1] - measurements[..., 0]
    df2 = measurements[..., 2] - measurements[..., 0]
    g = np.empty(positions.shape[:-2] + (2,))
    np.divide(r2y * df1 - r1y * df2, det, out=g[..., 0])
    np.divide(r1x * df2 - r2x * df1, det, out=g[..., 1])
    return g


def velocities(
    positions: np.ndarray, gradient: np.ndarray, formation: np.ndarray, gains: Gains
) -> np.ndarray:
    r"""Velocities of eq. (vi).

    .. math::

        v_0 = K_0 g, \qquad v_i = -K_i (r_i - r_i^*) + K_0 g, \quad i \in \{1, 2\}

    Parameters
    ----------
    positions : array ``(..., 3, 2)``
        Agent positions, metres.
    gradient : array ``(..., 2)``
        The gradient estimate ``g`` used by all three agents (eq. g).
    formation : array ``(2, 2)`` or ``(..., 2, 2)``
        Desired relative positions :math:`r_1^*, r_2^*` as rows, metres.
    gains : Gains

    Returns
    -------
    v : array ``(..., 3, 2)``, metres per second.
    """
    positions = _check_positions(positions)
    formation = np.asarray(formation, dtype=float)
    common = gains.k0 * np.asarray(gradient, dtype=float)
    x0 = positions[..., 0, :]
    shape = np.broadcast_shapes(positions.shape[:-2], common.shape[:-1]) + (3, 2)
    # empty_like keeps the caller's memory layout: the batch simulator passes Fortran-ordered
    # arrays so that every x[..., i, :] slice is contiguous along the runs.
    v = np.empty_like(positions) if shape == positions.shape else np.empty(shape)
    v[..., 0, :] = common
    v[..., 1, :] = common - gains.k1 * (positions[..., 1, :] - x0 - formation[..., 0, :])
    v[..., 2, :] = common - gains.k2 * (positions[..., 2, :] - x0 - formation[..., 1, :])
    return v


def control_law(
    positions: np.ndarray, measurements: np.ndarray, formation: np.ndarray, gains: Gains
) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. (g) and (vi) together: ``(g, v)`` with shapes ``(..., 2)`` and ``(..., 3, 2)``."""
    g = gradient_estimate(positions, measurements)
    return g, velocities(positions, g, formation, gains)


def _check_positions(positions: np.ndarray) -> np.ndarray:
    positions = np.asarray(positions, dtype=float)
    if positions.ndim < 2 or positions.shape[-2:] != (3, 2):
        raise ValueError(f"positions must have shape (..., 3, 2), got {positions.shape}")
    return positions


# -- one agent's step, on plain floats --------------------------------------------------------
# The agents evaluate the law for one triangle per step, where numpy's per-call overhead is most
# of the cost. These are the functions above written out on floats, operation by operation in
# the same order: IEEE arithmetic makes them bit-identical (tests/test_law.py checks it).


def gradient_estimate_3(p0, p1, p2, f0: float, f1: float, f2: float) -> tuple[float, float]:
    r""":func:`gradient_estimate` for one triangle (eq. g), on floats, bit for bit its result.

    Parameters
    ----------
    p0, p1, p2 : pair of float
        Positions :math:`x_0, x_1, x_2` as ``(x, y)``, metres.
    f0, f1, f2 : float
        The measurements taken there, signal units.

    Returns
    -------
    (gx, gy) : pair of float
        Estimate of :math:`\nabla f(x_0)`, signal units per metre.

    Raises
    ------
    SingularFormationError
        If :math:`|\sin\theta_{12}| < 10^{-9}` (collinear or coincident agents).
    """
    r1x = p1[0] - p0[0]
    r1y = p1[1] - p0[1]
    r2x = p2[0] - p0[0]
    r2y = p2[1] - p0[1]
    det = r1x * r2y - r1y * r2x
    scale2 = (r1x * r1x + r1y * r1y) * (r2x * r2x + r2y * r2y)
    if not det * det > (SINGULAR_SINE * SINGULAR_SINE) * scale2:
        raise SingularFormationError(
            f"R = [r1^T; r2^T] is singular: det R = {det:.3g} for |r1| |r2| = {scale2 ** 0.5:.3g} m^2 "
            "(agents collinear or coincident)")
    df1 = f1 - f0
    df2 = f2 - f0
    return (r2y * df1 - r1y * df2) / det, (r1x * df2 - r2x * df1) / det


def velocity_of(i: int, x0, xi, g, formation, gains: Gains) -> tuple[float, float]:
    r"""Agent ``i``'s row of :func:`velocities` (eq. vi), on floats, bit for bit its result.

    Parameters
    ----------
    i : int
        Agent index, 0 (the leader), 1 or 2.
    x0, xi : pair of float
        The leader's position and agent ``i``'s own, metres.
    g : pair of float
        The gradient estimate (eq. g), signal units per metre.
    formation : sequence of 2 pairs of float
        :math:`r_1^*, r_2^*`, metres (unused for the leader).
    gains : Gains

    Returns
    -------
    (vx, vy) : pair of float
        Metres per second.
    """
    cx, cy = gains.k0 * g[0], gains.k0 * g[1]
    if i == 0:
        return cx, cy
    k = gains.k1 if i == 1 else gains.k2
    rs = formation[i - 1]
    return cx - k * (xi[0] - x0[0] - rs[0]), cy - k * (xi[1] - x0[1] - rs[1])


def sine_of(p0, p1, p2) -> float:
    r""":math:`\sin\theta_{12}` of the triangle: ``det R / (|r1| |r2|)`` (0 for coincident points)."""
    r1x, r1y = p1[0] - p0[0], p1[1] - p0[1]
    r2x, r2y = p2[0] - p0[0], p2[1] - p0[1]
    norm = ((r1x * r1x + r1y * r1y) * (r2x * r2x + r2y * r2y)) ** 0.5
    return (r1x * r2y - r1y * r2x) / norm if norm > 0 else 0.0


# -- the throttle compensation ([network] compensation = "throttle", docs/throttle.md) -----
# Invariant: every position the leader reaches stays within the budget B = THROTTLE_BUDGET_FRACTION
# sigma_min(R*) of each of its own positions since the oldest leader state any agent may still be
# acting on, once that position is THROTTLE_FREE_STEPS steps old; younger ones it may leave at its
# own speed. A follower aiming at such a state (predicted at most THROTTLE_FREE_STEPS steps ahead)
# is then never farther than B plus the leader's free motion from where the leader is, at any
# information age -- and a throttled follower tracks its aim exactly (no feed-forward of its own g).

#: The leader's budget B as a fraction of the design triangle's sigma_min(R*) (m).
THROTTLE_BUDGET_FRACTION = 0.1
#: Steps a leader position is free of the budget, and a follower's largest prediction horizon.
#: At least 2: on time a follower's last move was based on the leader's state of the step before.
THROTTLE_FREE_STEPS = 3


def throttle_budget(formation) -> float:
    """The leader's budget B (m): :data:`THROTTLE_BUDGET_FRACTION` of sigma_min(R*) of ``formation`` ``(2, 2)``."""
    return THROTTLE_BUDGET_FRACTION * float(np.linalg.svd(np.asarray(formation, float), compute_uv=False)[-1])


def throttle_cap(path: np.ndarray, here, first: int, last: int, budget: float, dt: float) -> float:
    r"""The leader's speed cap (m/s): the budget left after the farthest of its protected positions.

    Parameters
    ----------
    path : array ``(N, 2)``
        The leader's own position at each step, metres.
    here : pair of float
        Its position now, metres.
    first, last : int
        The protected steps, ``path[first:last + 1]`` (none when ``last < first``).
    budget : float
        B (:func:`throttle_budget`), metres.
    dt : float
        The step, seconds.

    Returns
    -------
    float
        :math:`\max(0, (B - \max_j |x_0 - x_0(j)|) / dt)`; ``inf`` with nothing protected.
    """
    if last < first:
        return math.inf
    seg = path[first:last + 1]
    farthest = float(np.max(np.hypot(seg[:, 0] - here[0], seg[:, 1] - here[1])))
    return max(0.0, (budget - farthest) / dt)


def capped(v, cap: float) -> tuple[float, float]:
    """``v`` scaled down to speed ``cap`` (m/s) if faster; ``v`` itself, unchanged, otherwise."""
    speed = math.hypot(v[0], v[1])
    if speed <= cap:
        return v
    s = cap / speed
    return v[0] * s, v[1] * s


def tracking_velocity(i: int, aim, aim_next, xi, formation, gains: Gains, dt: float) -> tuple[float, float]:
    r"""A throttled follower's velocity: onto its planned aim, exactly.

    .. math:: v_i = \frac{p(k+1) - p(k)}{dt} - k_i (x_i - p(k) - r_i^*)

    so that :math:`x_i - p - r_i^*` shrinks by :math:`1 - k_i dt` each step whatever the aim
    points ``aim`` = p(k) and ``aim_next`` = p(k + 1) (where it takes the leader to be, m) do.
    """
    k = gains.k1 if i == 1 else gains.k2
    rs = formation[i - 1]
    return ((aim_next[0] - aim[0]) / dt - k * (xi[0] - aim[0] - rs[0]),
            (aim_next[1] - aim[1]) / dt - k * (xi[1] - aim[1] - rs[1]))
