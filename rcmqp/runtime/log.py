"""Preallocated time series of a run, saved as ``log.npz``."""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rcmqp.runtime.controller import Controller
from rcmqp.tasks.rcm import RCM


@dataclass
class _Plan:
    """Where :meth:`RunLog.record` puts each step's values (made at the first step of a controller)."""

    controller: Controller
    rcm: RCM  # the first task of the constraint level: its trocar is logged
    errors: list[np.ndarray]  # per level (steps, rows)
    bounds: list[tuple[int, np.ndarray]]  # (level index, (steps, bound rows)) of levels with bounds
    ref: int  # frame ids of the tool reference point and the tip
    tip: int
    qacc: np.ndarray | None  # the simulation's joint acceleration (a view), if there is one
    qacc_log: np.ndarray | None  # (steps, n)
    acc_inputs: list[tuple[np.ndarray, np.ndarray, np.ndarray]]  # of the first two levels: J, bias, acc_des
    acc_errors: list[np.ndarray]  # of the first two levels, (steps, rows): J q̈ + bias − acc_des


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
    """

    def __init__(self, steps: int, n: int, rcm_size: int) -> None:
        self.steps = steps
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

    def record(self, k: int, controller: Controller, command: np.ndarray, compute_time: float, io) -> None:
        """Store step ``k``: the controller's last evaluation, the sent ``command`` [N m] and the
        step's ``compute_time`` [s]; ``io.simulation`` (if any) gives the realised acceleration."""
        problem = controller.problem
        plan = self._plan
        if plan is None or plan.controller is not controller:
            plan = self._plan = self._bind(controller, problem, getattr(io, "simulation", None))
        levels = problem.levels
        for level, errors in zip(levels, plan.errors, strict=True):
            errors[k] = level.rows.error
        for i, values in plan.bounds:
            values[k] = levels[i].bounds.value
        t = problem.t
        self.t[k] = t
        self.q[k] = problem.q
        self.dq[k] = problem.dq
        self.tau[k] = command
        self.trocar[k] = plan.rcm.trocar_position(t)
        terms = controller.terms
        self.gravity[k] = terms.g
        self.p_ref[k] = terms.frame(plan.ref).position
        self.p_tip[k] = terms.frame(plan.tip).position
        self.compute_time[k] = compute_time
        self.status[k] = controller.backend.status
        if plan.qacc_log is not None:  # the mismatch's inputs; the products for all steps in arrays()
            plan.qacc_log[k] = plan.qacc
            for level, (jacobian, bias, acc_des) in zip(levels, plan.acc_inputs, strict=False):
                jacobian[k] = level.jacobian
                bias[k] = level.bias
                acc_des[k] = level.acc_des
        self.count = k + 1

    def _bind(self, controller: Controller, problem, simulation) -> _Plan:
        """Where each step's values go, for this controller's problem layout: each level's error
        rows (and bounded values) in one array per level, the per-task arrays and the RCM
        residual / tip error as column views of them."""
        levels = problem.levels
        steps, robot = self.steps, controller.robot
        errors = [np.full((steps, level.size), np.nan) for level in levels]
        bounds = [(i, np.full((steps, len(level.bounds.value)), np.nan)) for i, level in enumerate(levels)
                  if level.bounds is not None]
        for level, array in zip(levels, errors, strict=True):
            for name, sl in zip(level.task_names, level.slices, strict=True):
                self.task_errors[name] = array[:, sl]
        for i, array in bounds:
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
        model = robot.model
        return _Plan(controller=controller, rcm=controller.stack.levels[0][0], errors=errors,
                     bounds=bounds, ref=model.getFrameId(robot.ref_frame), tip=model.getFrameId(robot.tip_frame),
                     qacc=qacc, qacc_log=None if qacc is None else np.full((steps, robot.n), np.nan),
                     acc_inputs=acc_inputs, acc_errors=acc_errors)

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
