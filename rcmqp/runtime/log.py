"""Preallocated time series of a run, saved as ``log.npz``."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from rcmqp.runtime.controller import Controller


class RunLog:
    """Per-step record: time [s], q [rad], dq [rad/s], command torque without gravity and the
    controller model's gravity torque [N m],
    tip error x − x_d [m], RCM residual [m], trocar / tool-reference / tip positions [m], compute
    time [s], backend status, and the acceleration mismatch of each level (designed vs simulated,
    when the robot reports its joint acceleration).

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
        self._frames: tuple[Controller, int, int] | None = None  # (controller, ref id, tip id), cached

    def record(self, k: int, controller: Controller, command: np.ndarray, compute_time: float, io) -> None:
        """Store step ``k``: the controller's last evaluation, the sent ``command`` [N m] and the
        step's ``compute_time`` [s]; ``io.simulation`` (if any) gives the realised acceleration."""
        problem = controller.problem
        if self._frames is None or self._frames[0] is not controller:
            model, robot = controller.robot.model, controller.robot
            self._frames = (controller, model.getFrameId(robot.ref_frame), model.getFrameId(robot.tip_frame))
        _, ref_id, tip_id = self._frames
        self._record_tasks(k, problem)
        terms = controller.terms
        constraint = problem.levels[0]
        rcm = constraint.slices[0]
        self.t[k] = problem.t
        self.q[k] = problem.q
        self.dq[k] = problem.dq
        self.tau[k] = command
        self.gravity[k] = terms.g
        self.rcm_residual[k] = constraint.rows.error[rcm]
        if len(problem.levels) > 1:
            self.tip_error[k] = problem.levels[1].rows.error[:3]
        self.trocar[k] = controller.stack.levels[0][0].trocar_position(problem.t)
        self.p_ref[k] = terms.frame(ref_id).position
        self.p_tip[k] = terms.frame(tip_id).position
        self.compute_time[k] = compute_time
        self.status[k] = controller.backend.status
        simulation = getattr(io, "simulation", None)
        if simulation is not None:
            qacc = simulation.data.qacc
            self.constraint_acc_error[k] = (constraint.jacobian @ qacc + constraint.bias - constraint.acc_des)[rcm]
            if len(problem.levels) > 1:
                task = problem.levels[1]
                self.task_acc_error[k] = (task.jacobian @ qacc + task.bias - task.acc_des)[:3]
        self.count = k + 1

    def _record_tasks(self, k: int, problem) -> None:
        """Each task's error and each bounded task's value at step ``k``."""
        for level in problem.levels:
            for name, sl in zip(level.task_names, level.slices, strict=True):
                row = self.task_errors.get(name)
                if row is None:
                    row = self.task_errors[name] = np.full((self.steps, sl.stop - sl.start), np.nan)
                row[k] = level.rows.error[sl]
            if level.bounds is None:
                continue
            for name, sl in zip(level.bound_names, level.bound_slices, strict=True):
                row = self.bound_values.get(name)
                if row is None:
                    row = self.bound_values[name] = np.full((self.steps, sl.stop - sl.start), np.nan)
                row[k] = level.bounds.value[sl]

    def note_stop(self, reason: str, step: int) -> None:
        """Record why and at which (0-based) step the run stopped early."""
        self.stop_reason = reason
        self.stop_step = step

    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded steps; with an early stop also ``stop_reason`` (str) and ``stop_step``."""
        c = self.count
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
