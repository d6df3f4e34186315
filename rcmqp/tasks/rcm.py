"""The remote-center-of-motion constraint: the trocar must stay on the tool shaft."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.model.terms import ModelTerms
from rcmqp.tasks.base import RowTask, TaskRows, gains

PointTrajectory = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]


def skew(d: np.ndarray) -> np.ndarray:
    """[d]× with [d]× w = d × w."""
    x, y, z = d.tolist()  # Python floats: indexing a small array element-wise is slower
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


class RCM(RowTask):
    """Keeps the trocar point p_c(t) on the shaft line of the tool (rheonomic constraint).

    residual="2d": x_c = B_rᵀ (p_r − p_c) ∈ R², B_r the first two columns of R_r (lateral offset
    of the trocar from the shaft, in the r-frame). residual="3d": the vector from the trocar to
    its closest point on the shaft line, in the r-frame, x = [B_rᵀ (p_r − p_c); 0]; its Jacobian has
    rank 2 (the along-shaft row is zero), so only rank-revealing inverses may be used with it.

    trocar: callable t -> (p_c, ṗ_c, p̈_c) [m, m/s, m/s^2]; kp [N/m], kd [N s/m] (default 2·sqrt(kp)).
    feed_forward=False drops ṗ_c and p̈_c from the rows (as if the trocar were believed static).
    """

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
        if not callable(trocar):
            raise InvalidInputError(f"{name}: trocar must be callable t -> (p, v, a)")
        self.name = name
        self.trocar = trocar
        self.residual = residual
        self.size = 2 if residual == "2d" else 3
        self.kp, self.kd = gains(name, kp, kd, self.size)
        self.frame = frame
        self.feed_forward = feed_forward
        self._fid = -1
        self.last_trocar: tuple[float, np.ndarray] | None = None
        """(t [s], p_c [m]) of the last :meth:`rows` evaluation, for logging without re-evaluating."""

    def bind(self, terms: ModelTerms) -> None:
        self._fid = terms.require(self.frame)

    def trocar_position(self, t: float) -> np.ndarray:
        """p_c(t) [m]: the one of the last :meth:`rows` evaluation if it was at t, else evaluated."""
        last = self.last_trocar
        if last is not None and last[0] == t:
            return last[1]
        return self.trocar(t)[0]

    def trocar_state(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """p_c, ṗ_c, p̈_c as the task uses them (zero rates without feed-forward)."""
        p, v, a = self.trocar(t)
        if not self.feed_forward:
            return p, np.zeros(3), np.zeros(3)
        return p, v, a

    def rows(self, terms: ModelTerms) -> TaskRows:
        f = terms.frame(self._fid)
        p_c, v_c, a_c = self.trocar_state(terms.t)
        self.last_trocar = (terms.t, p_c)
        Bt = f.rotation[:, :2].T  # B_rᵀ
        d = f.position - p_c
        v_r, w = f.velocity[:3], f.velocity[3:]
        a0, alpha0 = f.drift[:3], f.drift[3:]
        D = skew(d)
        W = skew(w)
        # ndarray.dot rather than @: on arrays this small it has half the call overhead.
        jac = Bt.dot(f.jacobian[:3] + D.dot(f.jacobian[3:]))
        v_rel = v_r - v_c
        # a₀ − a_c − α₀ × d + ω × (ω × d − 2 v_rel), with the cross products as [·]× products
        # (np.cross costs ~15 µs per call on 3-vectors).
        bias = Bt.dot(a0 - a_c + D.dot(alpha0) + W.dot(W.dot(d) - 2.0 * v_rel))
        error = Bt.dot(d)
        error_rate = jac.dot(terms.dq) - Bt.dot(v_c)
        if self.size == 3:
            jac = np.vstack([jac, np.zeros((1, jac.shape[1]))])
            bias, error, error_rate = (np.append(x, 0.0) for x in (bias, error, error_rate))
        pd = -(self.kd * error_rate + self.kp * error)
        return TaskRows(jac, bias, np.zeros(self.size), pd, error, error_rate)

    def check_on_shaft(self, terms: ModelTerms, length: float, tolerance: float = 0.005) -> None:
        """Raise if, at the current state, the trocar is farther than ``tolerance`` [m] from the shaft
        segment of ``length`` [m]."""
        f = terms.frame(self._fid)
        p_c = self.trocar(terms.t)[0]
        d = p_c - f.position
        along = float(f.rotation[:, 2] @ d)
        lateral = float(np.linalg.norm(f.rotation[:, :2].T @ d))
        if lateral > tolerance or not -tolerance <= along <= length + tolerance:
            raise InvalidInputError(
                f"{self.name}: trocar at {np.round(p_c, 4).tolist()} is {lateral * 1e3:.1f} mm off the shaft "
                f"(at {along:.3f} m along a {length:.3f} m tool) at t={terms.t}; start with it on the shaft"
            )
