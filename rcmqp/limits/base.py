"""The common base of the limit objects: joint motion limits (viable next-step velocities) and actuator
limits (torque bounds and the braking they leave), written in ``ops``."""

from __future__ import annotations

from abc import abstractmethod
from typing import Any, NamedTuple

import numpy as np

from rcmqp.exceptions import InvalidInputError


class LimitState(NamedTuple):
    """The quantities of one control step a limit reads (numpy arrays or SX).

    q [rad], dq [rad/s]; M, Minv (n, n); h = C q̇ + g and g [N m]; command_prev: the previous
    command τ − g [N m] (what the robot rate-limits; zero after a reset); rate_on: 1 if the rate
    bound applies this step, 0 if not (e.g. a reset without a previous command); dt [s].
    """

    q: Any
    dq: Any
    M: Any
    Minv: Any
    h: Any
    g: Any
    command_prev: Any
    rate_on: Any
    dt: float


def per_joint(owner: str, which: str, value, n: int | None = None, positive: bool = True) -> np.ndarray:
    """A validated per-joint float array (a scalar is broadcast when ``n`` is given)."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0 and n is not None:
        arr = np.full(n, float(arr))
    if arr.ndim != 1 or (n is not None and arr.shape != (n,)):
        raise InvalidInputError(f"{owner}: {which} must be a per-joint vector of shape ({n},), got {arr.shape}")
    if not np.all(np.isfinite(arr)) or (positive and np.any(arr <= 0)):
        raise InvalidInputError(f"{owner}: {which} must be {'positive and ' if positive else ''}finite, got {value}")
    return arr


class Limit:
    """A per-joint limit of the arm (size: its number of joints)."""

    name: str = "limit"
    size: int = 0

    def check(self, n: int) -> None:
        """Raise if this limit does not fit a robot with ``n`` joints."""
        if self.size != n:
            raise InvalidInputError(f"{self.name}: limit for {self.size} joints, the robot has {n}")


class JointMotionLimit(Limit):
    """A limit on the joint state, kept through the viable next-step joint velocities."""

    @abstractmethod
    def speed_bounds(self, ops, state: LimitState, brake_acc: Any, brake_jerk: Any) -> tuple[Any, Any]:
        """(v_lo, v_hi, rate_lo, rate_hi): v_lo ≤ 0 ≤ v_hi [rad/s] the viable joint velocities after
        this step, rate_* [rad/s²] how fast they move as the joint moves; brake_acc [rad/s²] and
        brake_jerk [rad/s³] per joint: the deceleration and its rate of change the actuators can be
        relied on for (brake_jerk None: unlimited)."""


class ActuatorLimit(Limit):
    """A limit on the joint torque, kept by a box on τ [N m]."""

    @abstractmethod
    def torque_bounds(self, ops, state: LimitState) -> tuple[Any, Any]:
        """(lower, upper) on the full joint torque τ [N m]."""
