"""Insertion depth limit: the tool's depth through the trocar stays between d_min and d_max."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.viability import viable_acceleration_bounds
from rcmqp.model.terms import FrameState
from rcmqp.tasks.base import BoundRows, RowTask
from rcmqp.tasks.rcm import PointTrajectory


def depth_rows(ops, frame: FrameState, dq: Any, length: Any, p_c: Any, v_c: Any, a_c: Any
               ) -> tuple[Any, Any, Any, Any]:
    """Jacobian (1,n), bias (1,), depth δ = L + z_rᵀ (p_r − p_c) [m] (trocar to tip along the shaft) and
    its rate [m/s] (docs/concepts.md, "Task formulas")."""
    z = frame.rotation[:, 2]
    d = frame.position - p_c
    w = frame.velocity[3:]
    wz = ops.cross(w, z)
    v_rel = frame.velocity[:3] - v_c
    zxd = ops.cross(z, d)
    jac = ops.row(z.T @ frame.jacobian[:3, :] + zxd.T @ frame.jacobian[3:, :])
    z_acc = ops.cross(frame.drift[3:], z) + ops.cross(w, wz)
    bias = ops.dot(z_acc, d) + 2.0 * ops.dot(wz, v_rel) + ops.dot(z, frame.drift[:3] - a_c)
    depth = length + ops.dot(z, d)
    rate = ops.dot(wz, d) + ops.dot(z, v_rel)
    return jac, bias, depth, rate


class InsertionDepth(RowTask):
    """Keeps the insertion depth δ in d_min ≤ δ ≤ d_max [m] (one bound row): trocar as the RCM task's, length L [m]
    from the r-frame to the tip, speed_max [m/s] caps |δ̇|, brake [m/s²] the planned deceleration."""

    bound_size = 1
    signal_size = 9

    def __init__(self, trocar: PointTrajectory, length: float, d_min: float, d_max: float,
                 speed_max: float = 0.2, brake: float = 2.0, frame: str = "tool_ref",
                 name: str = "depth") -> None:
        for what, value in (("length", length), ("speed_max", speed_max), ("brake", brake)):
            if not (np.isfinite(value) and value > 0):
                raise InvalidInputError(f"{name}: {what} must be positive and finite, got {value}")
        if not (np.isfinite(d_min) and np.isfinite(d_max) and 0 <= d_min < d_max <= length):
            raise InvalidInputError(f"{name}: need 0 <= d_min < d_max <= length ({length} m), got [{d_min}, {d_max}]")
        self._on_frame(name, frame, "trocar", trocar)
        self.params = np.array([length, d_min, d_max, speed_max, brake], dtype=float)
        """length, d_min, d_max [m], speed_max [m/s], brake [m/s²]."""

    def bounds(self, ops, frames: Sequence[FrameState], q: Any, dq: Any, signal: Any, params: Any,
               dt: float) -> BoundRows:
        length, d_min, d_max, speed_max, brake = (params[i] for i in range(5))
        jac, bias, depth, rate = depth_rows(ops, frames[0], dq, length, signal[:3], signal[3:6], signal[6:9])
        lo, hi = viable_acceleration_bounds(ops, depth, rate, d_min, d_max, speed_max, brake, dt)
        v = ops.vector
        return BoundRows(jac, v([bias]), v([lo]), v([hi]), v([depth]), v([rate]))
