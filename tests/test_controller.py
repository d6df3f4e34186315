"""The controller's checked entry points refuse states a run cannot have: time going back without a reset,
a configuration beyond the joint limits (more than the stated tolerance), non-finite values."""

from __future__ import annotations

import numpy as np
import pytest

from rcmqp import ClosedForm, Controller, TaskStack
from rcmqp.app.trajectory import FixedPoint
from rcmqp.exceptions import InvalidInputError
from rcmqp.model.robot import PANDA_READY_Q
from rcmqp.runtime.controller import JOINT_LIMIT_TOLERANCE
from rcmqp.tasks import RCM, NullSpaceImpedance, TipTracking
from tests.conftest import tool_points


@pytest.fixture
def controller(robot) -> Controller:
    p_r, p_t, _ = tool_points(robot, PANDA_READY_Q)
    stack = TaskStack([RCM(FixedPoint(p_t + 0.5 * (p_r - p_t))), TipTracking(FixedPoint(p_t)), NullSpaceImpedance()])
    ctrl = Controller(robot, stack, ClosedForm())
    ctrl.reset(PANDA_READY_Q)
    return ctrl


def test_time_may_not_go_back_without_a_reset(controller):
    call = controller.command
    q, dq = PANDA_READY_Q.copy(), np.zeros(7)
    call(q, dq, 0.5)
    call(q, dq, 0.5)  # the same time again is a repeat, not a step back
    with pytest.raises(InvalidInputError, match=r"t = 0.499 s is before the previous step's t = 0.5 s"):
        call(q, dq, 0.499)
    controller.reset(PANDA_READY_Q)
    call(q, dq, 0.0)  # a new run
    call(q, dq, 0.499, check=False)  # a trusted caller checks for itself
    controller.step(q, dq, 0.1)  # analysis: any state at any time


def test_a_configuration_beyond_the_joint_limits_is_refused_naming_the_joint(controller, robot):
    dq = np.zeros(7)
    q = PANDA_READY_Q.copy()
    q[3] = robot.limits.q_max[3] + 0.9 * JOINT_LIMIT_TOLERANCE  # on the limit, within the tolerance
    controller.command(q, dq, 0.0)
    q[3] = robot.limits.q_max[3] + 2.0 * JOINT_LIMIT_TOLERANCE
    with pytest.raises(InvalidInputError, match=r"q\[3\] \(panda_joint4\) = .* outside its limits"):
        controller.command(q, dq, 0.001)
    q = PANDA_READY_Q.copy()
    q[0] = 1e6
    with pytest.raises(InvalidInputError, match=r"q\[0\] \(panda_joint1\) = 1000000.0 rad"):
        controller.step(q, dq, 0.002)
    with pytest.raises(InvalidInputError):
        controller.step(PANDA_READY_Q.copy(), np.full(7, np.nan), 0.003)
