"""The paper's law (eqs. g, vi): exact where it must be, loud where R is singular."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from common.law import Gains, SingularFormationError, control_law, gradient_estimate, velocities

c = st.floats(-100, 100)
triangles = st.lists(st.tuples(c, c), min_size=3, max_size=3).map(np.array)


def _sine(x):
    r1, r2 = x[1] - x[0], x[2] - x[0]
    return abs(r1[0] * r2[1] - r1[1] * r2[0]) / (np.linalg.norm(r1) * np.linalg.norm(r2) + 1e-300)


@given(triangles, st.floats(-5, 5), st.floats(-5, 5), st.floats(-100, 100))
def test_gradient_estimate_is_exact_for_affine_fields(x, a, b, offset):
    assume(_sine(x) > 1e-3 and min(np.linalg.norm(x[1] - x[0]), np.linalg.norm(x[2] - x[0])) > 1e-2)
    grad = np.array([a, b])
    f = x @ grad + offset
    np.testing.assert_allclose(gradient_estimate(x, f), grad, rtol=1e-7, atol=1e-7)


@given(triangles, st.floats(-5, 5), st.floats(-5, 5))
def test_gradient_estimate_is_translation_invariant(x, dx, dy):
    assume(_sine(x) > 1e-3 and min(np.linalg.norm(x[1] - x[0]), np.linalg.norm(x[2] - x[0])) > 1e-2)
    f = np.array([1.0, 2.0, -0.5])
    np.testing.assert_allclose(gradient_estimate(x + [dx, dy], f), gradient_estimate(x, f), rtol=1e-6, atol=1e-9)


@given(triangles, st.floats(0.01, 2), st.floats(0.01, 2), st.floats(0.01, 2))
def test_velocities_make_formation_error_decay_at_k_i(x, k0, k1, k2):
    """Eq. (deltaiDot): v_i - v_0 = -k_i (r_i - r_i^*), whatever g is."""
    formation = np.array([[0.4, 0.0], [0.2, 0.35]])
    g = np.array([0.3, -0.7])
    v = velocities(x, g, formation, Gains(k0, k1, k2))
    np.testing.assert_allclose(v[0], k0 * g)
    np.testing.assert_allclose(v[1] - v[0], -k1 * (x[1] - x[0] - formation[0]), atol=1e-12)
    np.testing.assert_allclose(v[2] - v[0], -k2 * (x[2] - x[0] - formation[1]), atol=1e-12)


def test_batched_law_equals_per_run_law():
    rng = np.random.default_rng(3)
    x = rng.uniform(-10, 10, (50, 3, 2))
    f = rng.uniform(0, 5, (50, 3))
    form = np.array([[0.4, 0.0], [0.2, 0.35]])
    gains = Gains(0.7, 0.05, 0.05)
    g, v = control_law(x, f, form, gains)
    for i in range(50):
        gi, vi = control_law(x[i], f[i], form, gains)
        np.testing.assert_allclose(g[i], gi, rtol=1e-14)
        np.testing.assert_allclose(v[i], vi, rtol=1e-14)
    gf, vf = control_law(np.asfortranarray(x), f, np.asfortranarray(np.broadcast_to(form, (50, 2, 2))), gains)
    np.testing.assert_array_equal(vf, v)


@pytest.mark.parametrize("x", [
    [[0, 0], [1, 1], [2, 2]],          # collinear
    [[0, 0], [0, 0], [0, 1]],          # coincident
    [[0, 0], [1, 0], [2, 1e-12]],      # nearly collinear
])
def test_singular_R_raises_instead_of_returning_inf(x):
    with pytest.raises(SingularFormationError, match="singular"):
        gradient_estimate(np.array(x, float), np.array([1.0, 2.0, 3.0]))


def test_singular_R_in_a_batch_names_the_run():
    x = np.array([[[0, 0], [1, 0], [0, 1]], [[0, 0], [1, 1], [3, 3]]], float)
    with pytest.raises(SingularFormationError, match=r"index \(1,\)"):
        gradient_estimate(x, np.ones((2, 3)))


def test_shape_errors_name_the_shape():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 2\)"):
        gradient_estimate(np.zeros((2, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="measurements"):
        gradient_estimate(np.zeros((3, 2)), np.zeros(2))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3), min_size=9, max_size=9), st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=2))
def test_float_versions_are_bit_identical_to_the_array_law(v, g):
    """The agents' per-step law on floats (gradient_estimate_3, velocity_of) equals the array law
    bit for bit, so a networked run with every state on time is exactly the Euler recursion."""
    from common.law import gradient_estimate_3, velocity_of

    pos = np.array(v[:6]).reshape(3, 2)
    meas = np.array(v[6:])
    gains = Gains(0.7, 0.05, 0.11)
    formation = np.array([[0.4, 0.0], [0.2, 0.35]])
    try:
        ref = gradient_estimate(pos, meas)
    except SingularFormationError:
        with pytest.raises(SingularFormationError):
            gradient_estimate_3(*map(tuple, pos), *meas)
        return
    got = gradient_estimate_3(*map(tuple, pos), *meas)
    assert got == (ref[0], ref[1])
    vel = velocities(pos, np.array(g), formation, gains)
    for i in range(3):
        assert velocity_of(i, tuple(pos[0]), tuple(pos[i]), tuple(g), formation, gains) == (vel[i, 0], vel[i, 1])
