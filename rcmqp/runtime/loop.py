"""The control loop at the robot boundary: read state, compute torque, make it safe, write it.

The same loop drives the MuJoCo simulation, the wall-clock-paced dry run (:class:`PacedRobot`) and
the real FR3 (:class:`rcmqp.runtime.franka.FrankaRobot`). Commands exclude gravity, as the FR3 takes them,
and every command passes the :class:`~rcmqp.runtime.safety.SafetyLayer` before it is written.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np
from tqdm import tqdm

from rcmqp.runtime.controller import Controller, check_state, valid_state
from rcmqp.runtime.log import RunLog, write_json
from rcmqp.runtime.safety import SafetyLayer, SafetyStop
from rcmqp.sim.simulation import Simulation
from rcmqp.solvers.base import Backend

SIMULATION_RAMP_TIME = 0.0
"""Ramp-in time [s] of the default safety layer of :func:`run_loop` (the plain simulation).

Off, so that the perfect-model simulation reproduces the controller exactly from the first step (a
0.5 s ramp raises the spiral's peak tip error from ~2e-6 m to ~2e-4 m); the robot and the dry run
use :data:`rcmqp.runtime.safety.DEFAULT_RAMP_TIME`. Rate limit, bounds, finite guard and watchdog are on in
every case.
"""


PROGRESS_CHUNK = 100
"""The progress bar is advanced every this many steps (a tqdm update costs about a microsecond)."""


class RobotIO(Protocol):
    """State in, torque out. ``dt`` is the control period [s].

    Optional: ``finish()`` ends the motion after the last (zero) command — a robot adapter has it;
    when present, :func:`run_loop` also ramps the command down to zero at the end of a normal run.
    """

    dt: float

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Joint positions [rad], velocities [rad/s], time [s]."""

    def write(self, command: np.ndarray) -> None:
        """Send joint torques [N m] without gravity."""


class SimulatedRobot:
    """:class:`RobotIO` of a :class:`~rcmqp.sim.simulation.Simulation`: one write is one step."""

    def __init__(self, simulation: Simulation) -> None:
        self.simulation = simulation
        self.dt = simulation.dt
        # unless a subclass extends them, read and write are the simulation's own methods (one
        # Python call less each at 1 kHz)
        if type(self).read is SimulatedRobot.read:
            self.read = simulation.state
        if type(self).write is SimulatedRobot.write:
            self.write = simulation.step

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        return self.simulation.state()

    def write(self, command: np.ndarray) -> None:
        self.simulation.step(command)


class PacedRobot:
    """Any :class:`RobotIO` paced to the wall clock: :meth:`read` waits for the next period.

    This is what ``readOnce`` does on the FR3 (it blocks until the next 1 kHz state arrives), so a
    dry run against the simulation measures the loop's step-time jitter as on the robot, while the
    simulated physics (one step per write) stays exactly that of the unpaced simulation.

    spin [s]: the last part of each wait is busy-waited instead of slept (Linux adds ~50 µs of
    timer slack to every sleep). A period that is missed entirely is counted in ``missed`` and the
    schedule restarts from now, as the robot would drop that cycle.
    """

    def __init__(self, io: RobotIO, spin: float = 1e-4) -> None:
        self.io = io
        self.dt = io.dt
        self.spin = spin
        self.simulation = getattr(io, "simulation", None)
        self.missed = 0
        self._deadline: float | None = None

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        now = time.perf_counter()
        if self._deadline is None:
            self._deadline = now
        else:
            self._deadline += self.dt
            if now > self._deadline + self.dt:
                self.missed += int((now - self._deadline) // self.dt)
                self._deadline = now
            remaining = self._deadline - now - self.spin
            if remaining > 0:
                time.sleep(remaining)
            while time.perf_counter() < self._deadline:
                pass
        return self.io.read()

    def write(self, command: np.ndarray) -> None:
        self.io.write(command)

    def finish(self) -> None:
        """Nothing to end in a simulation; present so the dry run rehearses the robot's end."""
        finish = getattr(self.io, "finish", None)
        if finish is not None:
            finish()


def _stop_safely(io: RobotIO, safety: SafetyLayer, state_pending: bool = False) -> str | None:
    """Bring the command to zero at the rate limit (one read before each write, as the robot
    needs; ``state_pending``: a state was read but not yet answered, so the first write needs no
    read), then ``finish`` the io if it can. Returns a note if that failed (the robot may have
    stopped already)."""
    note = None
    try:
        for i, command in enumerate(safety.stop_sequence(io.dt)):
            if i > 0 or not state_pending:
                io.read()
            io.write(command)
    except BaseException as err:  # a second Ctrl-C or a dead connection: nothing more we can send
        note = f"ramp-down to zero failed ({type(err).__name__}: {err})"
    finish = getattr(io, "finish", None)
    if finish is not None:
        try:
            finish()
        except Exception as err:
            note = f"{note}; " if note else ""
            note += f"finish failed ({type(err).__name__}: {err})"
    return note


def simulation_safety(controller: Controller) -> SafetyLayer:
    """The safety layer of a simulated run: the controller robot's torque and torque-rate limits,
    ramp-in :data:`SIMULATION_RAMP_TIME`."""
    return SafetyLayer.from_limits(controller.robot.limits, ramp_time=SIMULATION_RAMP_TIME)


def _command_of(controller: Controller) -> Callable[[np.ndarray, np.ndarray, float], np.ndarray]:
    """(q, q̇, t) → the command without gravity [N m]: ``controller.command_unchecked``, or its two
    steps where a subclass or wrapper replaces either (``step_unchecked``, ``torque_without_gravity``)."""
    step, without_gravity = controller.step_unchecked, controller.torque_without_gravity
    if (getattr(step, "__func__", None) is Controller.step_unchecked
            and getattr(without_gravity, "__func__", None) is Controller.torque_without_gravity):
        return controller.command_unchecked
    return lambda q, dq, t: without_gravity(step(q, dq, t))


def sent_command_hook(controller: Controller) -> Callable[[np.ndarray], None] | None:
    """``controller.command_sent``, or None when it ends in the backend's base hook (which does nothing)."""
    hook = controller.command_sent
    if (getattr(hook, "__func__", None) is Controller.command_sent
            and getattr(controller.backend.command_sent, "__func__", None) is Backend.command_sent):
        return None
    return hook


def run_loop(
    controller: Controller,
    io: RobotIO,
    steps: int,
    log: RunLog,
    progress: bool = True,
    safety: SafetyLayer | None = None,
    log_path: str | Path | None = None,
) -> RunLog:
    """Run ``steps`` control periods; every step is recorded in ``log`` (with its compute time).

    Each state read is checked once (finite, of the controller's shape: the safety layer's and
    the controller's input checks in one), then ``controller.command_unchecked`` computes the torque
    without gravity (``step_unchecked`` and ``torque_without_gravity`` where a subclass or wrapper
    replaces either).

    Each command goes through ``safety`` (default: :func:`simulation_safety`); its
    counters and timing report stay on the layer (``safety.report()``). During the ramp-in the
    controller's clock is held at 0 (it sees time max(t − ramp_time, 0)), so the command ramps in
    while the references stay at their start; give ``steps`` that include the ramp (as
    :func:`run_session` does). If ``log_path`` is given the log
    is saved there (atomically) however the loop ends.

    Ends early by

    - a non-finite state or command, or a task-space monitor condition (RCM residual above its
      threshold, tip outside its box; checked on the logged step): the command is ramped to zero
      at the rate limit (the FR3 then holds the arm under its own gravity compensation), the
      reason and step go to the safety layer and the log, and :class:`SafetyStop` is raised;
    - Ctrl-C (``KeyboardInterrupt``) or any other exception in the controller or the io: the
      same safe stop, the log so far is saved, then the exception propagates.
    """
    if safety is None:
        safety = simulation_safety(controller)
    safety.reset()
    dt = io.dt
    hold = safety.ramp_time
    robot_end = getattr(io, "finish", None) is not None
    bar = tqdm(total=steps, disable=not progress, unit="step", mininterval=0.5, desc="control loop")
    has_gravity = hasattr(io, "gravity")  # the robot's own gravity model (else the controller's)
    read, write, clock = io.read, io.write, time.perf_counter  # bound once: the loop body runs at 1 kHz
    finite_state, safe, watch, monitor = safety.check_state, safety.filter, safety.watch, safety.monitor
    n, command_of, command_sent = controller.robot.n, _command_of(controller), sent_command_hook(controller)
    record, monitored, terms = log.record, log.monitored, controller.terms
    k = 0
    pending = False  # a state was read and awaits its command
    previous_read: float | None = None
    try:
        for k in range(steps):
            q, dq, t = read()
            pending = True
            read_done = clock()
            if not valid_state(n, q, dq, t):  # the usual state passes one check; else the safety layer's
                reason = finite_state(q, dq, t)  # finite guard, then the controller's input check say why
                if reason is not None:
                    raise SafetyStop(reason, k)
                check_state(n, q, dq, t)
            start = clock()
            command = command_of(q, dq, t - hold if t > hold else 0.0)  # max(t − hold, 0)
            elapsed = clock() - start
            command = safe(command, k, dt, io.gravity if has_gravity else terms.g)
            write_call = clock()
            write(command)
            pending = False
            if command_sent is not None:
                command_sent(command)
            write_done = clock()
            record(k, controller, command, elapsed, io)
            if monitor is not None:  # the task-space monitor on the logged step
                reason = monitor.check(*monitored())
                if reason is not None:
                    raise SafetyStop(reason, k)
            if k % PROGRESS_CHUNK == PROGRESS_CHUNK - 1:
                bar.update(PROGRESS_CHUNK)
            end = clock()
            watch(write_call - read_done, (write_call - read_done) + (end - write_done),
                  None if previous_read is None else read_done - previous_read)
            previous_read = read_done
        k = steps
        bar.update(steps - bar.n)
        if robot_end:
            note = _stop_safely(io, safety)
            if note is not None:
                safety.note_stop(f"end of run; {note}", k)
    except SafetyStop as stop:
        note = _stop_safely(io, safety, pending)
        reason = stop.reason if note is None else f"{stop.reason}; {note}"
        safety.note_stop(reason, k)
        log.note_stop(reason, k)
        path = log.save(log_path) if log_path is not None else None
        raise SafetyStop(reason, k, path) from None
    except BaseException as err:
        note = _stop_safely(io, safety, pending)
        what = "interrupted (Ctrl-C)" if isinstance(err, KeyboardInterrupt) else f"{type(err).__name__}: {err}"
        safety.note_stop(what if note is None else f"{what}; {note}", k)
        log.note_stop(safety.stop_reason, k)
        if log_path is not None:
            log.save(log_path)
        raise
    finally:
        bar.close()
        log.flush()
    if log_path is not None:
        log.save(log_path)
    return log


def run_loop_until_stopped(controller: Controller, io: RobotIO, steps: int, log: RunLog, progress: bool = True,
                           safety: SafetyLayer | None = None) -> SafetyStop | None:
    """:func:`run_loop` that returns a :class:`SafetyStop` instead of raising it (None: the run
    completed); the stop's reason and step are in ``log`` too. For simulations that write their
    results whether or not they stopped."""
    try:
        run_loop(controller, io, steps, log, progress, safety)
    except SafetyStop as stop:
        return stop
    return None


def run_session(
    controller: Controller,
    io: RobotIO,
    steps: int,
    safety: SafetyLayer,
    out: str | Path | None = None,
    progress: bool = True,
    name: str = "robot",
    alpha: float = float("nan"),
) -> tuple[dict[str, np.ndarray], dict]:
    """One robot or dry run: :func:`run_loop` with ``safety``, then metrics and the safety report.

    ``steps`` is the scenario's length; the ramp-in (``safety.ramp_time``, references held at
    their start) is added before it.

    Returns (log arrays, metrics); metrics are :func:`rcmqp.app.metrics.summarize`'s plus ``"safety"``
    (:meth:`SafetyLayer.report`) and, for a paced or real robot, ``"missed_cycles"``. With ``out``,
    writes ``log.npz`` (also, atomically, when the run stops early or is interrupted: the log so far)
    and ``metrics.json``; an early stop still raises after writing.
    """

    from rcmqp.app.metrics import run_metrics

    steps += round(safety.ramp_time / io.dt)
    log = RunLog(steps, controller.robot.n, controller.problem_size_rcm())
    out = Path(out) if out is not None else None
    log_path = out / "log.npz" if out is not None else None

    def metrics() -> dict:
        arrays = log.arrays()
        wall = safety.timing.wall
        result = (run_metrics(arrays, io.dt, wall, controller.backend.name, alpha, controller.robot.limits)
                  if log.count else {"steps": 0})
        result["safety"] = safety.report()
        missed = getattr(io, "missed", getattr(io, "lost_cycles", None))
        if missed is not None:
            result["missed_cycles"] = int(missed)
        if out is not None:
            write_json(out / "metrics.json", result)
        return result

    try:
        run_loop(controller, io, steps, log, progress, safety, log_path)
    except BaseException:
        metrics()
        raise
    return log.arrays(), metrics()
