"""The arm's limits as one :class:`JointLimits` (joint position, velocity, torque, torque rate; None: not limited),
taken by a stack (``limits=``) or a QP backend (``limits=``)."""

from rcmqp.limits.joint_limits import FR3_LIMITS, JointLimits
from rcmqp.limits.step import LimitState

__all__ = ["FR3_LIMITS", "JointLimits", "LimitState"]
