"""Joint torque limits |τ| ≤ τ_max (the full torque, gravity included)."""

from __future__ import annotations

from typing import Any

from rcmqp.limits.base import ActuatorLimit, LimitState, per_joint


class TorqueLimit(ActuatorLimit):
    """|τ_j| ≤ tau_max_j [N m] on the full joint torque (what the joint's drive delivers)."""

    name = "torque"

    def __init__(self, tau_max) -> None:
        self.tau_max = per_joint(self.name, "tau_max", tau_max)
        self.size = len(self.tau_max)

    @classmethod
    def from_limits(cls, limits) -> TorqueLimit:
        return cls(limits.tau_max)

    def torque_bounds(self, ops, state: LimitState) -> tuple[Any, Any]:
        return -self.tau_max, self.tau_max + 0.0 * state.h

    def braking_acceleration(self, ops, state: LimitState) -> Any:
        """Deceleration [rad/s²] each joint gets from its own torque margin over h, the other joints
        holding theirs: (M⁻¹)_jj (τ_max,j − |h_j|), ≥ 0."""
        return ops.maximum(self.tau_max - ops.abs(state.h), 0.0) * _diagonal(ops, state.Minv)


def _diagonal(ops, matrix: Any) -> Any:
    return ops.concat([matrix[j, j : j + 1] for j in range(matrix.shape[0])]) if ops.is_symbolic \
        else matrix.diagonal()
