"""The limit objects: joint motion limits (joint position, velocity: viable next-step velocities) and the torque and
torque-rate limits (torque bounds), written in ``ops``."""

from __future__ import annotations

from abc import abstractmethod
from typing import Any, NamedTuple

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.viability import position_speed_bounds, speed_cap_bounds

NO_BOUND = 1e9
"""Half-width [N m] of the rate box on a step without a previous command (stands for unbounded)."""

ROUNDING_MARGIN = 1e-9
"""Relative shrink of the rate box, so that the rounding of τ − g never puts a command a few ulp
outside the robot's own rate box (the safety layer would then change it)."""


class LimitState(NamedTuple):
    """What a limit reads at one step (numpy or SX): q [rad], dq [rad/s], M, Minv, h = C q̇ + g, g [N m], the
    previous command τ − g [N m] (zero after a reset), rate_on (1 if the rate bound applies), dt [s]."""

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
    """A validated per-joint (or per-row) float array (a scalar is broadcast when ``n`` is given)."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0 and n is not None:
        arr = np.full(n, float(arr))
    if arr.ndim != 1 or (n is not None and arr.shape != (n,)):
        raise InvalidInputError(f"{owner}: {which} must have shape ({n},), got {arr.shape}")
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
        """(v_lo, v_hi, rate_lo, rate_hi): the viable joint velocities v_lo ≤ 0 ≤ v_hi [rad/s] after this step and
        how fast they move [rad/s²], given the deceleration brake_acc [rad/s²] and jerk brake_jerk [rad/s³]
        per joint the actuators can be relied on for (None: unlimited)."""


class JointPositionLimit(JointMotionLimit):
    """q_min + margin ≤ q ≤ q_max − margin [rad]: each joint stays where it can still stop in time, braking
    at the deceleration and jerk the torque and torque-rate limits leave (:func:`rcmqp.limits.step.braking`)."""

    name = "joint_position"

    def __init__(self, q_min, q_max, margin: float = 0.0) -> None:
        self.q_min = per_joint(self.name, "q_min", q_min, positive=False)
        self.q_max = per_joint(self.name, "q_max", q_max, len(self.q_min), positive=False)
        if any(self.q_min + 2 * margin >= self.q_max) or not margin >= 0:
            raise InvalidInputError(f"{self.name}: need q_min + 2·margin < q_max on every joint, margin ≥ 0 "
                                    f"(margin {margin} rad)")
        self.margin = float(margin)
        self.size = len(self.q_min)

    def speed_bounds(self, ops, state: LimitState, brake_acc: Any, brake_jerk: Any) -> tuple[Any, Any]:
        return position_speed_bounds(ops, state.q, state.dq, self.q_min + self.margin, self.q_max - self.margin,
                                     brake_acc, state.dt, brake_jerk)


class JointVelocityLimit(JointMotionLimit):
    """|q̇| ≤ dq_max [rad/s] on every joint; a joint already faster (model mismatch) is slowed at the
    available deceleration, not in one step."""

    name = "joint_velocity"

    def __init__(self, dq_max) -> None:
        self.dq_max = per_joint(self.name, "dq_max", dq_max)
        self.size = len(self.dq_max)

    def speed_bounds(self, ops, state: LimitState, brake_acc: Any, brake_jerk: Any) -> tuple[Any, Any]:
        lo, hi = speed_cap_bounds(ops, state.dq, -self.dq_max, self.dq_max, brake_acc, state.dt)
        return lo, hi, 0.0 * lo, 0.0 * hi


class TorqueLimit(Limit):
    """|τ_j| ≤ tau_max_j [N m] on the full joint torque, gravity included (what the joint's drive delivers)."""

    name = "torque"

    def __init__(self, tau_max) -> None:
        self.tau_max = per_joint(self.name, "tau_max", tau_max)
        self.size = len(self.tau_max)

    def torque_bounds(self, ops, state: LimitState) -> tuple[Any, Any]:
        """(lower, upper) on the full joint torque τ [N m]."""
        return -self.tau_max, self.tau_max + 0.0 * state.h


class TorqueRateLimit(Limit):
    """|c_k − c_{k−1}| ≤ tau_rate_max · dt [N m] on the command c = τ − g (what a Franka arm rate-limits,
    as :class:`~rcmqp.runtime.safety.SafetyLayer` does); tau_rate_max [N m/s] per joint."""

    name = "torque_rate"

    def __init__(self, tau_rate_max) -> None:
        self.tau_rate_max = per_joint(self.name, "tau_rate_max", tau_rate_max)
        self.size = len(self.tau_rate_max)

    def torque_bounds(self, ops, state: LimitState) -> tuple[Any, Any]:
        """(lower, upper) on the full joint torque τ [N m]: the rate box around the previous command plus g."""
        step = ops.if_else(state.rate_on > 0, self.tau_rate_max * (state.dt * (1.0 - ROUNDING_MARGIN)),
                           NO_BOUND + 0.0 * self.tau_rate_max)
        centre = state.g + state.command_prev
        return centre - step, centre + step
