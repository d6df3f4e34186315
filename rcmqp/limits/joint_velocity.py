"""Joint velocity limits |q̇| ≤ q̇_max, as acceleration bounds."""

from __future__ import annotations

from typing import Any

from rcmqp.limits.base import JointMotionLimit, LimitState, per_joint
from rcmqp.limits.viability import speed_cap_bounds


class JointVelocityLimit(JointMotionLimit):
    """|q̇| ≤ dq_max [rad/s] on every joint, with the speed approached no faster than the torque
    rate allows (see :func:`~rcmqp.limits.viability.speed_acceleration_bounds`). A joint already
    faster (model mismatch) is slowed at the available deceleration, not in one step."""

    name = "joint_velocity"

    def __init__(self, dq_max) -> None:
        self.dq_max = per_joint(self.name, "dq_max", dq_max)
        self.size = len(self.dq_max)

    @classmethod
    def from_limits(cls, limits) -> JointVelocityLimit:
        return cls(limits.dq_max)

    def speed_bounds(self, ops, state: LimitState, brake_acc: Any, brake_jerk: Any) -> tuple[Any, Any]:
        lo, hi = speed_cap_bounds(ops, state.dq, -self.dq_max, self.dq_max, brake_acc, state.dt)
        return lo, hi, 0.0 * lo, 0.0 * hi
