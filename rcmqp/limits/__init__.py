"""Limits of the arm: joint position, joint velocity, torque and torque rate, one object each.

``default_limits(robot.limits)`` gives all four; pass a list of them to a stack
(``TaskStack([...], limits=[...])``) or to a QP backend (``limits=``).
"""

from rcmqp.limits.base import ActuatorLimit, JointMotionLimit, Limit, LimitState
from rcmqp.limits.joint_limits import FR3_LIMITS, JointLimits
from rcmqp.limits.joint_position import JointPositionLimit
from rcmqp.limits.joint_velocity import JointVelocityLimit
from rcmqp.limits.torque import TorqueLimit
from rcmqp.limits.torque_rate import TorqueRateLimit


def default_limits(limits: JointLimits) -> list[Limit]:
    """Position, velocity, torque and torque-rate limit objects of a :class:`JointLimits`."""
    return [JointPositionLimit.from_limits(limits), JointVelocityLimit.from_limits(limits),
            TorqueLimit.from_limits(limits), TorqueRateLimit.from_limits(limits)]


__all__ = ["FR3_LIMITS", "ActuatorLimit", "JointLimits", "JointMotionLimit", "JointPositionLimit",
           "JointVelocityLimit", "Limit", "LimitState", "TorqueLimit", "TorqueRateLimit", "default_limits"]
