"""Limits of the arm: joint position, joint velocity, torque and torque rate, one object each; pass a list of
them (``default_limits(robot.limits)``: all four) to a stack (``limits=``) or a QP backend (``limits=``)."""

from rcmqp.limits.base import (
    JointMotionLimit,
    JointPositionLimit,
    JointVelocityLimit,
    Limit,
    LimitState,
    TorqueLimit,
    TorqueRateLimit,
)
from rcmqp.limits.joint_limits import FR3_LIMITS, JointLimits


def default_limits(limits: JointLimits) -> list[Limit]:
    """Position, velocity, torque and torque-rate limit objects of a :class:`JointLimits`."""
    return [JointPositionLimit(limits.q_min, limits.q_max), JointVelocityLimit(limits.dq_max),
            TorqueLimit(limits.tau_max), TorqueRateLimit(limits.tau_rate_max)]


__all__ = ["FR3_LIMITS", "JointLimits", "JointMotionLimit", "JointPositionLimit",
           "JointVelocityLimit", "Limit", "LimitState", "TorqueLimit", "TorqueRateLimit", "default_limits"]
