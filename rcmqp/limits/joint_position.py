"""Joint position limits q_min ≤ q ≤ q_max, kept on a braking curve."""

from __future__ import annotations

from typing import Any

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.base import JointMotionLimit, LimitState, per_joint
from rcmqp.limits.viability import position_speed_bounds


class JointPositionLimit(JointMotionLimit):
    """q_min + margin ≤ q ≤ q_max − margin [rad]: each joint stays where it can still stop in time.

    Viable next-step velocities from :func:`~rcmqp.limits.viability.position_speed_bounds`, with
    the deceleration and jerk the torque and torque-rate limits leave (see
    :func:`rcmqp.limits.step.braking`).
    """

    name = "joint_position"

    def __init__(self, q_min, q_max, margin: float = 0.0) -> None:
        self.q_min = per_joint(self.name, "q_min", q_min, positive=False)
        self.q_max = per_joint(self.name, "q_max", q_max, len(self.q_min), positive=False)
        if any(self.q_min + 2 * margin >= self.q_max) or not margin >= 0:
            raise InvalidInputError(f"{self.name}: need q_min + 2·margin < q_max on every joint, margin ≥ 0 "
                                    f"(margin {margin} rad)")
        self.margin = float(margin)
        self.size = len(self.q_min)

    @classmethod
    def from_limits(cls, limits, **kwargs) -> JointPositionLimit:
        """From a :class:`~rcmqp.limits.joint_limits.JointLimits`."""
        return cls(limits.q_min, limits.q_max, **kwargs)

    def speed_bounds(self, ops, state: LimitState, brake_acc: Any, brake_jerk: Any) -> tuple[Any, Any]:
        return position_speed_bounds(ops, state.q, state.dq, self.q_min + self.margin, self.q_max - self.margin,
                                     brake_acc, state.dt, brake_jerk)
