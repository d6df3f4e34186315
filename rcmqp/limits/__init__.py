"""Limits of the arm: joint position, velocity, torque and torque rate."""

from rcmqp.limits.joint_limits import FR3_LIMITS, JointLimits

__all__ = ["FR3_LIMITS", "JointLimits"]
