"""The solver-agnostic problem of one control step, read by the closed form, QPs and baselines."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rcmqp.model.terms import FrameState
from rcmqp.tasks.base import BoundRows, TaskRows


@dataclass(slots=True)
class Level:
    """One priority level: its tasks' stacked equality rows (named by task_names / slices) and
    inequality rows (``bounds`` or None), Λ⁻¹, the possibly damped Λ, projected = N_{i−1} M⁻¹ Aᵀ and
    acc_des = acc_ff + Λ⁻¹ pd_force."""

    rows: TaskRows
    task_names: tuple[str, ...]
    slices: tuple[slice, ...]
    inertia_inv: np.ndarray
    inertia: np.ndarray
    projected: np.ndarray
    acc_des: np.ndarray
    ill_conditioned: bool = False
    bounds: BoundRows | None = None
    bound_names: tuple[str, ...] = ()
    bound_slices: tuple[slice, ...] = ()

    @property
    def jacobian(self) -> np.ndarray:
        return self.rows.jacobian

    @property
    def bias(self) -> np.ndarray:
        return self.rows.bias

    @property
    def size(self) -> int:
        """Number of equality rows."""
        return self.rows.jacobian.shape[0]

    @property
    def target(self) -> np.ndarray:
        """Right-hand side r of jacobian @ q̈ = r."""
        return self.acc_des - self.rows.bias

    @property
    def name(self) -> str:
        """The level's tasks, '+'-joined (for status strings)."""
        return "+".join(self.task_names + tuple(n for n in self.bound_names if n not in self.task_names))


@dataclass(slots=True)
class Problem:
    """Everything a solver needs at one state: M, Minv (n,n); h = C q̇ + g and g (n,) [N m]; levels in
    priority order (levels[0] the constraint); tau0 (n,) the posture torque [N m]."""

    q: np.ndarray
    dq: np.ndarray
    t: float
    M: np.ndarray
    Minv: np.ndarray
    h: np.ndarray
    g: np.ndarray
    levels: list[Level]
    tau0: np.ndarray
    frames: dict[int, FrameState]
    """The evaluated frames by id (a compiled step's: rotation, position and velocity only)."""

    @property
    def n(self) -> int:
        return len(self.h)

    @property
    def ill_conditioned(self) -> tuple[str, ...]:
        """Names of the levels whose Λ⁻¹ was damped at this state."""
        return tuple(lv.name for lv in self.levels if lv.ill_conditioned)

    def stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """A = [J_1; J_2; …] and r = [r_1; r_2; …] of all levels' equality rows."""
        return (
            np.vstack([lv.jacobian for lv in self.levels]),
            np.concatenate([lv.target for lv in self.levels]),
        )
