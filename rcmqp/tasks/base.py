"""What every task emits: its rows at the current state, written once in ``ops`` and read by every
backend (how to write a task: docs/custom-task.md)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.joint_limits import per_joint
from rcmqp.model.terms import FrameState, ModelTerms


class TaskRows(NamedTuple):
    """Equality rows ẍ = jacobian @ q̈ + bias, driven to ``acc_ff + Λ⁻¹ pd_force`` (Λ the level's projected
    task inertia); pd_force = −(K_D ė + K_P e) [N or N m]; error x − x_d, error_rate ẋ − ẋ_d."""

    jacobian: Any
    bias: Any
    acc_ff: Any
    pd_force: Any
    error: Any
    error_rate: Any


class BoundRows(NamedTuple):
    """Inequality rows lower ≤ jacobian @ q̈ + bias ≤ upper [m/s² or rad/s²]; value, rate: the bounded
    quantity (e.g. a depth [m]) and its rate, for logging and checks."""

    jacobian: Any
    bias: Any
    lower: Any
    upper: Any
    value: Any
    rate: Any


def gains(task: str, kp: float | np.ndarray, kd: float | np.ndarray | None, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Validated diagonal gains; kd defaults to 2·sqrt(kp) element-wise."""
    kp_arr = per_joint(task, "kp", kp, size)
    kd_arr = 2.0 * np.sqrt(kp_arr) if kd is None else per_joint(task, "kd", kd, size)
    return kp_arr, kd_arr


def pd_force(kp: Any, kd: Any, error: Any, error_rate: Any) -> Any:
    """−(K_D ė + K_P e) with diagonal gains [N] (or [N m])."""
    return -(kd * error_rate + kp * error)


class Parameter:
    """A task attribute stored in its part of the task's vector ``params`` (read: a view or a float; set: in place)."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, task: Any, owner: type | None = None) -> Any:
        return self if task is None else task.params[task.param_slices[self.name]]

    def __set__(self, task: Any, value: Any) -> None:
        task.params[task.param_slices[self.name]] = value


def pack_parameters(task: Any, **parts: Any) -> None:
    """Store ``parts`` (arrays or floats, in order) in ``task.params``, reusing its vector if the size
    matches (a compiled step reads that very array), and their places in ``task.param_slices``."""
    values = [np.atleast_1d(np.asarray(v, dtype=float)) for v in parts.values()]
    slices, start = {}, 0
    for name, value, raw in zip(parts, values, parts.values(), strict=True):
        slices[name] = start if np.ndim(raw) == 0 else slice(start, start + value.size)
        start += value.size
    flat = np.concatenate(values) if values else np.zeros(0)
    current = task.__dict__.get("params")
    if current is not None and current.shape == flat.shape:
        current[...] = flat
    else:
        task.params = flat
    task.param_slices = slices


class PointSignal:
    """(p, ṗ, p̈) [m, m/s, m/s²] of a point trajectory t -> (p, v, a) in one preallocated (9,) vector, the
    first call checked (an error names the task); docs/concepts.md, "Point signals"."""

    def __init__(self, task: str, what: str, trajectory) -> None:
        if not callable(trajectory):
            raise InvalidInputError(f"{task}: {what} must be callable t -> (p, v, a)")
        self.task, self.what, self.trajectory = task, what, trajectory
        self.out = np.zeros(9)
        self._checked = False
        self._write = getattr(trajectory, "write", None)  # the trajectory's allocation-free form, if any
        self._at_rest = getattr(trajectory, "at_rest", False) is True

    def __call__(self, t: float) -> np.ndarray:
        if not self._checked:
            return self._first(t)
        if self._at_rest:
            return self.out
        if self._write is not None:
            self._write(t, self.out)
            return self.out
        self.out[:3], self.out[3:6], self.out[6:] = self.trajectory(t)
        return self.out

    def expression(self, ops, t) -> Any:
        """The (9,) signal as a formula of ``t`` in ``ops`` from the trajectory's ``expression(ops, t)``, else None."""
        formula = getattr(self.trajectory, "expression", None)
        if formula is None:
            return None
        values = ops.vector(list(formula(ops, t)))
        if values.shape[0] != 9:
            raise InvalidInputError(f"{self.task}: {self.what}.expression must give 9 values (p, v, a), "
                                    f"got {values.shape[0]}")
        return values

    def _first(self, t: float) -> np.ndarray:
        try:
            parts = self.trajectory(t)
            if len(parts) != 3:
                raise ValueError(f"got {len(parts)} values")
            arrays = [np.asarray(x, dtype=float) for x in parts]
            if any(x.shape != (3,) for x in arrays):
                raise ValueError(f"got shapes {[x.shape for x in arrays]}")
        except (TypeError, ValueError) as err:
            raise InvalidInputError(f"{self.task}: {self.what}(t) must return three 3-vectors (p, v, a); "
                                    f"at t={t}: {err}") from None
        self.out[:] = np.concatenate(arrays)
        if not np.all(np.isfinite(self.out)):
            raise InvalidInputError(f"{self.task}: {self.what}(t) must return finite values; at t={t} it returned "
                                    f"{self.out.tolist()}")
        self._checked = True
        return self.out


class Task(ABC):
    """A task of the stack: bound once to a model, then evaluated every control step."""

    name: str = "task"
    params: np.ndarray | None = None
    """The task's parameter vector where it keeps one (see :func:`pack_parameters`)."""

    @abstractmethod
    def bind(self, terms: ModelTerms) -> None:
        """Register the frames this task reads; raises for unknown frames."""

    def reset(self, q: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Called with the initial configuration before a run."""


class RowTask(Task):
    """A task of acceleration rows: equalities (:meth:`rows`), bounds (:meth:`bounds`) or both; subclasses
    set ``size``, ``bound_size``, ``frames`` (read in order) and ``signal_size``."""

    size: int = 0
    bound_size: int = 0
    frames: tuple[str, ...] = ()
    signal_size: int = 0
    weight: float = 1.0
    """Weight of the task's rows within its level (matters only where the level cannot be met exactly)."""
    kp: np.ndarray
    kd: np.ndarray
    point_signal: PointSignal | None = None
    """The point trajectory a task follows, as its signal (p, ṗ, p̈), or None."""

    def _on_frame(self, name: str, frame: str, what: str | None = None, trajectory=None) -> None:
        """Name the task and the one frame it reads; with ``what``, it follows ``trajectory`` as its point signal."""
        self.name, self.frame, self.frames = name, frame, (frame,)
        if what is not None:
            self.point_signal = PointSignal(name, what, trajectory)

    def bind(self, terms: ModelTerms) -> None:
        self.frame_ids = tuple(terms.require(f) for f in self.frames)

    def set_gains(self, kp: float | np.ndarray, kd: float | np.ndarray | None = None) -> None:
        """Replace kp and kd (default 2·sqrt(kp); units as the constructor's), used from the next control step on."""
        self.kp, self.kd = gains(self.name, kp, kd, self.size)

    def signal(self, t: float) -> np.ndarray:
        """The task's time-dependent inputs at t [s] (``signal_size`` values)."""
        return np.zeros(0) if self.point_signal is None else self.point_signal(t)

    def signal_expression(self, ops, t: Any) -> Any:
        """:meth:`signal` as a formula of the time ``t`` in ``ops``, or None (docs/custom-task.md)."""
        return None if self.point_signal is None else self.point_signal.expression(ops, t)

    def parameters(self) -> np.ndarray:
        """The task's parameters (gains first), read by every backend each step: ``params``, else kp and kd."""
        return self.params if self.params is not None else np.concatenate((self.kp, self.kd))

    def rows(self, ops, frames: Sequence[FrameState], q: Any, dq: Any, signal: Any, params: Any) -> TaskRows:
        """The equality rows (see :class:`TaskRows`), written in ``ops``."""
        raise NotImplementedError(f"{self.name}: {type(self).__name__} has no equality rows")

    def bounds(self, ops, frames: Sequence[FrameState], q: Any, dq: Any, signal: Any, params: Any,
               dt: float) -> BoundRows:
        """The inequality rows (see :class:`BoundRows`), written in ``ops``; ``dt`` [s]: the viability look-ahead."""
        raise NotImplementedError(f"{self.name}: {type(self).__name__} has no inequality rows")

    def rows_and_bounds(self, ops, frames: Sequence[FrameState], q: Any, dq: Any, signal: Any, params: Any,
                        dt: float) -> tuple[TaskRows | None, BoundRows | None]:
        """:meth:`rows` and :meth:`bounds` (None where the task has none)."""
        rows = self.rows(ops, frames, q, dq, signal, params) if self.size else None
        bounds = self.bounds(ops, frames, q, dq, signal, params, dt) if self.bound_size else None
        return rows, bounds

    def evaluate(self, terms: ModelTerms, ops) -> tuple[TaskRows | None, BoundRows | None]:
        """Rows and bounds at ``terms``' state (numpy), unweighted."""
        frames = [terms.frame(i) for i in self.frame_ids]
        return self.rows_and_bounds(ops, frames, terms.q, terms.dq, self.signal(terms.t), self.parameters(), terms.dt)
