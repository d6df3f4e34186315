"""The stack: levels, stacked rows and slices, and the problem it builds."""

from __future__ import annotations

import numpy as np

from rcmqp.app.trajectory import FixedPoint
from rcmqp.formulation.stack import TaskStack
from rcmqp.model.terms import ModelTerms
from rcmqp.tasks import RCM, NullSpaceImpedance, TipTracking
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
