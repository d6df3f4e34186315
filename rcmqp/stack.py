"""A task stack in priority order: constraint level, task level, null-space posture."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.problem import Level, Problem
from rcmqp.tasks.base import RowTask, TaskRows
from rcmqp.tasks.nullspace import NullSpaceImpedance
from rcmqp.terms import ModelTerms


def _stack_rows(rows: list[TaskRows]) -> TaskRows:
    if len(rows) == 1:
        return rows[0]
    return TaskRows(*(np.vstack(x) if x[0].ndim == 2 else np.concatenate(x) for x in zip(*rows, strict=True)))


def _inverse(matrix: np.ndarray, rank_deficient: bool) -> np.ndarray:
    if rank_deficient:
        return np.linalg.pinv(matrix, rcond=1e-9, hermitian=True)
    return np.linalg.inv(matrix)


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
            x = free_minv @ J.T
            inertia_inv = J @ x
            acc_des = rows.acc_ff + inertia_inv @ rows.pd_force
            offsets = np.cumsum([0] + [len(r.error) for r in rows_each])
            slices = tuple(slice(a, b) for a, b in itertools.pairwise(offsets))
            levels.append(Level(rows, tuple(t.name for t in tasks), slices, inertia_inv, acc_des))
            if i == 0:
                lam_c = _inverse(inertia_inv, self._rank_deficient[0])
                free_minv = terms.Minv - x @ lam_c @ x.T
        tau0 = self.posture.torque(terms) if self.posture else np.zeros(n)
        return Problem(
            q=terms.q, dq=terms.dq, t=terms.t, M=terms.M, Minv=terms.Minv, h=terms.h, g=terms.g,
            levels=levels, tau0=tau0, constraint_inertia=lam_c, free_inverse_inertia=free_minv,
        )
