"""Position bounds as acceleration bounds: the viability rule shared by joint and task-space limits."""

from __future__ import annotations

from typing import Any


def viable_acceleration_bounds(ops, x: Any, dx: Any, x_min: Any, x_max: Any, v_max: Any, a_brake: Any,
                               dt: float) -> tuple[Any, Any]:
    """Bounds on ẍ [unit/s²] that keep x in [x_min, x_max] with |ẋ| ≤ v_max.

    One-step look-ahead on a braking curve: with d_hi = max(x_max − x, 0), d_lo = max(x − x_min, 0)
    the distances to the bounds, the next velocity ẋ⁺ = ẋ + ẍ dt must satisfy −v_dn ≤ ẋ⁺ ≤ v_up with

        v_up = min(cap_up, sqrt(2 a_b d_hi), d_hi / dt),  v_dn = min(cap_dn, sqrt(2 a_b d_lo), d_lo / dt):

    the speed cap, the speed from which braking at a_b stops at the bound, and no crossing within
    one step. The cap is v_max, or for a coordinate already faster than that (model mismatch), its
    speed reduced by a_b dt, so an over-speed is removed at a_b rather than in one step. The
    interval always contains the stop-now acceleration −ẋ/dt, so it is never empty.
    """
    d_hi = ops.maximum(x_max - x, 0.0)
    d_lo = ops.maximum(x - x_min, 0.0)
    recover = a_brake * dt
    cap_up = ops.maximum(v_max, dx - recover)
    cap_dn = ops.maximum(v_max, -dx - recover)
    v_up = ops.minimum(ops.minimum(cap_up, ops.sqrt(2.0 * a_brake * d_hi)), d_hi / dt)
    v_dn = ops.minimum(ops.minimum(cap_dn, ops.sqrt(2.0 * a_brake * d_lo)), d_lo / dt)
    return (-v_dn - dx) / dt, (v_up - dx) / dt
