"""The solver-agnostic problem of one control step, read by the closed form, QPs and baselines."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rcmqp.tasks.base import TaskRows


@dataclass
class Level:
    """One priority level: the stacked rows of its tasks and their desired acceleration.

    task_names / slices tell which rows belong to which task. inertia_inv is the level's
    (projected) task-space inertia inverse Λ⁻¹ used to turn pd_force into acceleration:
    acc_des = acc_ff + Λ⁻¹ pd_force.
    """

    rows: TaskRows
    task_names: tuple[str, ...]
    slices: tuple[slice, ...]
    inertia_inv: np.ndarray
    acc_des: np.ndarray

    @property
    def jacobian(self) -> np.ndarray:
        return self.rows.jacobian

    @property
    def bias(self) -> np.ndarray:
        return self.rows.bias

    @property
    def target(self) -> np.ndarray:
        """Right-hand side r of jacobian @ q̈ = r."""
        return self.acc_des - self.rows.bias


@dataclass
class Problem:
    """Everything a solver needs at one state.

    M, Minv (n,n); h = C q̇ + g and g (n,) [N m]; levels in priority order (levels[0] is the
    constraint); tau0 (n,) the posture torque [N m] for what the levels leave free.
    constraint_inertia (Λ_c) and free_inverse_inertia (N_c M⁻¹) are the decomposition by the first
    level, computed once here and reused by the closed form.
    """

    q: np.ndarray
    dq: np.ndarray
    t: float
    M: np.ndarray
    Minv: np.ndarray
    h: np.ndarray
    g: np.ndarray
    levels: list[Level]
    tau0: np.ndarray
    constraint_inertia: np.ndarray
    free_inverse_inertia: np.ndarray

    @property
    def n(self) -> int:
        return len(self.h)

    def free_reference(self, compensate: bool = True) -> np.ndarray:
        """The torque the free (null-space) motion is steered by [N m]: τ_0 + h with dynamics
        compensation (null-space motion then follows M q̈ = τ_0 alone), or τ_0 as printed in MATH.md
        (gravity and Coriolis then act on the null-space motion, held only by the posture spring)."""
        return self.tau0 + self.h if compensate else self.tau0

    def stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """A = [J_1; J_2; …] and r = [r_1; r_2; …] of all levels."""
        return (
            np.vstack([lv.jacobian for lv in self.levels]),
            np.concatenate([lv.target for lv in self.levels]),
        )
