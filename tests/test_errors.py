"""Bad input gets an exception naming the task, frame or parameter at fault."""

from __future__ import annotations

import numpy as np
import pytest

from rcmqp import Controller, RobotModel, TaskStack
from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.trajectory import FixedPoint, Spiral
from rcmqp.exceptions import FrameNotFoundError, InvalidInputError, TrocarNotOnShaftError
from rcmqp.model.description import panda_urdf_path
from rcmqp.tasks import RCM, NullSpaceImpedance, TipTracking
from tests.conftest import tool_points

Q = np.array([0.1, -0.6, 0.1, -2.2, 0.0, 1.7, 0.5])


def test_unknown_frame_lists_existing_frames(robot):
    stack = TaskStack([RCM(FixedPoint(np.zeros(3)), frame="no_such_frame"), TipTracking(FixedPoint(np.zeros(3)))])
    with pytest.raises(FrameNotFoundError, match="no_such_frame") as info:
        Controller(robot, stack)
    assert "tool_tip" in str(info.value) and "panda_link7" in str(info.value)


def test_unknown_flange_lists_links():
    with pytest.raises(FrameNotFoundError, match=r"panda_link99.*panda_link8"):
        RobotModel.from_urdf(panda_urdf_path(), "panda_link99")


def test_unknown_preset():
    with pytest.raises(InvalidInputError, match="fr3"):
        RobotModel.panda(preset="ur5")


@pytest.mark.parametrize(
    ("kp", "kd", "match"),
    [(0.0, None, "rcm: kp"), (-5.0, None, "rcm: kp"), ([1.0, 2.0, 3.0], None, r"shape \(2,\)"), (10.0, -1.0, "rcm: kd"),
     (np.nan, None, "rcm: kp")],
)
def test_non_positive_or_misshaped_gains(kp, kd, match):
    with pytest.raises(InvalidInputError, match=match):
        RCM(FixedPoint(np.zeros(3)), kp=kp, kd=kd)


def test_nullspace_gain_shape_checked_at_bind(robot):
    p_r, p_t, _ = tool_points(robot, Q)
    stack = TaskStack([RCM(FixedPoint(0.5 * (p_r + p_t))), TipTracking(FixedPoint(p_t)), NullSpaceImpedance(kp=[1, 2])])
    with pytest.raises(InvalidInputError, match=r"nullspace: kp .*shape \(7,\)"):
        Controller(robot, stack)


def test_wrong_state_shapes(robot):
    p_r, p_t, _ = tool_points(robot, Q)
    ctrl = Controller(robot, TaskStack([RCM(FixedPoint(0.5 * (p_r + p_t))), TipTracking(FixedPoint(p_t))]))
    with pytest.raises(InvalidInputError, match=r"shape \(7,\)"):
        ctrl.step(np.zeros(6), np.zeros(7), 0.0)
    with pytest.raises(InvalidInputError, match="q0"):
        ctrl.reset(np.zeros(3))
    with pytest.raises(InvalidInputError, match=r"Spiral\.start"):
        Spiral(np.zeros(2))


def test_stack_structure_errors():
    tip = TipTracking(FixedPoint(np.zeros(3)))
    with pytest.raises(InvalidInputError, match="must come last"):
        TaskStack([NullSpaceImpedance(), tip])
    with pytest.raises(InvalidInputError, match="not a task"):
        TaskStack([tip, "rcm"])
    with pytest.raises(InvalidInputError, match="unique"):
        TaskStack([tip, TipTracking(FixedPoint(np.zeros(3)))])


def test_trocar_not_near_shaft_is_rejected():
    scenario = SpiralScenario(duration=1.0)
    robot = scenario.robot()
    far = scenario.trocar_center(robot) + np.array([0.05, 0.0, 0.0])
    scenario.trocar = lambda _robot: FixedPoint(far)
    with pytest.raises(TrocarNotOnShaftError, match=r"rcm: trocar .* mm off the shaft"):
        scenario.build()


@pytest.mark.parametrize("alpha", [0.0, 1.0, 1.5])
def test_alpha_out_of_range(alpha):
    with pytest.raises(InvalidInputError, match="alpha"):
        SpiralScenario(alpha=alpha)
