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
