"""What every task emits: its rows at the current state, read by every solver."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import NamedTuple

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.model.terms import ModelTerms


class TaskRows(NamedTuple):
    """A task's rows at one state: ẍ = jacobian @ q̈ + bias.

    acc_ff: feed-forward acceleration of the reference; pd_force: -(K_D ė + K_P e) [N] (or [N m]);
    error: x - x_d; error_rate: ẋ - ẋ_d. The desired acceleration of a level is
    ``acc_ff + Λ⁻¹ pd_force`` with Λ the level's (projected) task inertia.
    """

    jacobian: np.ndarray
    bias: np.ndarray
    acc_ff: np.ndarray
    pd_force: np.ndarray
    error: np.ndarray
    error_rate: np.ndarray


def _gain(task: str, which: str, value: float | np.ndarray, size: int) -> np.ndarray:
    arr = np.full(size, float(value)) if np.ndim(value) == 0 else np.asarray(value, dtype=float)
    if arr.shape != (size,):
        raise InvalidInputError(f"{task}: {which} must be a scalar or shape ({size},), got shape {np.shape(value)}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise InvalidInputError(f"{task}: {which} must be positive and finite, got {value}")
    return arr


def gains(task: str, kp: float | np.ndarray, kd: float | np.ndarray | None, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Validated diagonal gains; kd defaults to 2·sqrt(kp) element-wise."""
    kp_arr = _gain(task, "kp", kp, size)
    kd_arr = 2.0 * np.sqrt(kp_arr) if kd is None else _gain(task, "kd", kd, size)
    return kp_arr, kd_arr


class Task(ABC):
    """A task of the stack: bound once to a model, then evaluated every control step."""

    name: str = "task"

    @abstractmethod
    def bind(self, terms: ModelTerms) -> None:
        """Register the frames this task reads; raises for unknown frames."""

    def reset(self, q: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Called with the initial configuration before a run."""


class RowTask(Task):
    """A task expressed as acceleration rows (constraint or tracking)."""

    size: int
    kp: np.ndarray
    kd: np.ndarray

    def set_gains(self, kp: float | np.ndarray, kd: float | np.ndarray | None = None) -> None:
        """Replace the stiffness kp and damping kd (default 2·sqrt(kp)); every backend uses them
        from the next control step on (units as the task's constructor)."""
        self.kp, self.kd = gains(self.name, kp, kd, self.size)

    @abstractmethod
    def rows(self, terms: ModelTerms) -> TaskRows:
        """The task's rows at ``terms``' state and time."""
