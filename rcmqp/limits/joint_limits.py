"""Joint, velocity, torque and torque-rate limits, with the FR3 preset."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rcmqp.exceptions import InvalidInputError


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits of an arm: q_min, q_max [rad]; dq_max [rad/s]; tau_max [N m] (symmetric); tau_rate_max
    [N m/s]."""

    q_min: np.ndarray
    q_max: np.ndarray
    dq_max: np.ndarray
    tau_max: np.ndarray
    tau_rate_max: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.q_min)
        for name in ("q_min", "q_max", "dq_max", "tau_max", "tau_rate_max"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != (n,):
                raise InvalidInputError(f"JointLimits.{name} must have shape ({n},), got {value.shape}")
            object.__setattr__(self, name, value)
        if np.any(self.q_min >= self.q_max):
            raise InvalidInputError("JointLimits: q_min must be below q_max on every joint")
        for name in ("dq_max", "tau_max", "tau_rate_max"):
            if np.any(getattr(self, name) <= 0):
                raise InvalidInputError(f"JointLimits.{name} must be positive on every joint")

    @property
    def n(self) -> int:
        return len(self.q_min)

    def scaled_torque(self, factor: float) -> JointLimits:
        """The same limits with tau_max multiplied by ``factor`` (> 0)."""
        if not factor > 0:
            raise InvalidInputError(f"torque limit scale must be positive, got {factor}")
        return JointLimits(self.q_min, self.q_max, self.dq_max, self.tau_max * factor, self.tau_rate_max)


FR3_LIMITS = JointLimits(
    q_min=np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159]),
    q_max=np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159]),
    dq_max=np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]),
    tau_max=np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]),
    tau_rate_max=np.full(7, 1000.0),
)
"""Franka Research 3 limits (Franka's published control parameters)."""
