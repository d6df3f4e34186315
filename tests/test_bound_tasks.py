"""Inequality tasks (insertion depth, workspace box): values, rates, Jacobians and bias terms
against finite differences, the viability bounds, and the same rows traced in casadi."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rcmqp.app.trajectory import FixedPoint
from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import CASADI, NUMPY
from rcmqp.formulation.stack import TaskStack
from rcmqp.limits.viability import viable_acceleration_bounds
from rcmqp.model.terms import FrameState, ModelTerms
from rcmqp.runtime.controller import Controller
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.tasks import RCM, InsertionDepth, TipTracking, WorkspaceBox
from tests.conftest import random_state, tool_points
from tests.test_rcm import QuadraticPoint, check_along


def _check_bounds(robot, task, q0, dq0, ddq):
    """Richardson central differences of the bounded value (as for the RCM rows)."""
    return check_along(robot, task, q0, dq0, ddq, 1, "value", "rate")


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_insertion_depth_rows_match_finite_differences(robot, seed):
    rng = np.random.default_rng(seed)
    q0, dq0 = random_state(robot, rng)
    ddq = rng.standard_normal(robot.n)
    p_r, p_t, axis = tool_points(robot, q0)
    alpha = rng.uniform(0.2, 0.8)
    p_c = p_t + alpha * (p_r - p_t) + 0.003 * rng.standard_normal(3)
    trocar = QuadraticPoint(p_c, 0.1 * rng.standard_normal(3), rng.standard_normal(3))
    task = InsertionDepth(trocar, robot.tool.length, 0.05, 0.5)
    rows = _check_bounds(robot, task, q0, dq0, ddq)
    # the depth is the distance from the trocar to the tip along the shaft
    assert rows.value[0] == pytest.approx(float(axis @ (p_t - p_c)), abs=1e-12)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_workspace_box_rows_match_finite_differences(robot, seed):
    rng = np.random.default_rng(seed)
    q0, dq0 = random_state(robot, rng)
    ddq = rng.standard_normal(robot.n)
    _, p_t, _ = tool_points(robot, q0)
    rows = _check_bounds(robot, WorkspaceBox(p_t - 0.1, p_t + 0.1), q0, dq0, ddq)
    np.testing.assert_allclose(rows.value, p_t, atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-1, 1), dx=st.floats(-3, 3), v_max=st.floats(0.05, 2), brake=st.floats(0.1, 20))
def test_viability_bounds_are_never_empty_and_keep_a_stop_inside(x, dx, v_max, brake):
    """The interval always contains the stop-now acceleration; from inside the bounds and below the
    speed cap, the next state is inside and braking at ``brake`` stops before the bound."""
    dt, lo_x, hi_x = 1e-3, -0.5, 0.5
    lo, hi = viable_acceleration_bounds(NUMPY, np.array([x]), np.array([dx]), lo_x, hi_x, v_max, brake, dt)
    assert lo[0] <= -dx / dt + 1e-9 <= hi[0] + 2e-9
    if lo_x <= x <= hi_x:
        for acc in (lo[0], hi[0]):
            v_next = dx + acc * dt
            x_next = x + v_next * dt
            assert lo_x - 1e-12 <= x_next <= hi_x + 1e-12
            if abs(dx) <= v_max:
                assert abs(v_next) <= v_max + 1e-9
            stop = v_next**2 / (2 * brake)  # distance braking at `brake` needs
            if v_next > 0:
                assert x_next + stop <= hi_x + v_next * dt + 1e-9
            elif v_next < 0:
                assert x_next - stop >= lo_x - abs(v_next) * dt - 1e-9


def test_bound_rows_trace_in_casadi_to_the_same_values(robot):
    """The rows written once in ops evaluate identically when traced (the compiled QPs' path)."""
    rng = np.random.default_rng(2)
    q, dq = random_state(robot, rng)
    p_r, p_t, _ = tool_points(robot, q)
    trocar = FixedPoint(p_t + 0.4 * (p_r - p_t))
    for task in (InsertionDepth(trocar, robot.tool.length, 0.1, 0.4), WorkspaceBox(p_t - 0.1, p_t + 0.2)):
        terms = ModelTerms(robot)
        task.bind(terms)
        terms.update(q, dq, 0.0)
        frames = [terms.frame(i) for i in task.frame_ids]
        expected = task.evaluate(terms, NUMPY)[1]
        sym = [FrameState(*(ca.DM(x) for x in (f.rotation, f.position, f.jacobian, f.velocity, f.drift)))
               for f in frames]
        traced = task.bounds(CASADI, sym, ca.DM(q), ca.DM(dq), ca.DM(task.signal(0.0)), ca.DM(task.parameters()),
                             terms.dt)
        for a, b in zip(traced, expected, strict=True):
            np.testing.assert_allclose(np.array(ca.evalf(a)).reshape(np.shape(b)), b, rtol=1e-13, atol=1e-14)


def test_closed_form_refuses_inequality_rows_naming_the_task(robot):
    q = np.array([0.1, -0.6, 0.1, -2.2, 0.0, 1.7, 0.5])
    p_r, p_t, _ = tool_points(robot, q)
    trocar = FixedPoint(0.5 * (p_r + p_t))
    depth = InsertionDepth(trocar, robot.tool.length, 0.1, 0.4)
    stack = TaskStack([[RCM(trocar), depth], TipTracking(FixedPoint(p_t))])
    with pytest.raises(InvalidInputError, match="depth"):
        Controller(robot, stack, ClosedForm())


@pytest.mark.parametrize("kwargs", [dict(d_min=0.3, d_max=0.2), dict(d_min=-0.1, d_max=0.2), dict(brake=0.0)])
def test_depth_limit_checks_its_parameters(robot, kwargs):
    args = dict(trocar=FixedPoint(np.zeros(3)), length=robot.tool.length, d_min=0.1, d_max=0.4) | kwargs
    with pytest.raises(InvalidInputError, match="depth"):
        InsertionDepth(**args)
