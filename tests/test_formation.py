"""Assumption 2 orientation and the Lemma 1 / Corollary 1 bounds."""

import numpy as np
from hypothesis import assume, given
from hypothesis import strategies as st

from common.formation import corollary1_bound, cross2, lemma1_lower_bound, orient_assumption2

c = st.floats(-10, 10)
pts = st.lists(st.tuples(c, c), min_size=3, max_size=3).map(np.array)
vec = st.tuples(st.floats(-1, 1), st.floats(-1, 1)).map(np.array)


def _ok(x, form):
    r1, r2 = x[1] - x[0], x[2] - x[0]
    s0 = abs(cross2(r1, r2)) / (np.linalg.norm(r1) * np.linalg.norm(r2) + 1e-300)
    ss = abs(cross2(form[0], form[1])) / (np.linalg.norm(form[0]) * np.linalg.norm(form[1]) + 1e-300)
    return s0 > 1e-2 and ss > 1e-2 and min(np.linalg.norm(r1), np.linalg.norm(r2)) > 1e-2 and min(
        np.linalg.norm(form[0]), np.linalg.norm(form[1])) > 1e-2


@given(pts, vec, vec)
def test_orientation_satisfies_assumption2_and_keeps_the_shape(x, a, b):
    form = np.stack([a, b])
    assume(_ok(x, form))
    out, _ = orient_assumption2(form, x)
    r1, r2 = x[1] - x[0], x[2] - x[0]
    # (i) same direction as r1(0)
    assert abs(cross2(out[0], r1)) < 1e-9 * np.linalg.norm(r1) and out[0] @ r1 > 0
    # (ii) x0 + r2* on the same side of the line x0 x1 as x2(0)
    assert np.sign(cross2(r1, out[1])) == np.sign(cross2(r1, r2))
    # rigid: side lengths kept
    for u, v in ((out[0], form[0]), (out[1], form[1]), (out[1] - out[0], form[1] - form[0])):
        assert np.isclose(np.linalg.norm(u), np.linalg.norm(v), rtol=1e-9)


@given(pts, vec, vec, st.floats(0.01, 1), st.floats(0.01, 1))
def test_corollary1_holds_along_the_ideal_formation_trajectory(x, a, b, k1, k2):
    """r_i(t) = r_i^* + delta_i0 exp(-k_i t) (eq. rioft): Lemma 1's bounds hold for all t."""
    form = np.stack([a, b])
    assume(_ok(x, form))
    form, _ = orient_assumption2(form, x)
    r0 = x[1:] - x[:1]
    t = np.linspace(0, 200, 2001)[:, None]
    rel = np.stack([form[0] + (r0[0] - form[0]) * np.exp(-k1 * t),
                    form[1] + (r0[1] - form[1]) * np.exp(-k2 * t)], axis=1)
    det = np.abs(cross2(rel[:, 0], rel[:, 1]))
    assert np.all(det >= corollary1_bound(form, x, rel) * (1 - 1e-9))
    assert det.min() >= lemma1_lower_bound(form, x) * (1 - 1e-9)


def test_mirror_is_used_when_rotation_cannot_satisfy_ii():
    x = np.array([[0, 0], [1, 0], [0, -1]], float)  # x2 below the x0-x1 line
    form = np.array([[0.4, 0.0], [0.2, 0.3464]])     # r2* above it
    out, mirrored = orient_assumption2(form, x)
    assert mirrored
    np.testing.assert_allclose(out, [[0.4, 0.0], [0.2, -0.3464]], atol=1e-12)
