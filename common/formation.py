r"""Formation geometry: Assumption 2 orientation, Lemma 1 and Corollary 1.

Formations are ``(..., 2, 2)`` arrays whose rows are :math:`r_1^*, r_2^*` (metres, relative to
agent 0); positions are ``(..., 3, 2)``.
"""

from __future__ import annotations

import numpy as np


def cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z-component of the planar cross product, ``a_x b_y - a_y b_x``, shape ``(...)``."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def sine_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    r""":math:`\sin\theta` of the counter-clockwise angle from ``a`` to ``b`` (``(..., 2)`` each)."""
    return cross2(a, b) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))


def orient_assumption2(formation: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""Orient :math:`(r_1^*, r_2^*)` so that Assumption 2 holds for the initial positions.

    (i) :math:`r_1^*` is rotated onto the direction of :math:`r_1(0) = x_1(0) - x_0(0)`;
    (ii) if :math:`x_0(0) + r_2^*` then lies on the other side of the line
    :math:`x_0(0) x_1(0)` than :math:`x_2(0)`, the formation is mirrored across that line.
    Rotation and mirroring preserve the triangle's side lengths, so the desired shape is kept;
    the mirror is needed because a rotation alone cannot change which side :math:`r_2^*` is on
    once :math:`r_1^*` is fixed (the paper instead re-indexes the agents, which would change
    roles that the scenario fixes).

    Parameters
    ----------
    formation : array ``(2, 2)`` or ``(..., 2, 2)``
        Desired :math:`r_1^*, r_2^*` as rows.
    positions : array ``(..., 3, 2)``
        Initial positions :math:`x_0(0), x_1(0), x_2(0)`.

    Returns
    -------
    oriented : array ``(..., 2, 2)``
    mirrored : bool array ``(...)``, where the mirror of step (ii) was applied.
    """
    formation = np.asarray(formation, dtype=float)
    positions = np.asarray(positions, dtype=float)
    r0 = positions[..., 1:, :] - positions[..., :1, :]
    u = r0[..., 0, :] / np.linalg.norm(r0[..., 0, :], axis=-1, keepdims=True)
    rs1 = formation[..., 0, :]
    v = rs1 / np.linalg.norm(rs1, axis=-1, keepdims=True)
    cos, sin = np.sum(u * v, axis=-1), cross2(v, u)  # rotation taking v onto u
    rot = np.stack([np.stack([cos, -sin], -1), np.stack([sin, cos], -1)], -2)
    oriented = np.einsum("...ab,...kb->...ka", rot, np.broadcast_to(formation, rot.shape[:-2] + (2, 2)))
    mirrored = np.sign(cross2(u, oriented[..., 1, :])) != np.sign(cross2(u, r0[..., 1, :]))
    along = np.sum(oriented[..., 1, :] * u, axis=-1, keepdims=True)
    reflected = 2.0 * along * u - oriented[..., 1, :]
    oriented[..., 1, :] = np.where(mirrored[..., None], reflected, oriented[..., 1, :])
    return oriented, mirrored


def rho_values(formation: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r""":math:`\rho^* = \sin\theta_{12}^*` and :math:`\rho_0 = \sin\theta_{12}(0)` of Lemma 1."""
    formation = np.asarray(formation, dtype=float)
    r0 = np.asarray(positions, dtype=float)[..., 1:, :] - np.asarray(positions, dtype=float)[..., :1, :]
    return sine_between(formation[..., 0, :], formation[..., 1, :]), sine_between(r0[..., 0, :], r0[..., 1, :])


def corollary1_bound(formation: np.ndarray, initial: np.ndarray, relative: np.ndarray) -> np.ndarray:
    r"""Corollary 1: :math:`|\det R(t)| \ge \min(|\rho_0|, |\rho^*|)\, \|r_1(t)\| \|r_2(t)\|`.

    ``relative`` is ``R(t)`` (rows :math:`r_1(t), r_2(t)`), shape ``(..., 2, 2)``; returns the
    right-hand side for each.
    """
    rho_star, rho_0 = rho_values(formation, initial)
    norms = np.linalg.norm(relative, axis=-1)
    return np.minimum(np.abs(rho_star), np.abs(rho_0)) * norms[..., 0] * norms[..., 1]


def lemma1_lower_bound(formation: np.ndarray, initial: np.ndarray) -> np.ndarray:
    r"""A time-uniform lower bound on :math:`|\det R(t)|` from Lemma 1 / Corollary 1.

    In the ideal closed loop :math:`r_i(t) = r_i^* + \delta_{i0} e^{-k_i t}` (eq. rioft) moves on
    the segment from :math:`r_i(0)` to :math:`r_i^*`, so :math:`\|r_i(t)\| \ge d_i`, the distance
    from the origin to that segment. Corollary 1 then gives, for all :math:`t \ge 0`,

    .. math:: |\det R(t)| \ge \min(|\rho_0|, |\rho^*|)\, d_1 d_2 .
    """
    formation = np.asarray(formation, dtype=float)
    initial = np.asarray(initial, dtype=float)
    r0 = initial[..., 1:, :] - initial[..., :1, :]
    rho_star, rho_0 = rho_values(formation, initial)
    dist = _origin_to_segment(r0, formation)
    return np.minimum(np.abs(rho_star), np.abs(rho_0)) * dist[..., 0] * dist[..., 1]


def _origin_to_segment(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from the origin to the segment ``[a, b]`` (``(..., 2)`` each), shape ``(...)``."""
    ab = b - a
    denom = np.sum(ab * ab, axis=-1)
    s = np.where(denom > 0, -np.sum(a * ab, axis=-1) / np.where(denom > 0, denom, 1.0), 0.0)
    s = np.clip(s, 0.0, 1.0)
    return np.linalg.norm(a + s[..., None] * ab, axis=-1)
