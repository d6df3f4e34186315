"""A task stack in strict priority order: level 1 (the constraint), level 2, …, level k, posture."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.levels import ILL_CONDITIONED, project_level
from rcmqp.formulation.ops import NUMPY
from rcmqp.formulation.problem import Level, Problem
from rcmqp.model.terms import ModelTerms
from rcmqp.tasks.base import BoundRows, RowTask, TaskRows
from rcmqp.tasks.nullspace import NullSpaceImpedance


def _stack(parts: list) -> np.ndarray:
    return np.vstack(parts) if np.ndim(parts[0]) == 2 else np.concatenate(parts)


def _slices(sizes: list[int]) -> tuple[slice, ...]:
    out, start = [], 0
    for s in sizes:
        out.append(slice(start, start + s))
        start += s
    return tuple(out)


def _pinv(matrix: np.ndarray) -> np.ndarray:
    return np.linalg.pinv(matrix, rcond=1e-9, hermitian=True)


class TaskStack:
    """Ordered levels of row tasks, then an optional :class:`NullSpaceImpedance`:
    ``TaskStack([rcm, tip, [elbow, wrist], posture])``.

    Each entry before the posture is a row task or a list of row tasks sharing one level (each
    task's rows weighted by its own ``weight``, default 1). Level 1 is the constraint (e.g. the
    RCM); every later level is strictly below all levels above it. A task may emit equality rows,
    inequality rows (bounds) or both. ``limits``: joint and actuator limit objects
    (:mod:`rcmqp.limits`) for the backends that take limits. ``ill_conditioned``: the relative
    pivot threshold under which a level's Λ⁻¹ is damped (see :mod:`rcmqp.formulation.levels`).
    """

    def __init__(
        self,
        tasks: Sequence[RowTask | Sequence[RowTask] | NullSpaceImpedance],
        limits: Sequence = (),
        ill_conditioned: float = ILL_CONDITIONED,
    ) -> None:
        self.levels: list[list[RowTask]] = []
        self.posture: NullSpaceImpedance | None = None
        for i, item in enumerate(tasks):
            if isinstance(item, NullSpaceImpedance):
                if i != len(tasks) - 1:
                    raise InvalidInputError(f"stack entry {i} ({item.name}): null-space impedance must come last")
                self.posture = item
            elif isinstance(item, RowTask):
                self.levels.append([item])
            elif isinstance(item, Sequence) and item and all(isinstance(t, RowTask) for t in item):
                self.levels.append(list(item))
            else:
                raise InvalidInputError(f"stack entry {i} is not a task or a list of row tasks: {item!r}")
        if not self.levels:
            raise InvalidInputError("a stack needs at least one level of row tasks")
        names = [t.name for t in self.tasks]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise InvalidInputError(f"task names must be unique in a stack; repeated: {duplicates}")
        if not 0 < ill_conditioned < 1:
            raise InvalidInputError(f"ill_conditioned threshold must be in (0, 1), got {ill_conditioned}")
        for t in self.row_tasks:
            if not (np.isfinite(t.weight) and t.weight > 0):
                raise InvalidInputError(f"{t.name}: weight must be positive and finite, got {t.weight}")
        self.limits = list(limits)
        self.dt = 1e-3
        """Control period [s], taken from the model terms at :meth:`bind`."""
        self.ill_conditioned = ill_conditioned
        self._layouts = [LevelLayout.of(lv) for lv in self.levels]
        self._exact_inverse = [_pinv if any(getattr(t, "residual", "") == "3d" for t in lv) else None
                               for lv in self.levels]
        self._last_projected = max((i for i, lv in enumerate(self.levels) if any(t.size for t in lv)), default=-1)
        """The last level with equality rows (its projector P_k is not needed)."""

    @property
    def tasks(self) -> list:
        tasks: list = [t for level in self.levels for t in level]
        return tasks + ([self.posture] if self.posture else [])

    @property
    def row_tasks(self) -> list[RowTask]:
        return [t for level in self.levels for t in level]

    @property
    def has_bounds(self) -> bool:
        """True if any task emits inequality rows."""
        return any(t.bound_size for t in self.row_tasks)

    def task(self, name: str):
        for t in self.tasks:
            if t.name == name:
                return t
        raise InvalidInputError(f"no task named {name!r}; the stack has {[t.name for t in self.tasks]}")

    def bind(self, terms: ModelTerms) -> None:
        """Bind every task to the model of ``terms`` (frames checked) and take its control period."""
        self.dt = terms.dt
        for t in self.tasks:
            t.bind(terms)

    def reset(self, q: np.ndarray) -> None:
        for t in self.tasks:
            t.reset(q)

    def evaluate(self, terms: ModelTerms) -> Problem:
        """Rows and bounds of every level and their desired accelerations at ``terms``' state."""
        n, minv = terms.robot.n, terms.Minv
        levels: list[Level] = []
        free_minv = minv
        for i, (tasks, layout, exact) in enumerate(zip(self.levels, self._layouts, self._exact_inverse, strict=True)):
            rows, bounds = _level_rows(tasks, terms, n)
            if rows is not None:
                p, free_minv = project_level(NUMPY, minv, free_minv, rows.jacobian, rows.acc_ff, rows.pd_force,
                                             self.ill_conditioned, exact, last=i == self._last_projected)
                level = Level(rows, layout.names, layout.slices, p.inertia_inv, p.inertia, p.projected, p.acc_des,
                              p.ill_conditioned, bounds, layout.bound_names, layout.bound_slices)
            else:
                level = Level(TaskRows(np.zeros((0, n)), *(np.zeros(0),) * 5), (), (), np.zeros((0, 0)),
                              np.zeros((0, 0)), np.zeros((n, 0)), np.zeros(0), False, bounds, layout.bound_names,
                              layout.bound_slices)
            levels.append(level)
        tau0 = self.posture.torque(terms) if self.posture else np.zeros(n)
        return Problem(terms.q, terms.dq, terms.t, terms.M, minv, terms.h, terms.g, levels, tau0)


def _level_rows(tasks: list[RowTask], terms: ModelTerms, n: int) -> tuple[TaskRows | None, BoundRows | None]:
    """The level's equality rows (its tasks' rows stacked, each weighted; None if it has none) and
    inequality rows (stacked; None if it has none)."""
    if len(tasks) == 1:  # the common case, without stacking
        task = tasks[0]
        rows, bounds = task.evaluate(terms, NUMPY)
        return (rows if rows is None or task.weight == 1.0 else weighted_rows(rows, task.weight)), bounds
    rows_each, bounds_each = [], []
    for t in tasks:
        rows, bounds = t.evaluate(terms, NUMPY)
        if rows is not None:
            rows_each.append(rows if t.weight == 1.0 else weighted_rows(rows, t.weight))
        if bounds is not None:
            bounds_each.append(bounds)
    rows = _stacked(TaskRows, rows_each) if rows_each else None
    return rows, _stacked(BoundRows, bounds_each) if bounds_each else None


def _stacked(kind, parts: list):
    """Row blocks of one kind (TaskRows or BoundRows) stacked field by field."""
    return parts[0] if len(parts) == 1 else kind(*(_stack(list(x)) for x in zip(*parts, strict=True)))


class LevelLayout(NamedTuple):
    """Which rows of a level belong to which task (fixed by the tasks' sizes)."""

    names: tuple[str, ...]
    slices: tuple[slice, ...]
    bound_names: tuple[str, ...]
    bound_slices: tuple[slice, ...]

    @classmethod
    def of(cls, tasks: Sequence[RowTask]) -> LevelLayout:
        rows = [t for t in tasks if t.size]
        bounded = [t for t in tasks if t.bound_size]
        return cls(tuple(t.name for t in rows), _slices([t.size for t in rows]),
                   tuple(t.name for t in bounded), _slices([t.bound_size for t in bounded]))


def weighted_rows(rows: TaskRows, weight: float) -> TaskRows:
    """Rows scaled by a task weight: a shared level then minimises Σ w_i² ‖violation_i‖²."""
    return TaskRows(rows.jacobian * weight, rows.bias * weight, rows.acc_ff * weight, rows.pd_force / weight,
                    rows.error, rows.error_rate)
