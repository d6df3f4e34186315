"""The remote-center-of-motion constraint: the trocar must stay on the tool shaft."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from rcmqp.exceptions import InvalidInputError, TrocarNotOnShaftError
from rcmqp.model.terms import FrameState, ModelTerms
from rcmqp.tasks.base import Parameter, RowTask, TaskRows, gains, pack_parameters, pd_force

PointTrajectory = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]


def rcm_rows(ops, frame: FrameState, p_c: Any, v_c: Any, a_c: Any) -> tuple[Any, Any, Any, Any]:
    """Jacobian (2,n), bias (2,), residual x_c = B_rᵀ (p_r − p_c) [m] and its rate [m/s] for a trocar at
    p_c, ṗ_c, p̈_c (B_r: the r-frame's first two axes; docs/concepts.md, "Task formulas")."""
    matmul, velocity = ops.matmul, frame.velocity
    bt = frame.rotation[:, :2].T
    d = frame.position - p_c
    shift = ops.shift(d)
    jac = matmul(bt, matmul(shift, frame.jacobian))  # the trocar point's Jacobian S J, then its lateral rows
    relative = matmul(shift, velocity) - v_c
    rotating = ops.cross(relative + (velocity[:3] - v_c), velocity[3:])
    bias = matmul(bt, matmul(shift, frame.drift) - a_c + rotating)
    error = matmul(bt, d)
    error_rate = matmul(bt, relative)
    return jac, bias, error, error_rate


class RCM(RowTask):
    """Keeps the trocar p_c(t) (callable t -> (p_c, ṗ_c, p̈_c) [m, m/s, m/s²]) on the tool's shaft line;
    residual "2d" (x_c ∈ R²) or "3d" (rank 2); kp [N/m], kd [N s/m] (default 2·sqrt(kp));
    feed_forward=False drops ṗ_c, p̈_c from the rows."""

    signal_size = 9
    kp = Parameter()
    kd = Parameter()

    def __init__(
        self,
        trocar: PointTrajectory,
        kp: float | np.ndarray = 1500.0,
        kd: float | np.ndarray | None = None,
        residual: str = "2d",
        frame: str = "tool_ref",
        feed_forward: bool = True,
        name: str = "rcm",
    ) -> None:
        if residual not in ("2d", "3d"):
            raise InvalidInputError(f"{name}: residual must be '2d' or '3d', got {residual!r}")
        self._on_frame(name, frame, "trocar", trocar)
        self.residual = residual
        self.size = 2 if residual == "2d" else 3
        kp, kd = gains(name, kp, kd, self.size)
        pack_parameters(self, kp=kp, kd=kd)
        self.feed_forward = feed_forward
        self.point_signal_time: float | None = None
        """t [s] of the last :meth:`signal` evaluation (its p_c is logged without re-evaluating)."""

    def trocar_position(self, t: float) -> np.ndarray:
        """p_c(t) [m]: the one of the last :meth:`signal` evaluation if it was at t, else the
        trajectory's (read only: it may be the signal's buffer or the trajectory's own array)."""
        if self.point_signal_time == t:
            return self.point_signal.out[:3]
        return self.point_signal.trajectory(t)[0]

    def signal(self, t: float) -> np.ndarray:
        s = self.point_signal(t)
        if not self.feed_forward:
            s[3:] = 0.0
        self.point_signal_time = t
        return s

    def signal_expression(self, ops, t: Any) -> Any:
        s = self.point_signal.expression(ops, t)
        if s is None or self.feed_forward:
            return s
        return ops.concat([s[:3], ops.zeros(6)])

    def rows(self, ops, frames: Sequence[FrameState], q: Any, dq: Any, signal: Any, params: Any) -> TaskRows:
        m = self.size
        kp, kd = params[:m], params[m:2 * m]
        jac, bias, error, error_rate = rcm_rows(ops, frames[0], signal[:3], signal[3:6], signal[6:9])
        if m == 3:
            jac = ops.vstack([jac, ops.zeros(1, jac.shape[1])])
            bias, error, error_rate = (ops.concat([x, ops.zeros(1)]) for x in (bias, error, error_rate))
        return TaskRows(jac, bias, ops.zeros(m), pd_force(kp, kd, error, error_rate), error, error_rate)

    def check_on_shaft(self, terms: ModelTerms, length: float, tolerance: float = 0.005) -> None:
        """Raise if, at the current state, the trocar is farther than ``tolerance`` [m] from the shaft
        segment of ``length`` [m]."""
        f = terms.frame(self.frame_ids[0])
        p_c = self.signal(terms.t)[:3].copy()
        d = p_c - f.position
        along = float(f.rotation[:, 2] @ d)
        lateral = float(np.linalg.norm(f.rotation[:, :2].T @ d))
        if lateral > tolerance or not -tolerance <= along <= length + tolerance:
            raise TrocarNotOnShaftError(
                f"{self.name}: trocar at {np.round(p_c, 4).tolist()} is {lateral * 1e3:.1f} mm off the shaft "
                f"(at {along:.3f} m along a {length:.3f} m tool) at t={terms.t}; start with it on the shaft"
            )


