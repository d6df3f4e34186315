"""Preallocated time series of a run, saved as ``log.npz``."""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.lib.stride_tricks import as_strided

from rcmqp.runtime.controller import Controller
from rcmqp.tasks.rcm import RCM

SNAPSHOT_CHUNK = 1024
"""Steps of memory snapshots kept before they are cut into the per-quantity arrays (bounds the
snapshot memory on long runs; one cut costs a few tens of µs)."""

SNAPSHOT_MAX_SIZE = 4096
"""Largest memory [float64 values] copied per step as a snapshot; behind larger buffers each
quantity is copied instead."""


def worst_residual(residuals: list[np.ndarray]) -> np.ndarray:
    """The residual of largest norm among ``residuals`` (the first on a tie)."""
    worst = residuals[0]
    for residual in residuals[1:]:
        if residual.dot(residual) > worst.dot(worst):
            worst = residual
    return worst


def _flat_root(x: np.ndarray) -> np.ndarray | None:
    """The contiguous float64 memory ``x`` is a view of, flat (None if there is none)."""
    root = x
    while isinstance(root.base, np.ndarray):
        root = root.base
    if root.dtype != np.float64 or not root.flags.c_contiguous:
        return None
    return root.reshape(-1)


class _Snapshot:
    """The memory behind a fixed set of arrays (views of a few flat buffers, as a compiled
    backend's problem is), copied whole in one call per step; the arrays' values of those steps
    are cut out of the copies afterwards, :data:`SNAPSHOT_CHUNK` steps at a time."""

    def __init__(self, roots: list[np.ndarray], places: list[tuple[int, tuple, tuple]]) -> None:
        """places: per array, its element offset in a row of the copies, shape and strides [bytes]."""
        self.roots = roots
        rows = self.rows = np.zeros((SNAPSHOT_CHUNK, sum(r.size for r in roots)))
        self._row = list(rows)  # the rows as views, made once
        # each array's values in every row, as one view of the copies (None: an empty array)
        self.values = [as_strided(rows[:, offset:], (SNAPSHOT_CHUNK, *shape), (rows.strides[0], *strides),
                                  writeable=False) if np.prod(shape) else None for offset, shape, strides in places]
        self.start = self.stop = 0  # steps start..stop−1 are in rows[0 : stop − start]

    @classmethod
    def of(cls, arrays: list[np.ndarray]) -> _Snapshot | None:
        """A snapshot of the memory behind ``arrays`` (None if one of them is not a view of
        contiguous float64 memory)."""
        roots: dict[int, tuple[int, np.ndarray]] = {}  # address → (element offset in a row, flat root)
        places = []
        size = 0
        for x in arrays:
            if x.size == 0:
                places.append((0, x.shape, x.strides))
                continue
            root = _flat_root(x)
            if root is None:
                return None
            address = root.ctypes.data
            if address not in roots:
                roots[address] = (size, root)
                size += root.size
            offset, _ = roots[address]
            places.append((offset + (x.ctypes.data - address) // 8, x.shape, x.strides))
        if size > SNAPSHOT_MAX_SIZE:
            return None
        return cls([root for _, root in roots.values()], places)

    def take(self, k: int, dests: list[np.ndarray]) -> None:
        """Copy the memory of step ``k``."""
        i = k - self.start
        if k != self.stop or i == SNAPSHOT_CHUNK:  # not the next step, or the chunk is full
            self.cut(dests)
            self.start, i = k, 0
        np.concatenate(self.roots, out=self._row[i])
        self.stop = k + 1

    def cut(self, dests: list[np.ndarray]) -> None:
        """Write the steps taken so far into ``dests`` (arrays (steps, *shape), one per array) and
        forget them."""
        count = self.stop - self.start
        if count:
            for dest, values in zip(dests, self.values, strict=True):
                if values is not None:
                    dest[self.start:self.stop] = values[:count]
        self.start = self.stop


@dataclass
class _Plan:
    """Where :meth:`RunLog.record` puts each step's values (made at the first step of a controller).

    The arrays of :meth:`RunLog._sources` are copied into their ``dests`` each step; while the
    controller hands out the same problem, model gravity and frames as at the first step
    (``fixed``: a compiled backend's views, refreshed in place), ``snapshot`` copies the memory
    behind them instead.
    """

    controller: Controller
    rcm: RCM  # the first task of the constraint level: its trocar is logged
    bounds: list[int]  # the levels with bounds
    ref: int  # frame ids of the tool reference point and the tip
    tip: int
    qacc: np.ndarray | None  # the simulation's joint acceleration (a view), if there is one
    dests: list[np.ndarray]  # per source, (steps, *shape)
    acc_inputs: list[tuple[np.ndarray, np.ndarray, np.ndarray]]  # of the first two levels: J, bias, acc_des
    acc_errors: list[np.ndarray]  # of the first two levels, (steps, rows): J q̈ + bias − acc_des
    qacc_log: np.ndarray | None  # (steps, n)
    monitored: list[np.ndarray]  # the dests of the monitored RCM residuals (columns of the level errors)
    fixed: tuple  # the problem, gravity and frames of the first step
    snapshot: _Snapshot | None = None
    monitored_views: list[np.ndarray] = field(default_factory=list)  # the same columns of the first step's sources
    tip_view: np.ndarray | None = None  # the first step's tip position source


class RunLog:
    """Per-step record: time [s], q [rad], dq [rad/s], command torque without gravity and the
    controller model's gravity torque [N m],
    tip error x − x_d [m], RCM residual [m], trocar / tool-reference / tip positions [m], compute
    time [s], backend status, and the acceleration mismatch of the first two levels (designed vs
    simulated, when the robot reports its joint acceleration: their jacobian, bias and desired
    acceleration and q̈ are stored each step, the mismatch is computed for all steps by :meth:`arrays`).

    Every task of every level is recorded too: ``task_errors[name]`` (steps, size) holds the error
    x − x_d of each equality task, ``bound_values[name]`` (steps, bound_size) the bounded quantity of
    each inequality task (e.g. a distance [m]); in :meth:`arrays` they appear as ``error:<name>``
    and ``bound:<name>``.

    A backend that hands out the same problem object at consecutive steps refreshes its arrays in
    place (the compiled backends' problem of views); then each step copies the few buffers behind
    them in one call and the per-quantity arrays are filled from those copies in batches: call
    :meth:`flush` (:meth:`arrays` and :func:`~rcmqp.runtime.loop.run_loop` do) before reading the
    attributes. ``snapshot=False`` copies every quantity each step instead (the same numbers).
    """

    def __init__(self, steps: int, n: int, rcm_size: int, snapshot: bool = True) -> None:
        self.steps = steps
        self.snapshot = snapshot
        self.t = np.zeros(steps)
        self.q = np.zeros((steps, n))
        self.dq = np.zeros((steps, n))
        self.tau = np.zeros((steps, n))
        self.gravity = np.zeros((steps, n))
        self.tip_error = np.zeros((steps, 3))
        self.rcm_residual = np.zeros((steps, rcm_size))
        self.trocar = np.zeros((steps, 3))
        self.p_ref = np.zeros((steps, 3))
        self.p_tip = np.zeros((steps, 3))
        self.compute_time = np.zeros(steps)
        self.status: list[str] = [""] * steps
        self.constraint_acc_error = np.full((steps, rcm_size), np.nan)
        self.task_acc_error = np.full((steps, 3), np.nan)
        self.task_errors: dict[str, np.ndarray] = {}
        self.bound_values: dict[str, np.ndarray] = {}
        self.count = 0
        self.stop_reason: str | None = None
        self.stop_step: int | None = None
        self._plan: _Plan | None = None

    @staticmethod
    def _sources(problem, terms, plan: _Plan) -> list[np.ndarray]:
        """The arrays recorded at each step, in the order of ``plan.dests``."""
        levels = problem.levels
        out = [level.rows.error for level in levels]
        out += [levels[i].bounds.value for i in plan.bounds]
        out += [problem.q, problem.dq, problem.g, problem.frames[plan.ref].position, problem.frames[plan.tip].position]
        if plan.qacc is not None:
            out.append(plan.qacc)
            for level in levels[:2]:
                out += [level.jacobian, level.bias, level.acc_des]
        return out

    def record(self, k: int, controller: Controller, command: np.ndarray, compute_time: float, io) -> None:
        """Store step ``k``: the controller's last evaluation, the sent ``command`` [N m] and the
        step's ``compute_time`` [s]; ``io.simulation`` (if any) gives the realised acceleration."""
        problem = controller.problem
        terms = controller.terms
        plan = self._plan
        if plan is None or plan.controller is not controller:
            self.flush()
            plan = self._plan = self._bind(controller, problem, terms, getattr(io, "simulation", None))
            snapshot = None  # the first step is copied quantity by quantity
        else:
            snapshot = plan.snapshot
        if snapshot is not None and (problem is plan.fixed[0] and problem.g is plan.fixed[1]
                                     and problem.frames[plan.ref] is plan.fixed[2]
                                     and problem.frames[plan.tip] is plan.fixed[3]):
            snapshot.take(k, plan.dests)
        else:
            if snapshot is not None:  # not the first step's problem again: copy each quantity from now on
                snapshot.cut(plan.dests)
                plan.snapshot = None
            for dest, source in zip(plan.dests, self._sources(problem, terms, plan), strict=True):
                dest[k] = source
        t = problem.t
        self.t[k] = t
        self.tau[k] = command
        self.trocar[k] = plan.rcm.trocar_position(t)
        self.compute_time[k] = compute_time
        self.status[k] = controller.backend.status
        self.count = k + 1

    def monitored(self) -> tuple[np.ndarray, np.ndarray]:
        """What the task-space monitor checks at the last recorded step: the RCM residual of
        largest norm over every RCM task of the stack (one per tool) [m] and the tip position [m]."""
        plan = self._plan
        if plan.snapshot is not None and plan.snapshot.stop == self.count:  # the sources hold that step
            views = plan.monitored_views
            return views[0] if len(views) == 1 else worst_residual(views), plan.tip_view
        k = self.count - 1
        return worst_residual([dest[k] for dest in plan.monitored]), self.p_tip[k]

    def flush(self) -> None:
        """Fill the per-quantity arrays of the steps recorded as memory snapshots."""
        plan = self._plan
        if plan is not None and plan.snapshot is not None:
            plan.snapshot.cut(plan.dests)

    def _bind(self, controller: Controller, problem, terms, simulation) -> _Plan:
        """Where each step's values go, for this controller's problem layout: each level's error
        rows (and bounded values) in one array per level, the per-task arrays and the RCM
        residual / tip error as column views of them."""
        levels = problem.levels
        steps, robot = self.steps, controller.robot
        errors = [np.full((steps, level.size), np.nan) for level in levels]
        bound_levels = [i for i, level in enumerate(levels) if level.bounds is not None]
        bounds = [np.full((steps, len(levels[i].bounds.value)), np.nan) for i in bound_levels]
        for level, array in zip(levels, errors, strict=True):
            for name, sl in zip(level.task_names, level.slices, strict=True):
                self.task_errors[name] = array[:, sl]
        for i, array in zip(bound_levels, bounds, strict=True):
            for name, sl in zip(levels[i].bound_names, levels[i].bound_slices, strict=True):
                self.bound_values[name] = array[:, sl]
        self.rcm_residual = errors[0][:, levels[0].slices[0]]
        tip_rows = levels[1].size if len(levels) > 1 else 0
        if tip_rows >= 3:
            self.tip_error = errors[1][:, :3]
        elif tip_rows:
            self.tip_error = np.full((steps, 3), np.nan)  # a level 2 of fewer than three rows is no tip
        qacc = None if simulation is None else simulation.data.qacc
        acc_errors = [np.full((steps, level.size), np.nan) for level in levels[:2]] if qacc is not None else []
        acc_inputs = [(np.full((steps, level.size, robot.n), np.nan), np.full((steps, level.size), np.nan),
                       np.full((steps, level.size), np.nan)) for level in levels[:2]] if qacc is not None else []
        if acc_errors:
            self.constraint_acc_error = acc_errors[0][:, levels[0].slices[0]]
            if tip_rows >= 3:
                self.task_acc_error = acc_errors[1][:, :3]
        qacc_log = None if qacc is None else np.full((steps, robot.n), np.nan)
        dests = [*errors, *bounds, self.q, self.dq, self.gravity, self.p_ref, self.p_tip]
        if qacc_log is not None:
            dests.append(qacc_log)
            dests += [x for inputs in acc_inputs for x in inputs]
        # the monitored RCM residuals: the constraint level's first task, then every further RCM task
        where = {name: (i, sl) for i, level in enumerate(levels) for name, sl in zip(level.task_names, level.slices,
                                                                                     strict=True)}
        rcm_names = [task.name for task in controller.stack.row_tasks if isinstance(task, RCM)][1:]
        monitored = [(0, levels[0].slices[0])] + [where[name] for name in rcm_names]
        model = robot.model
        ref, tip = model.getFrameId(robot.ref_frame), model.getFrameId(robot.tip_frame)
        plan = _Plan(controller=controller, rcm=controller.stack.levels[0][0], bounds=bound_levels, ref=ref, tip=tip,
                     qacc=qacc, dests=dests, acc_inputs=acc_inputs, acc_errors=acc_errors, qacc_log=qacc_log,
                     monitored=[errors[i][:, sl] for i, sl in monitored],
                     fixed=(problem, problem.g, problem.frames[ref], problem.frames[tip]))
        if self.snapshot:
            sources = self._sources(problem, terms, plan)
            plan.snapshot = _Snapshot.of(sources)
            plan.monitored_views = [sources[i][sl] for i, sl in monitored]
            plan.tip_view = next(x for x, dest in zip(sources, dests, strict=True) if dest is self.p_tip)
        return plan

    def _fill_acc_errors(self) -> None:
        """The acceleration mismatch J q̈ + bias − acc_des of every recorded step, at once."""
        plan, c = self._plan, self.count
        if plan is None or plan.qacc_log is None:
            return
        qacc = plan.qacc_log[:c, :, None]
        for (jacobian, bias, acc_des), out in zip(plan.acc_inputs, plan.acc_errors, strict=True):
            out[:c] = np.matmul(jacobian[:c], qacc)[:, :, 0] + bias[:c] - acc_des[:c]

    def note_stop(self, reason: str, step: int) -> None:
        """Record why and at which (0-based) step the run stopped early."""
        self.stop_reason = reason
        self.stop_step = step

    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded steps; with an early stop also ``stop_reason`` (str) and ``stop_step``."""
        c = self.count
        self.flush()
        self._fill_acc_errors()
        names = ("t", "q", "dq", "tau", "gravity", "tip_error", "rcm_residual", "trocar", "p_ref", "p_tip",
                 "compute_time", "constraint_acc_error", "task_acc_error")
        out = {name: getattr(self, name)[:c] for name in names}
        out["status"] = np.array(self.status[:c])
        out.update({f"error:{name}": x[:c] for name, x in self.task_errors.items()})
        out.update({f"bound:{name}": x[:c] for name, x in self.bound_values.items()})
        if self.stop_reason is not None:
            out["stop_reason"] = np.array(self.stop_reason)
            out["stop_step"] = np.array(self.stop_step)
        return out

    def save(self, path: str | Path) -> Path:
        """Write the recorded part atomically (temporary file, then rename)."""
        return self.save_arrays(self.arrays(), path)

    @staticmethod
    def save_arrays(arrays: dict[str, np.ndarray], path: str | Path) -> Path:
        """Write ``arrays`` to ``path`` as .npz atomically (temporary file, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(f, **arrays)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return path


def write_json(path: str | Path, data: dict) -> None:
    """Write JSON atomically (temporary file, then rename; no temporary file is left on failure)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".json.tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
