"""Position tracking of a frame's origin (the tool tip, an elbow height, ...)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.model.terms import FrameState
from rcmqp.tasks.base import PointSignal, RowTask, TaskRows, gains, pd_force
from rcmqp.tasks.rcm import PointTrajectory

AXES = {"x": 0, "y": 1, "z": 2}


class FramePosition(RowTask):
    """Tracks p_d(t) with a frame's origin, on the chosen world axes: e = x − x_d,
    pd_force = −(K_D ė + K_P e).

    reference: callable t -> (p_d, ṗ_d, p̈_d) (3-vectors; only ``axes`` are used); axes: e.g. "xyz"
    or "z"; kp [N/m], kd [N s/m] (default 2·sqrt(kp)).
    """

    signal_size = 9

    def __init__(
        self,
        frame: str,
        reference: PointTrajectory,
        kp: float | np.ndarray = 1000.0,
        kd: float | np.ndarray | None = None,
        axes: str = "xyz",
        name: str | None = None,
    ) -> None:
        name = name or f"{frame}_position"
        if not axes or any(a not in AXES for a in axes) or len(set(axes)) != len(axes):
            raise InvalidInputError(f"{name}: axes must be distinct letters of 'xyz', got {axes!r}")
        self.name = name
        self.reference = reference
        self._signal = PointSignal(name, "reference", reference)
        self.frame = frame
        self.frames = (frame,)
        self.axes = [AXES[a] for a in axes]
        self.size = len(axes)
        self.kp, self.kd = gains(name, kp, kd, self.size)

    def signal(self, t: float) -> np.ndarray:
        return self._signal(t)

    def signal_expression(self, ops, t: Any) -> Any:
        return self._signal.expression(ops, t)

    def rows(self, ops, frames: Sequence[FrameState], q: Any, dq: Any, signal: Any, params: Any) -> TaskRows:
        f, m, axes = frames[0], self.size, self.axes
        kp, kd = params[:m], params[m:2 * m]
        if m == 3:
            jac, bias, pos, vel = f.jacobian[:3, :], f.drift[:3], f.position, f.velocity[:3]
            p_d, v_d, a_d = signal[:3], signal[3:6], signal[6:9]
        else:
            jac = ops.vstack([f.jacobian[i : i + 1, :] for i in axes])
            bias, pos, vel = (ops.concat([x[i : i + 1] for i in axes]) for x in (f.drift, f.position, f.velocity))
            p_d, v_d, a_d = (ops.concat([signal[3 * k + i : 3 * k + i + 1] for i in axes]) for k in range(3))
        error, error_rate = pos - p_d, vel - v_d
        return TaskRows(jac, bias, a_d, pd_force(kp, kd, error, error_rate), error, error_rate)


class TipTracking(FramePosition):
    """Tracks p_d(t) with the tool tip (default frame "tool_tip"), on all three axes.

    reference: callable t -> (p_d, ṗ_d, p̈_d); kp [N/m], kd [N s/m] (default 2·sqrt(kp)).
    """

    def __init__(
        self,
        reference: PointTrajectory,
        kp: float | np.ndarray = 1000.0,
        kd: float | np.ndarray | None = None,
        frame: str = "tool_tip",
        name: str = "tip",
    ) -> None:
        super().__init__(frame, reference, kp, kd, "xyz", name)
