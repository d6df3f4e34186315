"""Position and speed bounds as acceleration bounds: the viability rule shared by joint and task-space
limits, written in ``ops`` (docs/math.md)."""

from __future__ import annotations

from typing import Any


def braking_speed(ops, distance: Any, a_brake: Any, dt: float, jerk: Any = None) -> Any:
    """The largest speed [unit/s] from which braking at a_brake (and jerk) in steps of dt stops within ``distance``."""
    c = _lag(a_brake, dt, jerk)
    return ops.sqrt(c * c + 2.0 * a_brake * distance) - c


def _lag(a_brake: Any, dt: float, jerk: Any) -> Any:
    """c of :func:`braking_speed` [unit/s]: a_b dt (+ a_b² / (2 j))."""
    c = a_brake * dt
    return c if jerk is None else c + a_brake * a_brake / (2.0 * jerk)


def position_speed_bounds(ops, x: Any, dx: Any, x_min: Any, x_max: Any, a_brake: Any, dt: float,
                          jerk: Any = None) -> tuple[Any, Any, Any, Any]:
    """(v_lo, v_hi, rate_lo, rate_hi): the viable next-step velocities for x_min ≤ x ≤ x_max (v_lo ≤ 0 ≤ v_hi, also
    past a bound) and their rates of change along the braking curve [unit/s²] (docs/math.md)."""
    d_hi = ops.maximum(x_max - x, 0.0)
    d_lo = ops.maximum(x - x_min, 0.0)
    b_hi = braking_speed(ops, d_hi, a_brake, dt, jerk)
    b_lo = braking_speed(ops, d_lo, a_brake, dt, jerk)
    c = _lag(a_brake, dt, jerk)
    rate_hi = -ops.maximum(dx, 0.0) * a_brake / (b_hi + c)
    rate_lo = ops.maximum(-dx, 0.0) * a_brake / (b_lo + c)
    return -ops.minimum(b_lo, d_lo / dt), ops.minimum(b_hi, d_hi / dt), rate_lo, rate_hi


def speed_cap_bounds(ops, dx: Any, v_min: Any, v_max: Any, a_brake: Any, dt: float) -> tuple[Any, Any]:
    """Viable next-step velocities for v_min ≤ ẋ ≤ v_max (v_min < 0 < v_max); a coordinate already faster is
    capped at its speed less a_b dt (slowed at a_b, not in one step, which would make the QP infeasible)."""
    recover = a_brake * dt
    return ops.minimum(v_min, dx + recover), ops.maximum(v_max, dx - recover)


def acceleration_bounds(ops, dx: Any, v_lo: Any, v_hi: Any, dt: float, jerk: Any = None, rate_lo: Any = 0.0,
                        rate_hi: Any = 0.0) -> tuple[Any, Any]:
    """Bounds on ẍ [unit/s²] that bring ẋ⁺ = ẋ + ẍ dt into [v_lo, v_hi]; rate_lo / rate_hi [unit/s²]: how fast
    v_lo / v_hi change (docs/math.md)."""
    lo = (v_lo - dx) / dt
    hi = (v_hi - dx) / dt
    if jerk is None:
        return lo, hi
    # discrete: accelerations a, a − j dt, a − 2 j dt, … reach zero after a² / (2j) + a dt / 2 of speed
    half = 0.5 * jerk * dt
    s_hi = ops.sqrt(half * half + 2.0 * jerk * ops.maximum(v_hi - dx, 0.0)) - half
    s_lo = ops.sqrt(half * half + 2.0 * jerk * ops.maximum(dx - v_lo, 0.0)) - half
    upper = ops.minimum(hi, ops.maximum(rate_hi + s_hi, lo))
    return ops.minimum(ops.maximum(lo, ops.minimum(rate_lo - s_lo, hi)), upper), upper


def viable_acceleration_bounds(ops, x: Any, dx: Any, x_min: Any, x_max: Any, v_max: Any, a_brake: Any,
                               dt: float, jerk: Any = None) -> tuple[Any, Any]:
    """Bounds on ẍ [unit/s²] that keep x in [x_min, x_max] with |ẋ| ≤ v_max, braking at a_brake [unit/s²] (and
    jerk [unit/s³], optional); never empty, and containing −ẋ/dt without a jerk."""
    p_lo, p_hi, r_lo, r_hi = position_speed_bounds(ops, x, dx, x_min, x_max, a_brake, dt, jerk)
    c_lo, c_hi = speed_cap_bounds(ops, dx, -v_max, v_max, a_brake, dt)
    return acceleration_bounds(ops, dx, ops.maximum(p_lo, c_lo), ops.minimum(p_hi, c_hi), dt, jerk,
                               ops.if_else(p_lo >= c_lo, r_lo, 0.0 * r_lo), ops.if_else(p_hi <= c_hi, r_hi, 0.0 * r_hi))
