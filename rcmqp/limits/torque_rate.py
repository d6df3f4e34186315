"""Torque-rate limits on the command τ − g, the quantity a Franka arm rate-limits."""

from __future__ import annotations

from typing import Any

from rcmqp.limits.base import ActuatorLimit, LimitState, per_joint

NO_BOUND = 1e9
"""Half-width [N m] of the rate box on a step without a previous command (stands for unbounded)."""

ROUNDING_MARGIN = 1e-9
"""Relative shrink of the rate box, so that the rounding of τ − g never puts a command a few ulp
outside the robot's own rate box (the safety layer would then change it)."""


class TorqueRateLimit(ActuatorLimit):
    """|c_k − c_{k−1}| ≤ tau_rate_max · dt [N m] on the command c = τ − g (the robot adds g itself,
    and it rate-limits c, as :class:`~rcmqp.runtime.safety.SafetyLayer` does), i.e.
    τ ∈ g + c_{k−1} ± tau_rate_max · dt. tau_rate_max [N m/s] per joint."""

    name = "torque_rate"

    def __init__(self, tau_rate_max) -> None:
        self.tau_rate_max = per_joint(self.name, "tau_rate_max", tau_rate_max)
        self.size = len(self.tau_rate_max)

    @classmethod
    def from_limits(cls, limits) -> TorqueRateLimit:
        return cls(limits.tau_rate_max)

    def torque_bounds(self, ops, state: LimitState) -> tuple[Any, Any]:
        step = ops.if_else(state.rate_on > 0, self.tau_rate_max * (state.dt * (1.0 - ROUNDING_MARGIN)),
                           NO_BOUND + 0.0 * self.tau_rate_max)
        centre = state.g + state.command_prev
        return centre - step, centre + step
