"""Position tracking of a frame's origin (the tool tip, an elbow height, ...)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.model.terms import FrameState
from rcmqp.tasks.base import Parameter, RowTask, TaskRows, gains, pack_parameters, pd_force
from rcmqp.tasks.rcm import PointTrajectory

AXES = {"x": 0, "y": 1, "z": 2}


class FramePosition(RowTask):
    """Tracks p_d(t) (callable t -> (p_d, ṗ_d, p̈_d) [m, m/s, m/s²]) with a frame's origin on the world
    ``axes`` (e.g. "xyz" or "z"); kp [N/m], kd [N s/m] (default 2·sqrt(kp))."""

    signal_size = 9
    kp = Parameter()
    kd = Parameter()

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
        self._on_frame(name, frame, "reference", reference)
        self.reference = reference
        self.axes = [AXES[a] for a in axes]
        self.size = len(axes)
        self._index = _index(self.axes)
        self._signal_index = tuple(_index([3 * k + i for i in self.axes]) for k in range(3))
        kp, kd = gains(name, kp, kd, self.size)
        pack_parameters(self, kp=kp, kd=kd)

    def rows(self, ops, frames: Sequence[FrameState], q: Any, dq: Any, signal: Any, params: Any) -> TaskRows:
        f, m, axes = frames[0], self.size, self._index
        kp, kd = params[:m], params[m:2 * m]
        positions, velocities, accelerations = self._signal_index
        p_d, v_d, a_d = signal[positions], signal[velocities], signal[accelerations]
        error, error_rate = f.position[axes] - p_d, f.velocity[axes] - v_d
        return TaskRows(f.jacobian[axes, :], f.drift[axes], a_d, pd_force(kp, kd, error, error_rate), error, error_rate)


def _index(positions: list[int]) -> slice | list[int]:
    """The positions as a slice where they are evenly spaced and ascending (a view, cheap in numpy),
    else as an index list; numpy and casadi read both."""
    step = positions[1] - positions[0] if len(positions) > 1 else 1
    if step > 0 and positions == list(range(positions[0], positions[-1] + 1, step)):
        return slice(positions[0], positions[-1] + 1, step)
    return positions


class TipTracking(FramePosition):
    """Tracks p_d(t) (callable t -> (p_d, ṗ_d, p̈_d)) with the tool tip on all three axes; kp [N/m],
    kd [N s/m] (default 2·sqrt(kp))."""

    def __init__(
        self,
        reference: PointTrajectory,
        kp: float | np.ndarray = 1000.0,
        kd: float | np.ndarray | None = None,
        frame: str = "tool_tip",
        name: str = "tip",
    ) -> None:
        super().__init__(frame, reference, kp, kd, "xyz", name)
