"""A box the tool tip (or any frame's origin) must stay in."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.viability import viable_acceleration_bounds
from rcmqp.model.terms import FrameState
from rcmqp.tasks.base import BoundRows, RowTask


class WorkspaceBox(RowTask):
    """Keeps a frame's origin inside the world box lower ≤ p ≤ upper [m] (three bound rows); speed_max
    [m/s] caps each axis's speed, brake [m/s²] is the planned deceleration (:mod:`rcmqp.limits.viability`)."""

    bound_size = 3

    def __init__(self, lower: Sequence[float], upper: Sequence[float], frame: str = "tool_tip",
                 speed_max: float = 0.5, brake: float = 2.0, name: str = "workspace") -> None:
        lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise InvalidInputError(f"{name}: lower and upper must be finite 3-vectors [m], got {lower}, {upper}")
        if np.any(lo >= hi):
            raise InvalidInputError(f"{name}: lower must be below upper on every axis, got {lo} and {hi}")
        for what, value in (("speed_max", speed_max), ("brake", brake)):
            if not (np.isfinite(value) and value > 0):
                raise InvalidInputError(f"{name}: {what} must be positive and finite, got {value}")
        self._on_frame(name, frame)
        self.params = np.concatenate([lo, hi, [speed_max, brake]])
        """lower (3), upper (3) [m], speed_max [m/s], brake [m/s²]."""

    def bounds(self, ops, frames: Sequence[FrameState], q: Any, dq: Any, signal: Any, params: Any,
               dt: float) -> BoundRows:
        f = frames[0]
        position, velocity = f.position, f.velocity[:3]
        lo, hi = viable_acceleration_bounds(ops, position, velocity, params[0:3], params[3:6], params[6],
                                            params[7], dt)
        return BoundRows(f.jacobian[:3, :], f.drift[:3], lo, hi, position, velocity)
