"""RCM residual rows (2D and 3D) and the tip task's drift against finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rcmqp.app.trajectory import FixedPoint
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import NUMPY
from rcmqp.model.terms import ModelTerms
from rcmqp.tasks import RCM, TipTracking
from tests.conftest import random_state, tool_points

H = 1e-3  # time step of the central differences [s]
# Richardson-extrapolated central differences (steps H and 2H) have truncation error
# ~ H^4 |x^(5)| (~1e-12 * O(100)) and round-off ~ eps |x| / H^2 (~1e-16 * 0.5 / 1e-6 = 1e-10) on
# the second derivative. So 1e-9 on rates and 1e-7 on accelerations are tight, while a missing
# term of b_c (e.g. 2 w x v or w x (w x d)) is of order 0.01..1 here.
TOL_RATE = 1e-9
TOL_ACC = 1e-7


class QuadraticPoint:
    """p(t) = p0 + v t + a t²/2: a trocar that moves with constant acceleration."""

    def __init__(self, p0: np.ndarray, v: np.ndarray, a: np.ndarray) -> None:
        self.p0, self.v, self.a = p0, v, a

    def __call__(self, t: float):
        return self.p0 + self.v * t + 0.5 * self.a * t * t, self.v + self.a * t, self.a


def evaluated_along(robot, task, q0, dq0, ddq, t):
    """(rows, bounds) of ``task`` at the state reached at time t along q(t) = q0 + dq0 t + ddq t²/2."""
    terms = ModelTerms(robot)
    task.bind(terms)
    terms.update(q0 + dq0 * t + 0.5 * ddq * t * t, dq0 + ddq * t, t)
    return task.evaluate(terms, NUMPY)


def check_along(robot, task, q0, dq0, ddq, which: int, value: str, rate: str):
    """Check ``rate`` and ``jacobian @ ddq + bias`` of the task's rows (which=0) or bounds (which=1)
    against Richardson central differences of ``value`` along the path; returns the rows at t = 0."""
    rows = evaluated_along(robot, task, q0, dq0, ddq, 0.0)[which]
    x = {k: getattr(evaluated_along(robot, task, q0, dq0, ddq, k * H)[which], value) for k in (-2, -1, 1, 2)}
    x[0] = getattr(rows, value)
    rates = [(x[k] - x[-k]) / (2 * k * H) for k in (1, 2)]
    accs = [(x[k] - 2 * x[0] + x[-k]) / (k * H) ** 2 for k in (1, 2)]
    np.testing.assert_allclose(getattr(rows, rate), (4 * rates[0] - rates[1]) / 3, atol=TOL_RATE)
    np.testing.assert_allclose(rows.jacobian @ ddq + rows.bias, (4 * accs[0] - accs[1]) / 3, atol=TOL_ACC)
    return rows


def _check_rows(robot, task, q0, dq0, ddq):
    return check_along(robot, task, q0, dq0, ddq, 0, "error", "error_rate")


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), residual=st.sampled_from(["2d", "3d"]))
def test_rcm_jacobian_and_bias_match_finite_differences(robot, seed, residual):
    rng = np.random.default_rng(seed)
    q0, dq0 = random_state(robot, rng)
    ddq = rng.standard_normal(robot.n)
    p_r, p_t, _ = tool_points(robot, q0)
    trocar = QuadraticPoint(
        p_t + 0.5 * (p_r - p_t) + 0.01 * rng.standard_normal(3), 0.1 * rng.standard_normal(3), rng.standard_normal(3)
    )
    task = RCM(trocar, residual=residual)
    rows = _check_rows(robot, task, q0, dq0, ddq)
    if residual == "3d":
        assert np.linalg.matrix_rank(rows.jacobian, tol=1e-9) == 2
        np.testing.assert_array_equal(rows.jacobian[2], 0.0)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_tip_drift_matches_finite_differences(robot, seed):
    rng = np.random.default_rng(seed)
    q0, dq0 = random_state(robot, rng)
    ddq = rng.standard_normal(robot.n)
    task = TipTracking(FixedPoint(np.zeros(3)))
    _check_rows(robot, task, q0, dq0, ddq)


def test_rcm_residual_is_lateral_offset(robot):
    q = robot.limits.q_min * 0 + np.array([0.1, -0.5, 0.2, -2.0, 0.1, 1.6, 0.3])
    p_r, p_t, z = tool_points(robot, q)
    on_shaft = p_t + 0.3 * (p_r - p_t)
    lateral = np.cross(z, [1.0, 0.0, 0.0])
    lateral /= np.linalg.norm(lateral)
    terms = ModelTerms(robot)
    task = RCM(FixedPoint(on_shaft + 0.004 * lateral))
    task.bind(terms)
    terms.update(q, np.zeros(7), 0.0)
    assert np.linalg.norm(task.evaluate(terms, NUMPY)[0].error) == pytest.approx(0.004, abs=1e-12)


def test_rcm_rejects_bad_residual_and_trocar():
    with pytest.raises(InvalidInputError, match="residual"):
        RCM(FixedPoint(np.zeros(3)), residual="4d")
    with pytest.raises(InvalidInputError, match="callable"):
        RCM(np.zeros(3))
