"""Orientation about a frame axis: e.g. the roll of the tool about its shaft, which the RCM and the
tip leave free."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.model.terms import FrameState
from rcmqp.tasks.base import Parameter, RowTask, TaskRows, gains, pack_parameters, pd_force
from rcmqp.tasks.tip import AXES


def alignment_rows(ops, frame: FrameState, axis: int, direction: Any) -> tuple[Any, Any, Any, Any]:
    """Jacobian (1,n), bias (1,), value s = rᵀ a [1] and rate ṡ [1/s] of the frame's axis a (column
    ``axis`` of its rotation) against a fixed world unit vector r (docs/concepts.md, "Task formulas")."""
    a, omega = frame.rotation[:, axis], frame.velocity[3:]
    lever = ops.cross(a, direction)
    jac = ops.row(ops.matmul(lever.T, frame.jacobian[3:, :]))
    bias = ops.dot(lever, frame.drift[3:]) + ops.dot(ops.cross(ops.cross(omega, a), direction), omega)
    return jac, ops.vector([bias]), ops.vector([ops.dot(direction, a)]), ops.vector([ops.dot(lever, omega)])


class AxisAlignment(RowTask):
    """Holds rᵀ a = target (one row, target in (−1, 1)): a the frame's ``axis`` ("x", "y", "z"), r a fixed world
    direction (docs/concepts.md); kp [1/s²·(task inertia)], kd (default 2·sqrt(kp))."""

    size = 1
    kp = Parameter()
    kd = Parameter()
    direction = Parameter()
    target = Parameter()

    def __init__(self, direction: Sequence[float], frame: str = "tool_ref", axis: str = "x", target: float = 0.0,
                 kp: float = 100.0, kd: float | None = None, name: str = "roll") -> None:
        r = np.asarray(direction, dtype=float)
        norm = float(np.linalg.norm(r)) if r.shape == (3,) else 0.0
        if not (np.isfinite(norm) and norm > 1e-9):
            raise InvalidInputError(f"{name}: direction must be a finite non-zero 3-vector, got {direction}")
        if axis not in AXES:
            raise InvalidInputError(f"{name}: axis must be 'x', 'y' or 'z', got {axis!r}")
        if not -1.0 < target < 1.0:
            raise InvalidInputError(f"{name}: target must be in (-1, 1) (a cosine away from ±1), got {target}")
        self._on_frame(name, frame)
        self.axis = AXES[axis]
        kp, kd = gains(name, kp, kd, 1)
        pack_parameters(self, kp=kp, kd=kd, direction=r / norm, target=float(target))

    def rows(self, ops, frames: Sequence[FrameState], q: Any, dq: Any, signal: Any, params: Any) -> TaskRows:
        kp, kd, direction, target = params[0:1], params[1:2], params[2:5], params[5]
        jac, bias, value, rate = alignment_rows(ops, frames[0], self.axis, direction)
        error = value - target
        return TaskRows(jac, bias, ops.zeros(1), pd_force(kp, kd, error, rate), error, rate)
