"""The array namespace: numpy and casadi give the same values, and the checked inverse damps
ill-conditioned matrices continuously."""

from __future__ import annotations

import casadi as ca
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from rcmqp.formulation.levels import ILL_CONDITIONED, MAX_DAMPING
from rcmqp.formulation.ops import CASADI, NUMPY


def _casadi(fn, *args):
    """Evaluate ``fn`` of casadi.DM arguments to numpy."""
    out = fn(*(ca.DM(a) for a in args))
    return [np.array(ca.evalf(o)) for o in (out if isinstance(out, tuple) else (out,))]


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_primitives_agree(seed):
    rng = np.random.default_rng(seed)
    a, b = rng.standard_normal(3), rng.standard_normal(3)
    np.testing.assert_allclose(_casadi(CASADI.skew, a)[0], NUMPY.skew(a), atol=1e-15)
    np.testing.assert_allclose(_casadi(CASADI.cross, a, b)[0].ravel(), NUMPY.cross(a, b), atol=1e-15)
    np.testing.assert_allclose(NUMPY.skew(a) @ b, NUMPY.cross(a, b), atol=1e-15)
    rows, matrix = rng.standard_normal((2, 7)), rng.standard_normal((7, 7))
    # a sum of ~50 signed O(1) products: absolute round-off ~1e-14 each, whatever the (possibly
    # cancelling) result
    np.testing.assert_allclose(_casadi(CASADI.max_quadratic_form, rows, matrix)[0].item(),
                               NUMPY.max_quadratic_form(rows, matrix), rtol=0, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), log_eig=st.floats(-9.0, 0.0))
def test_checked_inverse_agrees_and_damps_only_below_the_threshold(seed, log_eig):
    """An SPD 3×3 with its smallest eigenvalue 10^log_eig (largest 1): the traced (LDLᵀ) and the
    LAPACK versions give the same inverse and flag; above the threshold it is the exact inverse."""
    rng = np.random.default_rng(seed)
    basis, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    matrix = basis @ np.diag([1.0, 0.5, 10.0**log_eig]) @ basis.T
    scale = 1.0
    inverse, ill = NUMPY.spd_inverse(matrix, scale, ILL_CONDITIONED, MAX_DAMPING)
    traced, traced_ill = _casadi(lambda m: CASADI.spd_inverse(m, scale, ILL_CONDITIONED, MAX_DAMPING), matrix)
    pivot = np.min(np.diag(np.linalg.cholesky(matrix))) ** 2
    if abs(pivot - ILL_CONDITIONED) > 1e-9:  # away from the switch both agree on the flag
        assert bool(traced_ill) == ill == (pivot < ILL_CONDITIONED)
    np.testing.assert_allclose(traced, inverse, rtol=1e-6, atol=1e-6 * np.abs(inverse).max())
    if not ill:
        np.testing.assert_allclose(inverse @ matrix, np.eye(3), atol=1e-8 / 10.0**log_eig)
    else:
        assert np.abs(inverse).max() <= 1.0 / (MAX_DAMPING * (1.0 - pivot / ILL_CONDITIONED) ** 2) + 1e-9


def test_damping_is_continuous_at_the_threshold():
    """Crossing the threshold, the inverse changes by the change of the matrix only: no jump."""
    inverses = []
    for pivot in (ILL_CONDITIONED * (1 + 1e-6), ILL_CONDITIONED * (1 - 1e-6)):  # diagonal: pivots = entries
        matrix = np.diag([1.0, pivot])
        inverses.append(NUMPY.spd_inverse(matrix, 1.0, ILL_CONDITIONED, MAX_DAMPING))
    (above, flag_above), (below, flag_below) = inverses
    assert not flag_above and flag_below
    np.testing.assert_allclose(below, above, rtol=1e-4)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_matmul_and_max_diagonal_agree(seed):
    rng = np.random.default_rng(seed)
    a, b, v = rng.standard_normal((2, 7)), rng.standard_normal((7, 3)), rng.standard_normal(7)
    np.testing.assert_allclose(NUMPY.matmul(a, b), a @ b, rtol=0, atol=1e-14)
    np.testing.assert_allclose(NUMPY.matmul(a, v), a @ v, rtol=0, atol=1e-14)
    np.testing.assert_allclose(_casadi(CASADI.matmul, a, b)[0], a @ b, rtol=0, atol=1e-14)
    square = rng.standard_normal((3, 3))
    assert NUMPY.max_diagonal(square) == np.diag(square).max() == _casadi(CASADI.max_diagonal, square)[0].item()


@settings(max_examples=100, deadline=None)
@given(log_value=st.floats(-9.0, 1.0), log_scale=st.floats(-1.0, 1.0))
def test_scalar_inverse_agrees_with_the_traced_one(log_value, log_scale):
    """A 1×1 level (inverted without LAPACK): the same inverse and flag as the traced LDLᵀ version,
    on both sides of the threshold."""
    matrix, scale = np.array([[10.0**log_value]]), 10.0**log_scale
    inverse, ill = NUMPY.spd_inverse(matrix, scale, ILL_CONDITIONED, MAX_DAMPING)
    traced, traced_ill = _casadi(lambda m: CASADI.spd_inverse(m, scale, ILL_CONDITIONED, MAX_DAMPING), matrix)
    assert ill == bool(traced_ill) == (matrix.item() < ILL_CONDITIONED * scale)
    np.testing.assert_allclose(inverse, traced, rtol=1e-14)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_shift_moves_a_frame_motion_to_a_point(seed):
    """[I [d]×] (v, ω) = v + d × ω, the velocity of the body point at −d from the frame, in both
    namespaces."""
    rng = np.random.default_rng(seed)
    d, motion = rng.standard_normal(3), rng.standard_normal(6)
    expected = motion[:3] + np.cross(d, motion[3:])
    np.testing.assert_allclose(NUMPY.shift(d) @ motion, expected, rtol=0, atol=1e-14)
    np.testing.assert_allclose(_casadi(CASADI.shift, d)[0] @ motion, expected, rtol=0, atol=1e-14)
