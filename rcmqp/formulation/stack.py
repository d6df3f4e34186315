"""A task stack in priority order: constraint level, task level, null-space posture."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.linalg import lapack

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Level, Problem
from rcmqp.model.terms import ModelTerms
from rcmqp.tasks.base import RowTask, TaskRows
from rcmqp.tasks.nullspace import NullSpaceImpedance


def _stack_rows(rows: list[TaskRows]) -> TaskRows:
    if len(rows) == 1:
        return rows[0]
    return TaskRows(*(np.vstack(x) if x[0].ndim == 2 else np.concatenate(x) for x in zip(*rows, strict=True)))


_IDENTITY: dict[int, np.ndarray] = {}


def spd_inverse(matrix: np.ndarray) -> np.ndarray:
    """Inverse of a small symmetric positive-definite matrix (e.g. a task-space inertia inverse).

    Solves by Cholesky (LAPACK dposv): ~1 µs for a 3×3 where np.linalg.inv costs ~5 µs of call
    overhead. Falls back to np.linalg.inv (raising LinAlgError if singular) when the Cholesky
    factorisation fails.
    """
    n = matrix.shape[0]
    identity = _IDENTITY.get(n)
    if identity is None:
        identity = _IDENTITY[n] = np.eye(n)
    _, inverse, info = lapack.dposv(matrix, identity)
    if info != 0:
        return np.linalg.inv(matrix)
    return inverse


def _inverse(matrix: np.ndarray, rank_deficient: bool) -> np.ndarray:
    if rank_deficient:
        return np.linalg.pinv(matrix, rcond=1e-9, hermitian=True)
    return spd_inverse(matrix)


def _slices(rows_each: list[TaskRows]) -> tuple[slice, ...]:
    """Row range of each task in its level's stacked rows."""
    slices, start = [], 0
    for r in rows_each:
        stop = start + len(r.error)
        slices.append(slice(start, stop))
        start = stop
    return tuple(slices)


class TaskStack:
    """Ordered tasks: ``[constraint, task, posture]``.

    Each of the first entries is a row task (or a list of row tasks sharing one level); the
    first level is the constraint (e.g. RCM), the second the tracked tasks (e.g. the tip). An
    optional :class:`NullSpaceImpedance` comes last.
    """

    def __init__(self, tasks: Sequence[RowTask | Sequence[RowTask] | NullSpaceImpedance]) -> None:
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
        if not 1 <= len(self.levels) <= 2:
            raise InvalidInputError(f"a stack has one or two row levels (constraint, task); got {len(self.levels)}")
        names = [t.name for t in self.tasks]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise InvalidInputError(f"task names must be unique in a stack; repeated: {duplicates}")
        self._rank_deficient = [any(getattr(t, "residual", "") == "3d" for t in lv) for lv in self.levels]

    @property
    def tasks(self) -> list:
        tasks: list = [t for level in self.levels for t in level]
        return tasks + ([self.posture] if self.posture else [])

    def task(self, name: str):
        for t in self.tasks:
            if t.name == name:
                return t
        raise InvalidInputError(f"no task named {name!r}; the stack has {[t.name for t in self.tasks]}")

    def bind(self, terms: ModelTerms) -> None:
        for t in self.tasks:
            t.bind(terms)

    def reset(self, q: np.ndarray) -> None:
        for t in self.tasks:
            t.reset(q)

    def evaluate(self, terms: ModelTerms) -> Problem:
        """Rows of every level and their desired accelerations at ``terms``' state."""
        n = terms.robot.n
        levels: list[Level] = []
        free_minv = terms.Minv
        lam_c = np.zeros((0, 0))
        for i, tasks in enumerate(self.levels):
            rows_each = [t.rows(terms) for t in tasks]
            rows = _stack_rows(rows_each)
            J = rows.jacobian
            # ndarray.dot rather than @ on the per-step path: on arrays this small the matmul
            # ufunc's dispatch costs about twice as much as the product itself.
            x = free_minv.dot(J.T)
            inertia_inv = J.dot(x)
            acc_des = rows.acc_ff + inertia_inv.dot(rows.pd_force)
            levels.append(Level(rows, tuple(t.name for t in tasks), _slices(rows_each), inertia_inv, acc_des))
            if i == 0:
                lam_c = _inverse(inertia_inv, self._rank_deficient[0])
                free_minv = terms.Minv - x.dot(lam_c).dot(x.T)
        tau0 = self.posture.torque(terms) if self.posture else np.zeros(n)
        return Problem(
            q=terms.q, dq=terms.dq, t=terms.t, M=terms.M, Minv=terms.Minv, h=terms.h, g=terms.g,
            levels=levels, tau0=tau0, constraint_inertia=lam_c, free_inverse_inertia=free_minv,
        )
