"""A task stack in strict priority order: level 1 (the constraint), level 2, …, level k, posture."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.levels import ILL_CONDITIONED, project_level
from rcmqp.formulation.ops import NUMPY
from rcmqp.formulation.problem import Level, Problem
from rcmqp.model.terms import ModelTerms
from rcmqp.tasks.base import BoundRows, RowTask, TaskRows
from rcmqp.tasks.nullspace import NullSpaceImpedance


def _stack(parts: list, empty_cols: int) -> np.ndarray:
    if len(parts) == 1:
        return parts[0]
    if not parts:
        return np.zeros((0, empty_cols)) if empty_cols else np.zeros(0)
    return np.vstack(parts) if parts[0].ndim == 2 else np.concatenate(parts)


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
        self._exact_inverse = [_pinv if any(getattr(t, "residual", "") == "3d" for t in lv) else None
                               for lv in self.levels]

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
        n = terms.robot.n
        levels: list[Level] = []
        free_minv = terms.Minv
        for tasks, exact in zip(self.levels, self._exact_inverse, strict=True):
            rows_each, bounds_each = [], []
            for t in tasks:
                rows, bounds = t.evaluate(terms, NUMPY)
                weight = getattr(t, "weight", 1.0)
                if rows is not None:
                    rows_each.append((t.name, rows if weight == 1.0 else weighted_rows(rows, weight)))
                if bounds is not None:
                    bounds_each.append((t.name, bounds))
            rows = TaskRows(*(_stack(list(x), n) for x in zip(*(r for _, r in rows_each), strict=True))) \
                if rows_each else TaskRows(np.zeros((0, n)), *(np.zeros(0),) * 5)
            if rows_each:
                projected, free_minv = project_level(NUMPY, free_minv, rows.jacobian, rows.acc_ff, rows.pd_force,
                                                     self.ill_conditioned, exact)
            else:
                projected = None
            bounds = BoundRows(*(_stack(list(x), n) for x in zip(*(b for _, b in bounds_each), strict=True))) \
                if bounds_each else None
            levels.append(Level(
                rows=rows,
                task_names=tuple(name for name, _ in rows_each),
                slices=_slices([len(r.error) for _, r in rows_each]),
                inertia_inv=projected.inertia_inv if projected else np.zeros((0, 0)),
                inertia=projected.inertia if projected else np.zeros((0, 0)),
                projected=projected.projected if projected else np.zeros((n, 0)),
                acc_des=projected.acc_des if projected else np.zeros(0),
                ill_conditioned=bool(projected.ill_conditioned) if projected else False,
                bounds=bounds,
                bound_names=tuple(name for name, _ in bounds_each),
                bound_slices=_slices([len(b.value) for _, b in bounds_each]),
            ))
        tau0 = self.posture.torque(terms) if self.posture else np.zeros(n)
        return Problem(q=terms.q, dq=terms.dq, t=terms.t, M=terms.M, Minv=terms.Minv, h=terms.h, g=terms.g,
                       levels=levels, tau0=tau0)


def weighted_rows(rows: TaskRows, weight: float) -> TaskRows:
    """Rows scaled by a task weight: a shared level then minimises Σ w_i² ‖violation_i‖²."""
    return TaskRows(rows.jacobian * weight, rows.bias * weight, rows.acc_ff * weight, rows.pd_force / weight,
                    rows.error, rows.error_rate)
