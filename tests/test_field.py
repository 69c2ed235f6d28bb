"""Field derivatives against finite differences; value against a direct formula."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from common.field import GaussianField, GaussianTerm

coords = st.floats(-60, 60)


@st.composite
def fields(draw):
    terms = []
    for _ in range(draw(st.integers(1, 3))):
        a = draw(st.floats(0.5, 50))
        c = (draw(st.floats(-20, 20)), draw(st.floats(-20, 20)))
        l1, l2 = draw(st.floats(1e-3, 0.05)), draw(st.floats(1e-3, 0.05))
        th = draw(st.floats(0, np.pi))
        v = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        q = v @ np.diag([l1, l2]) @ v.T
        q = (q + q.T) / 2
        terms.append(GaussianTerm(a, c, tuple(map(tuple, q.tolist()))))
    return GaussianField(tuple(terms))


H = 1e-5  # the finite-difference step


def _fd(fn, x, h=H):
    """Central differences of ``fn`` at ``x`` (2,), stacked on a new last axis."""
    e = np.eye(2) * h
    return np.stack([(fn(x + e[j]) - fn(x - e[j])) / (2 * h) for j in range(2)], -1)


def _roundoff(fn, x, h=H):
    """What rounding alone can make a central difference of ``fn`` at ``x`` wrong by: a few
    ulps of ``fn``'s largest entry, divided by the step (where the derivative itself is tiny,
    this dominates: a third derivative of -9.31322574601926e-09 came out of the differences of
    a Hessian of entries ~0.01 as -9.313036e-09)."""
    return 10 * np.finfo(float).eps * np.abs(fn(x)).max() / h


@given(fields(), coords, coords)
def test_gradient_matches_finite_differences(field, x, y):
    p = np.array([x, y])
    np.testing.assert_allclose(field.gradient(p), _fd(field.value, p), rtol=1e-6, atol=1e-9 + _roundoff(field.value, p))


@given(fields(), coords, coords)
def test_hessian_matches_finite_differences_of_gradient(field, x, y):
    p = np.array([x, y])
    np.testing.assert_allclose(field.hessian(p), _fd(field.gradient, p), rtol=1e-6,
                               atol=1e-10 + _roundoff(field.gradient, p))


@given(fields(), coords, coords)
def test_third_derivative_matches_finite_differences_of_hessian(field, x, y):
    p = np.array([x, y])
    fd = _fd(field.hessian, p)
    # central differences lose ~1e-6 of the tensor's scale where entries nearly cancel, and
    # rounding's share where the tensor is tiny beside the Hessian
    np.testing.assert_allclose(field.third_derivative(p), fd, rtol=1e-5,
                               atol=1e-6 * np.abs(fd).max() + 1e-14 + _roundoff(field.hessian, p))


@given(fields())
def test_value_vectorised_matches_direct_formula(field):
    pts = np.random.default_rng(0).uniform(-50, 50, size=(4, 3, 2))
    parts = [(t.amplitude, pts - np.asarray(t.center), np.array(t.q)) for t in field.terms]
    direct = sum(a * np.exp(-np.einsum("...a,ab,...b->...", d, q, d)) for a, d, q in parts)
    # exp(-s) carries the rounding of s, which two summation orders of the quadratic form leave
    # at a few eps times its terms' magnitude: far from a centre (s in the hundreds) that exceeds
    # a fixed 1e-13 (seen: 1.14e-13 at a value of 1e-116); below the smallest normal float the
    # values are subnormal, with no relative precision left
    eps = np.finfo(float).eps
    slack = sum(a * np.exp(-np.einsum("...a,ab,...b->...", d, q, d))
                * 8 * eps * (1 + np.einsum("...a,ab,...b->...", np.abs(d), np.abs(q), np.abs(d)))
                for a, d, q in parts)
    assert np.all(np.abs(field.value(pts) - direct) <= 1e-13 * np.abs(direct) + slack + np.finfo(float).tiny), \
        np.max(np.abs(field.value(pts) - direct) / np.abs(direct))
    assert field.value(pts[0, 0]).shape == ()
    assert field.gradient(pts).shape == (4, 3, 2)
    assert field.hessian(pts).shape == (4, 3, 2, 2)
    np.testing.assert_allclose(field.value(np.asfortranarray(pts)), field.value(pts), rtol=0, atol=0)


@given(fields(), coords, coords)
def test_value_at_one_point_is_the_vectorised_value_bit_for_bit(field, x, y):
    """The field service's one-point path gives the batch path's bits (in-process, lockstep and
    wall runs, and the committed studies, all rest on one f)."""
    pts = np.array([[x, y], [x + 0.37, y - 1.1], [x * 0.5, -y]])
    assert [field.value_at(float(a), float(b)) for a, b in pts] == field.value(pts).tolist()


@given(fields())
def test_hessian_norm_upper_bound_holds_on_samples(field):
    pts = np.random.default_rng(1).uniform(-80, 80, size=(2000, 2))
    norms = np.linalg.norm(field.hessian(pts), ord=2, axis=(-2, -1))
    assert norms.max() <= field.hessian_norm_upper_bound() * (1 + 1e-12)


def test_positions_of_wrong_shape_are_rejected():
    f = GaussianField((GaussianTerm(1.0, (0.0, 0.0), ((1.0, 0.0), (0.0, 1.0))),))
    try:
        f.value(np.zeros(3))
    except ValueError as err:
        assert "(..., 2)" in str(err)
    else:
        raise AssertionError("expected ValueError")
