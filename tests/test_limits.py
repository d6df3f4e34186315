"""Joint limits: validation, the FR3 preset, torque scaling."""

from __future__ import annotations

import numpy as np
import pytest

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.joint_limits import FR3_LIMITS, JointLimits


def test_fr3_preset_values():
    assert FR3_LIMITS.n == 7
    assert FR3_LIMITS.tau_max.tolist() == [87, 87, 87, 87, 12, 12, 12]
    assert FR3_LIMITS.q_max[3] == pytest.approx(-0.1518)
    assert np.all(FR3_LIMITS.tau_rate_max == 1000.0)


def test_scaled_torque_keeps_the_rest():
    half = FR3_LIMITS.scaled_torque(0.5)
    np.testing.assert_allclose(half.tau_max, FR3_LIMITS.tau_max / 2)
    np.testing.assert_array_equal(half.q_min, FR3_LIMITS.q_min)
    with pytest.raises(InvalidInputError, match="scale"):
        FR3_LIMITS.scaled_torque(0.0)


@pytest.mark.parametrize(
    ("change", "match"),
    [({"q_min": np.ones(2)}, "q_min must be below"), ({"dq_max": np.array([1.0, -1.0])}, "dq_max"),
     ({"tau_max": np.ones(3)}, r"tau_max must have shape \(2,\)")],
)
def test_invalid_limits(change, match):
    kwargs = {"q_min": -np.ones(2), "q_max": np.ones(2), "dq_max": np.ones(2), "tau_max": np.ones(2),
              "tau_rate_max": np.ones(2)} | change
    with pytest.raises(InvalidInputError, match=match):
        JointLimits(**kwargs)


def test_limit_objects_validate_and_sort():
    from rcmqp.limits import JointPositionLimit, TorqueLimit, default_limits
    from rcmqp.limits.step import sort_limits

    with pytest.raises(InvalidInputError, match="tau_max"):
        TorqueLimit([1.0, -1.0])
    with pytest.raises(InvalidInputError, match="margin"):
        JointPositionLimit([-1.0, -1.0], [1.0, 1.0], margin=1.0)
    with pytest.raises(InvalidInputError, match="at most one TorqueLimit"):
        sort_limits([TorqueLimit(np.ones(7)), TorqueLimit(np.ones(7))], 7)
    with pytest.raises(InvalidInputError, match="torque: limit for 2 joints, the robot has 7"):
        sort_limits([TorqueLimit(np.ones(2))], 7)
    sorted_limits = sort_limits(default_limits(FR3_LIMITS), 7)
    assert len(sorted_limits.motion) == 2 and sorted_limits.torque is not None and sorted_limits.rate is not None


def test_backend_takes_the_stack_limits():
    """A QP backend without limits of its own uses the stack's (here only a torque limit), else all
    four of the robot's."""
    from rcmqp import RCM, Controller, NullSpaceImpedance, RobotModel, TaskStack, TipTracking
    from rcmqp.app.trajectory import FixedPoint
    from rcmqp.limits import TorqueLimit
    from rcmqp.solvers.registry import make_backend

    robot = RobotModel.panda()
    stack = TaskStack([RCM(FixedPoint([0.5, 0.0, 0.3])), TipTracking(FixedPoint([0.5, 0.0, 0.2])),
                       NullSpaceImpedance()], limits=[TorqueLimit(np.full(7, 5.0))])
    be = make_backend("qp", solver="daqp")
    Controller(robot, stack, be)
    assert [type(lim).__name__ for lim in be.form.limits] == ["TorqueLimit"]
    be2 = make_backend("qp", solver="daqp")
    Controller(robot, TaskStack([RCM(FixedPoint([0.5, 0.0, 0.3])), NullSpaceImpedance()]), be2)
    assert len(be2.form.limits) == 4
