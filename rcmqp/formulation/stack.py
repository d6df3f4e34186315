"""A task stack in strict priority order: level 1 (the constraint), level 2, …, level k, posture."""

from __future__ import annotations

from collections.abc import Sequence
from itertools import accumulate
from typing import NamedTuple

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.evaluate import StepInputs, evaluate
from rcmqp.formulation.levels import ILL_CONDITIONED
from rcmqp.formulation.ops import NUMPY
from rcmqp.formulation.problem import Problem
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.model.terms import ModelTerms
from rcmqp.tasks.base import RowTask
from rcmqp.tasks.nullspace import NullSpaceImpedance


def _slices(sizes: list[int]) -> tuple[slice, ...]:
    return tuple(slice(end - size, end) for size, end in zip(sizes, accumulate(sizes), strict=True))


def _pinv(matrix: np.ndarray) -> np.ndarray:
    return np.linalg.pinv(matrix, rcond=1e-9, hermitian=True)


class TaskStack:
    """Levels of row tasks in priority order (a task, or a list sharing a level), then an optional
    :class:`NullSpaceImpedance`: ``TaskStack([rcm, tip, [elbow, wrist], posture])``; ``limits`` for
    the backends that take them; ``ill_conditioned``: the damping threshold (docs/concepts.md)."""

    def __init__(
        self,
        tasks: Sequence[RowTask | Sequence[RowTask] | NullSpaceImpedance],
        limits: JointLimits | None = None,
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
        if limits is not None and not isinstance(limits, JointLimits):  # e.g. [] no longer means "none"
            raise InvalidInputError(f"TaskStack: limits must be a rcmqp.limits.JointLimits or None, got {limits!r}")
        self.limits = limits
        self.dt = 1e-3
        """Control period [s], taken from the model terms at :meth:`bind`."""
        self.ill_conditioned = ill_conditioned
        self.layouts = [LevelLayout.of(lv) for lv in self.levels]
        self.exact_inverses = [_pinv if any(getattr(t, "residual", "") == "3d" for t in lv) else None
                               for lv in self.levels]
        """Per level, the numpy inverse of a structurally rank-deficient level's Λ⁻¹ (else None)."""
        self.last_projected = max((i for i, lv in enumerate(self.levels) if any(t.size for t in lv)), default=-1)
        """The last level with equality rows (its projector P_k is not needed)."""

    @property
    def tasks(self) -> list:
        return self.row_tasks + ([self.posture] if self.posture else [])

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
        """The stack's :class:`Problem` at ``terms``' state (numpy: the tasks' signals and parameters now)."""
        t = terms.t
        inputs = StepInputs(terms.q, terms.dq, t, terms.M, terms.Minv, terms.h, terms.g, terms.frame_states,
                            {task.name: task.signal(t) for task in self.row_tasks},
                            {task.name: task.parameters() for task in self.tasks}, terms.dt)
        return evaluate(NUMPY, self, inputs)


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
