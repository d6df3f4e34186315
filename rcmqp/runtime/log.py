"""The run log: each step's problem residuals, state and command, in fixed-size chunks (kept or streamed)."""

from __future__ import annotations

import json
import math
import os
import tempfile
import weakref
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pinocchio as pin

from rcmqp.exceptions import InvalidInputError
from rcmqp.io import atomic_path
from rcmqp.runtime.logfile import CHUNK, LogFile, arrays_of, column_slices, read_log
from rcmqp.solvers.tank import tank_of
from rcmqp.tasks.rcm import RCM
from rcmqp.tasks.tip import TipTracking

SPILL_CHUNKS = 60
"""A log without a path keeps this many chunks (1 min at 1 kHz) in memory, then streams to a temporary file."""


def worst_residual(residuals: list[np.ndarray]) -> np.ndarray:
    """The residual of largest norm among ``residuals`` (the first on a tie; a non-finite one above any other)."""
    return max(residuals, key=_squared_norm)


def _squared_norm(residual: np.ndarray) -> float:
    """|residual|², inf where it is NaN (max would keep a finite one met before a NaN)."""
    norm = residual.dot(residual)
    return norm if norm == norm else math.inf


class RunLog:
    """Each step's level errors, error rates and bounds by task name, t, q, dq, command, gravity, compute time and
    status, in 1000-step chunks, in memory or streamed to ``path`` (HDF5); ``rcm``/``tip`` name the roles' tasks."""

    def __init__(self, *, path: str | Path | None = None, rcm: str | None = None, tip: str | None = None,
                 attrs: dict | None = None) -> None:
        self.path = None if path is None else Path(path)
        self.roles = {"rcm": rcm, "tip": tip}
        self.attrs = dict(attrs or {})
        self.count = 0
        self.writer_peak_rss_mb: float | None = None  # of the process that wrote the file
        self.stop_reason: str | None = None
        self.stop_step: int | None = None
        self.status_names: list[str] = [""]
        self._codes = {"": 0}
        self._chunks: list[np.ndarray] = []  # full chunks kept in memory (without a path)
        self._file = None if path is None else LogFile(self.path)
        self._controller = None
        self._problem = None
        self._rows: np.ndarray | None = None
        self._start = 0  # step of the current chunk's first row

    def _bind(self, controller, problem, io) -> None:
        """The row layout of this controller's problem; the task names of each level's columns."""
        simulation = getattr(io, "simulation", None)
        self._qacc = None if simulation is None else simulation.data.qacc
        tank = tank_of(controller.backend)
        self._tank = None if tank is None else tank.state  # [level, scale], updated in place each step
        self._scalars = np.zeros(3)  # t, compute time, status code of the step
        views = [("t", None, self._scalars[0, ...]), ("compute_time", None, self._scalars[1, ...]),
                 ("status", None, self._scalars[2, ...])]
        if self._tank is not None:  # 0-d views: [i, ...] indexes without copying
            views[:0] = [("tank_level", None, self._tank[0, ...]), ("tank_scale", None, self._tank[1, ...])]
        self._fixed_tail = views
        self.layout = [(kind if i is None else f"{kind}:{i}", x.shape) for kind, i, x in self._sources(problem)]
        self.width = sum(int(np.prod(shape)) for _, shape in self.layout)
        self._columns = column_slices(self.layout)
        self._command_at = list(self._columns).index("tau")
        stack, robot = controller.stack, controller.robot
        for role, kind in (("rcm", RCM), ("tip", TipTracking)):
            if self.roles[role] is None:
                self.roles[role] = next((t.name for t in stack.row_tasks if isinstance(t, kind)), None)
        rcm = {t.name for t in stack.row_tasks if isinstance(t, RCM)}
        self._rcm_columns = [slice(self._columns[f"level_error:{i}"].start + s.start,
                                   self._columns[f"level_error:{i}"].start + s.stop)
                             for i, lv in enumerate(problem.levels)
                             for task, s in zip(lv.task_names, lv.slices, strict=True) if task in rcm]
        self._controller = controller
        model = robot.model
        self._tip_kinematics = (model, model.createData(), model.getFrameId(robot.tip_frame))
        levels = [{"tasks": list(lv.task_names), "slices": [[s.start, s.stop] for s in lv.slices],
                   "bounds": list(lv.bound_names), "bound_slices": [[s.start, s.stop] for s in lv.bound_slices]}
                  for lv in problem.levels]
        meta = {"levels": levels, "roles": self.roles, "dt": getattr(io, "dt", None), "n": len(problem.q),
                "limits": {k: getattr(robot.limits, k).tolist() for k in ("tau_max", "tau_rate_max", "q_min",
                                                                          "q_max", "dq_max")},
                "backend": controller.backend.name, **self.attrs}
        if self._file is not None:
            self._file.start(self.layout, meta)
        self.meta = meta
        self._rows = np.full((CHUNK, self.width), np.nan)

    def _sources(self, problem) -> list[tuple[str, int | None, np.ndarray]]:
        """(kind, level or None, array) of each part of a step's row, in order: column "kind:level" or "kind" (the
        command's place holds g until set); names are formatted once, at :meth:`_bind`."""
        levels, g = list(enumerate(problem.levels)), problem.g
        out = [("level_error", i, lv.rows.error) for i, lv in levels]
        out += [("level_error_rate", i, lv.rows.error_rate) for i, lv in levels]
        out += [("level_bound", i, lv.bounds.value) for i, lv in levels if lv.bounds is not None]
        out += [("q", None, problem.q), ("dq", None, problem.dq), ("gravity", None, g), ("tau", None, g)]
        if self._qacc is not None:  # Jᵀ: a compiled J is column-major
            out += [("qacc", None, self._qacc), *((kind, i, x) for i, lv in levels for kind, x in (
                ("jacobian_t", lv.rows.jacobian.T), ("bias", lv.rows.bias), ("acc_des", lv.acc_des)))]
        return out + self._fixed_tail

    def record(self, k: int, controller, command: np.ndarray, compute_time: float, io) -> None:
        """Store step ``k``: the controller's last problem and backend status, the sent ``command``
        [N m] and ``compute_time`` [s]; ``io.simulation`` (if any) gives the realised acceleration."""
        if controller is not self._controller:
            if self._controller is not None:
                raise InvalidInputError("RunLog: one log records one controller; make a new log for another")
            self._bind(controller, controller.problem, io)
        i = k - self._start
        while i >= CHUNK:
            self._flush_chunk()
            i = k - self._start
        problem = controller.problem
        if problem is not self._problem:  # a new problem object (the numpy backends'): its arrays, as 1-D views
            # where they exist (a C-contiguous array's reshape is one), else axis=None flattens each step
            flat = [x.reshape(-1) if x.ndim != 1 and x.flags.c_contiguous else x for *_, x in self._sources(problem)]
            self._problem, self._source_list = problem, flat
            self._axis = 0 if all(x.ndim == 1 for x in flat) else None
        sources = self._source_list
        sources[self._command_at] = command
        status = controller.backend.status
        code = self._codes.get(status)
        if code is None:
            code = self._codes[status] = len(self.status_names)
            self.status_names.append(status)
        scalars = self._scalars
        scalars[0], scalars[1], scalars[2] = problem.t, compute_time, code
        np.concatenate(sources, axis=self._axis, out=self._rows[i])
        self._last = i
        self.count = k + 1

    def monitored(self, tip: bool = False) -> tuple[np.ndarray | None, np.ndarray | None]:
        """At the last recorded step: the RCM residual of largest norm over the stack's RCM tasks [m]
        (None without one) and, if ``tip``, the tip position from q by forward kinematics [m]."""
        row = self._rows[self._last]
        residual = worst_residual([row[c] for c in self._rcm_columns]) if self._rcm_columns else None
        if not tip:
            return residual, None
        model, data, frame = self._tip_kinematics
        pin.forwardKinematics(model, data, row[self._columns["q"]])
        return residual, pin.updateFramePlacement(model, data, frame).translation.copy()

    def _flush_chunk(self) -> None:
        """Hand the current chunk to the file (or keep it) and start the next one."""
        rows = self._rows[:max(0, self.count - self._start)]
        if self._file is None and len(self._chunks) >= SPILL_CHUNKS:  # a long run: stream it from now on
            fd, name = tempfile.mkstemp(suffix=".h5", prefix="rcmqp-log-")
            os.close(fd)
            self.path = Path(name)
            weakref.finalize(self, self.path.unlink, missing_ok=True)
            self._file = LogFile(self.path)
            self._file.start(self.layout, self.meta)
            for chunk in self._chunks:
                self._file.append(chunk, self.status_names)
            self._chunks = []
        self._start += CHUNK
        if self._file is not None:
            self._file.append(rows, self.status_names)  # copied: the chunk is used again
            self._rows.fill(np.nan)
        else:
            self._chunks.append(rows)
            self._rows = np.full((CHUNK, self.width), np.nan)

    def note_stop(self, reason: str, step: int) -> None:
        """Record why and at which (0-based) step the run stopped early."""
        self.stop_reason = reason
        self.stop_step = step

    def close(self) -> None:
        """Write the last part chunk and the stop reason; close the file (waits for the writer)."""
        if self._file is not None:
            if self._rows is not None:
                self._file.append(self._rows[:max(0, self.count - self._start)], self.status_names)
            self._file.close(self.stop_reason, self.stop_step)
            self.writer_peak_rss_mb = self._file.peak_rss_mb
            self._file = None
            self._rows = None

    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded steps by name (``error:<task>``, ``bound:<name>``, ``t``, ``q``, …), with the RCM/tip views,
        ``p_ref``/``p_tip`` (tool reference and tip from q [m]) and ``trocar`` (the RCM task's p_c(t) [m])."""
        if self._controller is None:  # no step recorded: the stop (if any) alone
            stop = {} if self.stop_reason is None else {"stop_reason": np.array(self.stop_reason),
                                                       "stop_step": np.array(self.stop_step)}
            return {"t": np.zeros(0), **stop}
        if self._file is not None:
            raise InvalidInputError(f"RunLog: the log is still being written to {self.path}; close() it first")
        if self.path is not None:
            out = read_log(self.path)
        else:  # kept in memory
            rows = np.concatenate([*self._chunks, self._rows[:max(0, self.count - self._start)]])
            out = arrays_of(rows, self.layout, {**self.meta, "status_names": self.status_names},
                            self.stop_reason, self.stop_step)
        robot, q = self._controller.robot, out["q"]
        finite = np.isfinite(q).all(axis=1)
        p_ref, p_tip = out["p_ref"], out["p_tip"] = np.full((len(q), 3), np.nan), np.full((len(q), 3), np.nan)
        p_ref[finite], p_tip[finite] = frame_positions(robot, q[finite], [robot.ref_frame, robot.tip_frame])
        if "rcm_task" in out:
            task = self._controller.stack.task(str(out["rcm_task"]))
            out["trocar"] = np.array([task.trocar_position(t) for t in out["t"]]).reshape(-1, 3)
        return out

    def __getattr__(self, name: str) -> np.ndarray:
        """A recorded array by name (``log.q``, ``log.tip_error``, …; see :meth:`arrays`)."""
        if not name.startswith("_"):
            arrays = self.arrays()
            if name in arrays:
                return arrays[name]
        raise AttributeError(name)

    @property
    def task_errors(self) -> dict[str, np.ndarray]:
        return {k[6:]: v for k, v in self.arrays().items() if k.startswith("error:")}

    @property
    def bound_values(self) -> dict[str, np.ndarray]:
        return {k[6:]: v for k, v in self.arrays().items() if k.startswith("bound:")}

    def save(self, path: str | Path) -> Path:
        """Write the recorded part as .npz atomically (temporary file, then rename)."""
        robot = None if self._controller is None else self._controller.robot
        return self.save_arrays(self.arrays(), path, None if robot is None else robot.joint_names)

    @staticmethod
    def save_arrays(arrays: dict[str, np.ndarray], path: str | Path, joint_names: Sequence[str] | None = None) -> Path:
        """Write ``arrays`` to ``path`` as .npz atomically, with ``joint_names`` (if given), ``units`` (JSON)."""
        path = Path(path)
        extra = {"units": np.array(json.dumps({key: unit_of(key) for key in arrays}))}
        if joint_names is not None:
            extra["joint_names"] = np.array(list(joint_names))
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays, **extra)
        return path


UNITS = {"t": "s", "compute_time": "s", "q": "rad", "dq": "rad/s", "tau": "N m", "gravity": "N m",
         "tip_error": "m", "rcm_residual": "m", "trocar": "m", "p_ref": "m", "p_tip": "m", "status": "name",
         "rcm_task": "name", "tip_task": "name", "stop_reason": "text", "stop_step": "step (0-based)",
         "constraint_acc_error": "m/s^2", "task_acc_error": "m/s^2",
         "r": "N m", "free": "N m", "constrained": "N m", "sim_distance": "m", "tank_level": "J", "tank_scale": "1"}
"""Units of the log's arrays by name (the observer's too)."""

TASK_UNITS = {"error": "task units (m: RCM, tip, frame positions; rad: joints; 1: axis alignment)",
              "error_rate": "task units/s", "acc_error": "task units/s^2", "bound": "task units",
              "sim_lateral": "m", "work": "J", "audit": "J"}
"""Units of the per-task arrays (``<kind>:<task>``)."""


def unit_of(key: str) -> str:
    """The unit of log array ``key``."""
    kind, _, task = key.partition(":")
    return TASK_UNITS.get(kind, "") if task else UNITS.get(key, "")


def frame_positions(robot, q: np.ndarray, frames: list[str]) -> list[np.ndarray]:
    """World positions [m] of ``frames`` at each row of ``q`` (pinocchio forward kinematics), (steps, 3) each."""
    model = robot.model
    data = model.createData()
    ids = [model.getFrameId(name) for name in frames]
    out = [np.zeros((len(q), 3)) for _ in frames]
    for k, qk in enumerate(q):
        pin.forwardKinematics(model, data, qk)
        for frame, dest in zip(ids, out, strict=True):
            dest[k] = pin.updateFramePlacement(model, data, frame).translation
    return out
