"""The stack: levels, stacked rows and slices, and the problem it builds."""

from __future__ import annotations

import casadi as ca
import numpy as np

from rcmqp.app.trajectory import FixedPoint
from rcmqp.formulation.ops import CASADI, NUMPY
from rcmqp.formulation.stack import TaskStack
from rcmqp.model.terms import FrameState, ModelTerms
from rcmqp.tasks import RCM, FramePosition, NullSpaceImpedance, TipTracking
from tests.conftest import tool_points

Q = np.array([0.1, -0.6, 0.1, -2.2, 0.0, 1.7, 0.5])


def test_tasks_sharing_a_level_are_stacked_in_order(robot):
    p_r, p_t, _ = tool_points(robot, Q)
    rcm = RCM(FixedPoint(0.5 * (p_r + p_t)))
    tip = TipTracking(FixedPoint(p_t + [0.01, 0.0, 0.0]))
    ref = TipTracking(FixedPoint(p_r), frame="tool_ref", name="flange")
    stack = TaskStack([rcm, [tip, ref], NullSpaceImpedance()])
    terms = ModelTerms(robot)
    stack.bind(terms)
    stack.reset(Q)
    terms.update(Q, np.zeros(7), 0.0)
    problem = stack.evaluate(terms)
    level = problem.levels[1]
    assert level.task_names == ("tip", "flange")
    assert level.slices == (slice(0, 3), slice(3, 6))
    np.testing.assert_allclose(level.rows.error[level.slices[0]], [-0.01, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(level.rows.error[level.slices[1]], 0.0, atol=1e-12)
    A, r = problem.stacked()
    assert A.shape == (8, 7) and r.shape == (8,)
    np.testing.assert_array_equal(problem.tau0, 0.0)  # at q_ref, at rest
    assert stack.task("flange") is ref


def test_task_level_inertia_is_projected_by_the_constraint(robot):
    p_r, p_t, _ = tool_points(robot, Q)
    stack = TaskStack([RCM(FixedPoint(0.5 * (p_r + p_t))), TipTracking(FixedPoint(p_t))])
    terms = ModelTerms(robot)
    stack.bind(terms)
    terms.update(Q, np.zeros(7), 0.0)
    problem = stack.evaluate(terms)
    J = problem.levels[1].jacobian
    Jc, Minv = problem.levels[0].jacobian, problem.Minv
    Nc_Minv = Minv - Minv @ Jc.T @ np.linalg.inv(Jc @ Minv @ Jc.T) @ Jc @ Minv
    np.testing.assert_allclose(problem.levels[1].inertia_inv, J @ Nc_Minv @ J.T, atol=1e-12)


def test_frame_position_rows_follow_the_axes_in_their_order(robot):
    """Any subset of x, y, z in any order: the rows are those world axes of the frame's position
    task in that order, in numpy and traced alike."""
    rng = np.random.default_rng(3)
    dq = rng.standard_normal(7)
    target = np.array([0.3, -0.1, 0.5])
    for axes in ("xyz", "z", "xz", "zx", "yx", "zxy", "xzy", "yzx"):
        task = FramePosition("panda_link6", FixedPoint(target), kp=rng.uniform(1, 100, len(axes)), axes=axes)
        terms = ModelTerms(robot)
        task.bind(terms)
        terms.update(Q, dq, 0.0)
        rows = task.evaluate(terms, NUMPY)[0]
        f = terms.frame(task.frame_ids[0])
        index = ["xyz".index(a) for a in axes]
        np.testing.assert_array_equal(rows.jacobian, f.jacobian[index])
        np.testing.assert_array_equal(rows.bias, f.drift[index])
        np.testing.assert_array_equal(rows.error, f.position[index] - target[index])
        np.testing.assert_array_equal(rows.error_rate, f.velocity[index])
        sym = FrameState(*(ca.DM(x) for x in (f.rotation, f.position, f.jacobian, f.velocity, f.drift)))
        traced = task.rows(CASADI, [sym], ca.DM(Q), ca.DM(dq), ca.DM(task.signal(0.0)), ca.DM(task.parameters()))
        for a, b in zip(traced, rows, strict=True):
            np.testing.assert_allclose(np.array(ca.evalf(a)).reshape(np.shape(b)), b, rtol=1e-14, atol=1e-14)
