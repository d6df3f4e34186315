"""One control step's stack as a :class:`Problem`, written once in ``ops``: numpy per step, casadi when traced."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

from rcmqp.formulation.levels import project_level
from rcmqp.formulation.problem import Level, Problem
from rcmqp.model.terms import FrameState
from rcmqp.tasks.base import BoundRows, RowTask, TaskRows


class StepInputs(NamedTuple):
    """What a step is evaluated from: state q [rad], q̇ [rad/s], t [s]; M, M⁻¹, h, g; the frames by id;
    each task's signal and parameters by task name; the control period dt [s]."""

    q: Any
    dq: Any
    t: Any
    M: Any
    Minv: Any
    h: Any
    g: Any
    frames: Mapping[int, FrameState]
    signals: Mapping[str, Any]
    params: Mapping[str, Any]
    dt: float


def evaluate(ops, stack, inputs: StepInputs) -> Problem:
    """Every level's rows, bounds, projection and desired acceleration, and the posture torque τ_0."""
    n = inputs.q.shape[0]
    minv = free = inputs.Minv
    levels: list[Level] = []
    for i, (tasks, layout) in enumerate(zip(stack.levels, stack.layouts, strict=True)):
        rows, bounds = _level_rows(ops, tasks, inputs)
        if rows is None:
            empty = ops.zeros(0)
            levels.append(Level(TaskRows(ops.zeros(0, n), *(empty,) * 5), (), (), ops.zeros(0, 0), ops.zeros(0, 0),
                                ops.zeros(n, 0), empty, False, bounds, layout.bound_names, layout.bound_slices))
            continue
        exact = None if ops.is_symbolic else stack.exact_inverses[i]
        p, free = project_level(ops, minv, free, rows.jacobian, rows.acc_ff, rows.pd_force, stack.ill_conditioned,
                                exact, last=i == stack.last_projected)
        levels.append(Level(rows, layout.names, layout.slices, *p, bounds, layout.bound_names, layout.bound_slices))
    posture = stack.posture
    tau0 = posture.torque(inputs.q, inputs.dq, inputs.params[posture.name]) if posture else ops.zeros(n)
    return Problem(inputs.q, inputs.dq, inputs.t, inputs.M, minv, inputs.h, inputs.g, levels, tau0, inputs.frames)


def task_rows(ops, task: RowTask, inputs: StepInputs) -> tuple[TaskRows | None, BoundRows | None]:
    """One task's equality rows (weighted by its ``weight``) and inequality rows, None where it has none."""
    frames = [inputs.frames[i] for i in task.frame_ids]
    rows, bounds = task.rows_and_bounds(ops, frames, inputs.q, inputs.dq, inputs.signals[task.name],
                                        inputs.params[task.name], inputs.dt)
    return (rows if rows is None or task.weight == 1.0 else weighted_rows(rows, task.weight)), bounds


def _level_rows(ops, tasks: list[RowTask], inputs: StepInputs) -> tuple[TaskRows | None, BoundRows | None]:
    """A level's tasks' rows and bounds, each stacked in task order (None where no task has any)."""
    each = [task_rows(ops, t, inputs) for t in tasks]
    rows = [r for r, _ in each if r is not None]
    bounds = [b for _, b in each if b is not None]
    return (_stacked(ops, TaskRows, rows) if rows else None), (_stacked(ops, BoundRows, bounds) if bounds else None)


def _stacked(ops, kind, parts: list):
    """Row blocks of one kind (TaskRows or BoundRows: the Jacobian first) stacked field by field."""
    if len(parts) == 1:
        return parts[0]
    fields = list(zip(*parts, strict=True))
    return kind(ops.vstack(list(fields[0])), *(ops.concat(list(x)) for x in fields[1:]))


def weighted_rows(rows: TaskRows, weight: float) -> TaskRows:
    """Rows scaled by a task weight: a shared level then minimises Σ w_i² ‖violation_i‖²."""
    return TaskRows(rows.jacobian * weight, rows.bias * weight, rows.acc_ff * weight, rows.pd_force / weight,
                    rows.error, rows.error_rate)
