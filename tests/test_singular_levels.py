"""Ill-conditioned and rank-deficient levels: detected, damped, named in the status, finite torque,
and the levels above still exact."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rcmqp.app.trajectory import FixedPoint, Spiral
from rcmqp.formulation.stack import TaskStack
from rcmqp.model.robot import PANDA_READY_Q
from rcmqp.runtime.controller import Controller
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.compiled.closed_form import CompiledClosedForm
from rcmqp.tasks import RCM, FramePosition, NullSpaceImpedance, TipTracking
from tests.conftest import random_state, tool_points

BACKENDS = [ClosedForm, lambda: CompiledClosedForm(jit=False)]


def _realized(ctrl, q, dq, tau):
    return pin.aba(ctrl.robot.model, ctrl.robot.model.createData(), q, dq, tau)


@pytest.mark.parametrize("make", BACKENDS, ids=["numpy", "compiled"])
@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_trocar_at_the_tip_damps_the_tip_level(robot, make, seed):
    """With the trocar at the tip the tip level repeats two RCM rows: its projected Λ⁻¹ has rank 1.
    The level is damped and named, the torque stays finite and moderate, the RCM stays exact."""
    rng = np.random.default_rng(seed)
    q, dq = random_state(robot, rng, speed=0.3)
    _, p_t, _ = tool_points(robot, q)
    stack = TaskStack([RCM(FixedPoint(p_t)), TipTracking(Spiral(p_t + 0.002 * rng.standard_normal(3))),
                       NullSpaceImpedance()])
    ctrl = Controller(robot, stack, make())
    ctrl.reset(q)
    tau = ctrl.step(q, dq, 1.0)
    assert np.all(np.isfinite(tau))
    # damped and named; a torque beyond the FR3's box (up to 2.5e3 N m here) is said, never "ok"
    over = bool(np.any(np.abs(tau - ctrl.problem.g) > robot.limits.tau_max))
    assert ctrl.backend.status == ("damped:tip+over_torque_limit" if over else "damped:tip")
    # undamped, the inverse of the rank-1 Λ⁻¹ gave 7e10 N m; damped, the torque is what the
    # remaining (well-conditioned, possibly low-mobility) tip direction asks for: at most 2.5e3 N m
    # over 300 random states at 0.3 rad/s
    assert np.abs(tau).max() < 1e4
    constraint = ctrl.problem.levels[0]
    ddq = _realized(ctrl, q, dq, tau)
    np.testing.assert_allclose(constraint.jacobian @ ddq + constraint.bias, constraint.acc_des, atol=1e-7)


@pytest.mark.parametrize("make", BACKENDS, ids=["numpy", "compiled"])
def test_a_task_with_more_rows_than_freedom_left_is_damped_least_squares(robot, make):
    """An elbow position (3 rows) below RCM + tip (5 of 7 joint directions) at the ready pose:
    rank-deficient; the levels above stay exact and the elbow error is reduced in least squares."""
    q = PANDA_READY_Q.copy()
    dq = np.zeros(robot.n)
    p_r, p_t, _ = tool_points(robot, q)
    rcm = RCM(FixedPoint(p_t + 0.5 * (p_r - p_t)))
    tip = TipTracking(FixedPoint(p_t))
    elbow = FramePosition("panda_link4", FixedPoint(np.array([-0.1, 0.05, 0.6])), kp=100.0, name="elbow")
    ctrl = Controller(robot, TaskStack([rcm, tip, elbow, NullSpaceImpedance()]), make())
    ctrl.reset(q)
    tau = ctrl.step(q, dq, 0.0)
    assert np.all(np.isfinite(tau)) and ctrl.backend.status == "damped:elbow"
    ddq = _realized(ctrl, q, dq, tau)
    for level in ctrl.problem.levels[:2]:
        np.testing.assert_allclose(level.jacobian @ ddq + level.bias, level.acc_des, atol=1e-8)
    third = ctrl.problem.levels[2]
    # least squares: the realized elbow acceleration moves toward the desired one
    miss_before = np.linalg.norm(third.jacobian @ _realized(ctrl, q, dq, ctrl.problem.M @ np.zeros(7) + ctrl.problem.h)
                                 + third.bias - third.acc_des)
    miss_after = np.linalg.norm(third.jacobian @ ddq + third.bias - third.acc_des)
    assert miss_after < miss_before


def test_the_paper_scenarios_are_never_damped():
    """Case d (α = 0.25, moving trocar: the tip level's smallest relative pivot) runs exactly: no
    level is flagged at any step, so the torque is the undamped law."""
    from rcmqp.app.experiments import base_scenario, case_scenario
    from rcmqp.app.session import simulate

    arrays, _ = simulate(case_scenario("d", base_scenario(3.0, turns=0.4)), None, False)
    assert set(arrays["status"].tolist()) == {"ok"}


def test_a_one_row_level_left_without_mobility_is_damped(robot):
    """An elbow height below RCM + tip at the ready pose: a 1×1 Λ⁻¹ of 1e-16 against 0.03
    unprojected (a pivot compared with itself would never fire). Damped, named, bounded."""
    q, dq = PANDA_READY_Q.copy(), np.zeros(robot.n)
    p_r, p_t, _ = tool_points(robot, q)
    elbow = FramePosition("panda_link4", FixedPoint(np.array([0.0, 0.0, 0.7])), kp=200.0, axes="z", name="elbow")
    stack = TaskStack([RCM(FixedPoint(p_t + 0.5 * (p_r - p_t))), TipTracking(FixedPoint(p_t)), elbow,
                       NullSpaceImpedance()])
    for make in BACKENDS:
        ctrl = Controller(robot, stack, make())
        ctrl.reset(q)
        tau = ctrl.step(q, dq, 0.0)
        assert ctrl.backend.status == "damped:elbow"
        assert np.abs(tau - ctrl.problem.g).max() < 50.0  # undamped: 1.2e4 N m
