"""One step's limit data of a :class:`~rcmqp.limits.joint_limits.JointLimits` written once in ``ops`` (numpy, or
casadi SX when traced); docs/backends.md, "The limit data in detail"."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from rcmqp.formulation.ops import CASADI
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.limits.viability import acceleration_bounds, position_speed_bounds, speed_cap_bounds

BIG = 1e9
"""Stands for "unbounded" in bounds handed to solvers (finite: some solvers reject inf), e.g. the half-width [N m] of
the rate box on a step without a previous command."""

ROUNDING_MARGIN = 1e-9
"""Relative shrink of the rate box, so that rounding never puts τ − g a few ulp outside the robot's own."""


class LimitState(NamedTuple):
    """What the limits read at one step (numpy or SX): q [rad], dq [rad/s], M, Minv, h = C q̇ + g, g [N m], the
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


def single_joint_capacity(ops, M: Any, margin: Any) -> Any:
    """Per joint j, the largest |q̈_j| [rad/s²] (or its rate) one joint alone can be given, the others held,
    without any joint's torque changing by more than ``margin``: a_j = min_k margin_k / |M_kj|."""
    if not ops.is_symbolic:
        return (margin[:, None] / ops.maximum(ops.abs(M), 1e-12)).min(axis=0)
    return ops.concat([ca.mmin(margin / ops.maximum(ops.abs(M[:, j]), 1e-12)) for j in range(M.shape[0])])


def braking(ops, limits: JointLimits, state: LimitState, fraction: float, brake_acc: Any,
            brake_acc_min: float) -> tuple[Any, Any]:
    """Deceleration [rad/s²] and jerk [rad/s³] (None without a rate limit) per joint the braking curves may count
    on: ``fraction`` of the :func:`single_joint_capacity` of the torque margin and rate; docs/backends.md."""
    if limits.tau_max is None:
        acc = brake_acc + 0.0 * state.dq
    else:
        margin = ops.maximum(limits.tau_max - ops.abs(state.h), 0.0)
        acc = ops.maximum(fraction * single_joint_capacity(ops, state.M, margin), brake_acc_min)
    rate = limits.tau_rate_max
    return acc, None if rate is None else fraction * single_joint_capacity(ops, state.M, rate + 0.0 * state.dq)


def joint_acceleration_bounds(ops, limits: JointLimits, state: LimitState, brake_acc: Any,
                              brake_jerk: Any) -> tuple[Any, Any]:
    """Bounds on q̈ [rad/s²] from the joint position and velocity limits, their viable next-step velocities
    intersected (never empty: :func:`~rcmqp.limits.viability.acceleration_bounds`); ±BIG without either limit."""
    if not limits.has_motion_limits:
        return -BIG + 0.0 * state.dq, BIG + 0.0 * state.dq
    speeds = []
    if limits.q_min is not None:
        speeds.append(position_speed_bounds(ops, state.q, state.dq, limits.q_min + limits.margin,
                                            limits.q_max - limits.margin, brake_acc, state.dt, brake_jerk))
    if limits.dq_max is not None:  # a joint already faster (model mismatch) is slowed at brake_acc, not in one step
        lo, hi = speed_cap_bounds(ops, state.dq, -limits.dq_max, limits.dq_max, brake_acc, state.dt)
        speeds.append((lo, hi, 0.0 * lo, 0.0 * hi))
    (v_lo, v_hi, r_lo, r_hi), *others = speeds
    for lo, hi, rate_lo, rate_hi in others:  # the tighter bound and its rate
        r_lo, r_hi = ops.if_else(lo > v_lo, rate_lo, r_lo), ops.if_else(hi < v_hi, rate_hi, r_hi)
        v_lo, v_hi = ops.maximum(v_lo, lo), ops.minimum(v_hi, hi)
    return acceleration_bounds(ops, state.dq, v_lo, v_hi, state.dt, brake_jerk, r_lo, r_hi)


def torque_box(ops, limits: JointLimits, state: LimitState) -> tuple[Any, Any]:
    """(τ_lo, τ_hi) [N m]: |τ| ≤ tau_max ∩ the rate box |τ − g − c_prev| ≤ tau_rate_max dt, the rate box clipped
    into the torque limit where they do not meet (so the box is never empty and never leaves the torque limit)."""
    zero = 0.0 * state.h
    if limits.tau_max is not None:
        lo, hi = -limits.tau_max, limits.tau_max + zero
    else:
        lo, hi = zero - BIG, zero + BIG
    if limits.tau_rate_max is not None:
        step = ops.if_else(state.rate_on > 0, limits.tau_rate_max * (state.dt * (1.0 - ROUNDING_MARGIN)),
                           BIG + 0.0 * limits.tau_rate_max)
        centre = state.g + state.command_prev
        r_lo, r_hi = centre - step, centre + step
        lo, hi = ops.minimum(ops.maximum(r_lo, lo), hi), ops.maximum(ops.minimum(r_hi, hi), lo)
    return lo, hi


def braking_torque(ops, state: LimitState, acc_lo: Any, acc_hi: Any, tau_lo: Any, tau_hi: Any) -> tuple[Any, Any]:
    """(τ_b, q̈_b): τ_b = clip(h + M q̈_t, τ_lo, τ_hi) [N m], q̈_b = M⁻¹ (τ_b − h), q̈_t the previous torque's
    acceleration (zero without one) clipped into [acc_lo, acc_hi] (docs/backends.md)."""
    previous = state.rate_on * (state.Minv @ (state.g + state.command_prev - state.h))
    target = ops.minimum(ops.maximum(previous, acc_lo), acc_hi)
    tau_b = ops.minimum(ops.maximum(state.h + state.M @ target, tau_lo), tau_hi)
    return tau_b, state.Minv @ (tau_b - state.h)


ROUNDING = 1e-9
"""Relative room [1] around q̈_b in :func:`compatible_acceleration_bounds`, so τ_b keeps the rows despite rounding."""


def compatible_acceleration_bounds(ops, acc_lo: Any, acc_hi: Any, qdd_b: Any) -> tuple[Any, Any]:
    """The joint acceleration bounds [rad/s²] widened, only where needed, to contain q̈_b of
    :func:`braking_torque` (with :data:`ROUNDING` of room): the rows and the torque box are never infeasible."""
    room = ROUNDING * (1.0 + ops.abs(qdd_b))
    return ops.minimum(acc_lo, qdd_b - room), ops.maximum(acc_hi, qdd_b + room)


class StepLimits(NamedTuple):
    """One step's limit data (numpy or SX): the joint rows' bounds on q̈ [rad/s²] (widened where needed), the
    torque ∩ rate box [N m], the braking torque τ_b [N m] and ``widened`` (> 0 if the rows were widened)."""

    acc_lo: Any
    acc_hi: Any
    tau_lo: Any
    tau_hi: Any
    tau_brake: Any
    widened: Any


def step_limits(ops, limits: JointLimits, state: LimitState, fraction: Any, brake_acc: Any,
                brake_acc_min: Any) -> StepLimits:
    """Every limit's data of one step: :func:`braking`, :func:`joint_acceleration_bounds`, :func:`torque_box`
    and the rows made compatible with the box (±BIG without motion limits)."""
    acc_lo, acc_hi = joint_acceleration_bounds(
        ops, limits, state, *braking(ops, limits, state, fraction, brake_acc, brake_acc_min))
    tau_lo, tau_hi = torque_box(ops, limits, state)
    tau_b, qdd_b = braking_torque(ops, state, acc_lo, acc_hi, tau_lo, tau_hi)
    if not limits.has_motion_limits:
        return StepLimits(acc_lo, acc_hi, tau_lo, tau_hi, tau_b, 0.0 * ops.dot(qdd_b, qdd_b))
    wide_lo, wide_hi = compatible_acceleration_bounds(ops, acc_lo, acc_hi, qdd_b)
    tol = 1e-6 * (1.0 + ops.abs(acc_lo) + ops.abs(acc_hi))  # round-off allowance: M⁻¹ M = I to ~cond(M) ε
    amount = ops.maximum(ops.maximum(acc_lo - wide_lo - tol, wide_hi - acc_hi - tol), 0.0)
    return StepLimits(wide_lo, wide_hi, tau_lo, tau_hi, tau_b, ops.dot(amount, 1.0 + 0.0 * amount))


def fallback_torque(ops, state: LimitState, tau: Any, limits: StepLimits) -> Any:
    """τ_b + α (τ − τ_b) [N m] with the largest α ∈ [0, 1] keeping the joint rows and the box: the torque
    of a step without a QP answer, as far towards ``tau`` (e.g. the closed form's; if not finite, the previous
    command's g + c_prev) as the limits allow."""
    finite = ops.dot(ops.abs(tau), 1.0 + 0.0 * tau) < math.inf  # NaN and ±inf reach a sum of magnitudes
    change = ops.if_else(finite, tau, state.g + state.command_prev) - limits.tau_brake
    alpha = ops.minimum(ops.min_entry(_room_along(ops, limits.tau_brake, change, limits.tau_lo, limits.tau_hi)),
                        ops.min_entry(_room_along(ops, state.Minv @ (limits.tau_brake - state.h), state.Minv @ change,
                                                  limits.acc_lo, limits.acc_hi)))
    return limits.tau_brake + ops.maximum(ops.minimum(alpha, 1.0), 0.0) * change


def _room_along(ops, value: Any, change: Any, lo: Any, hi: Any) -> Any:
    """Per element the largest α with lo ≤ value + α change ≤ hi (≥ 1 where the change is ~0)."""
    tiny = 1e-12 * (1.0 + ops.abs(value))
    safe = ops.if_else(ops.abs(change) > tiny, change, 1.0 + 0.0 * change)
    return ops.if_else(change > tiny, (hi - value) / safe, ops.if_else(change < -tiny, (lo - value) / safe,
                                                                     1.0 + 0.0 * change))


class CompiledStepLimits:
    """:func:`step_limits` of one set of limits traced into a casadi Function (the numpy QP's evaluator)."""

    def __init__(self, limits: JointLimits, n: int) -> None:
        sym = ca.SX.sym
        q, dq, h, g, previous = (sym(name, n) for name in ("q", "dq", "h", "g", "previous"))
        mass, minv = sym("M", n, n), sym("Minv", n, n)
        params = sym("params", 5)  # rate_on, dt, brake fraction, brake acc, least brake acc
        state = LimitState(q, dq, mass, minv, h, g, previous, params[0], params[1])
        out = step_limits(CASADI, limits, state, params[2], params[3], params[4])
        self._fn = ca.Function("rcmqp_step_limits", [q, dq, mass, minv, h, g, previous, params],
                               [ca.vertcat(*out)])
        self._inputs = [np.zeros(n), np.zeros(n), np.zeros((n, n)), np.zeros((n, n)), np.zeros(n), np.zeros(n),
                        np.zeros(n), np.zeros(5)]
        self._out = np.zeros(5 * n + 1)
        self._buffer, self._call = self._fn.buffer()  # keep the Function referenced: the buffer uses it
        for i, arr in enumerate(self._inputs):
            self._buffer.set_arg(i, memoryview(arr))
        self._buffer.set_res(0, memoryview(self._out))
        o = self._out
        self.limits = StepLimits(o[:n], o[n:2 * n], o[2 * n:3 * n], o[3 * n:4 * n], o[4 * n:5 * n], o[5 * n:])

    def evaluate(self, state: LimitState, fraction: float, brake_acc: float, brake_acc_min: float) -> StepLimits:
        """The step's :class:`StepLimits` (views, overwritten by the next call) from a numpy state."""
        values = (state.q, state.dq, state.M.T, state.Minv.T, state.h, state.g, state.command_prev,  # M, M⁻¹: casadi
                  (state.rate_on, state.dt, fraction, brake_acc, brake_acc_min))  # reads column-major memory
        for arr, value in zip(self._inputs, values, strict=True):
            arr[...] = value
        self._call()
        return self.limits
