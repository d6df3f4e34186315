"""The control loop at the robot boundary: read state, compute torque, make it safe, write it, log it."""

from __future__ import annotations

import itertools
import signal
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
from tqdm import tqdm

from rcmqp.exceptions import InvalidInputError, SimulationUnstableError
from rcmqp.io import write_json
from rcmqp.runtime.controller import Controller, check_state, valid_state
from rcmqp.runtime.log import RunLog
from rcmqp.runtime.safety import SafetyLayer, SafetyStop

if TYPE_CHECKING:  # the simulation is the 'sim' extra; the loop is core
    from rcmqp.sim.simulation import Simulation

SIMULATION_RAMP_TIME = 0.0
"""Ramp-in time [s] of the plain simulation's safety layer (off: the simulation reproduces the controller)."""

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""Signals that stop a session (ramp to zero, log closed, exit status 128 + signal)."""

_STOP_REQUESTS: list[int] = []
"""Stop signals received within :func:`stop_signals`, acted on by :func:`run_loop` at its next step."""


class Interrupted(KeyboardInterrupt):
    """A stop signal arrived (``signum``); handled as Ctrl-C."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__("Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name)


@contextmanager
def stop_signals() -> Iterator[None]:
    """Within: a stop signal is noted and :func:`run_loop` raises :class:`Interrupted` at the start of
    its next step (never between a write and its bookkeeping); a second one raises at once."""

    def handler(signum, frame):
        if _STOP_REQUESTS:
            raise Interrupted(signum)
        _STOP_REQUESTS.append(signum)

    if threading.current_thread() is not threading.main_thread():  # signals reach the main thread only
        yield
        return
    _STOP_REQUESTS.clear()
    previous = {s: signal.signal(s, handler) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        _STOP_REQUESTS.clear()


PROGRESS_CHUNK = 100
"""The progress bar is advanced every this many steps."""


class RobotIO(Protocol):
    """State in, torque out, period ``dt`` [s]; an optional ``finish()`` ends the motion (then a normal
    run also ends with a ramp to zero)."""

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
        # unless a subclass extends them, read and write are the simulation's own methods
        if type(self).read is SimulatedRobot.read:
            self.read = simulation.state
        if type(self).write is SimulatedRobot.write:
            self.write = simulation.step

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        return self.simulation.state()

    def write(self, command: np.ndarray) -> None:
        self.simulation.step(command)


class PacedRobot:
    """Any :class:`RobotIO` paced to the wall clock as ``readOnce`` is on the FR3; the last ``spin`` [s]
    of each wait is busy-waited, a period missed entirely is counted in ``missed`` (docs/robot.md)."""

    def __init__(self, io: RobotIO, spin: float = 1e-4) -> None:
        self.io = io
        self.dt = io.dt
        self.spin = spin
        self.simulation = getattr(io, "simulation", None)
        self.write = io.write  # unpaced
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

    def finish(self) -> None:
        """Nothing to end in a simulation; present so the dry run rehearses the robot's end."""
        getattr(self.io, "finish", lambda: None)()


def _stop_safely(io: RobotIO, safety: SafetyLayer, state_pending: bool = False) -> str | None:
    """Ramp the command to zero (a read before each write but the first if ``state_pending``), then
    ``finish`` the io; returns a note if that failed."""
    notes = []
    try:
        for i, command in enumerate(safety.stop_sequence(io.dt)):
            if i > 0 or not state_pending:
                io.read()
            io.write(command)
    except BaseException as err:  # a second Ctrl-C or a dead connection: nothing more we can send
        notes.append(f"ramp-down to zero failed ({type(err).__name__}: {err})")
    try:
        getattr(io, "finish", lambda: None)()
    except Exception as err:
        notes.append(f"finish failed ({type(err).__name__}: {err})")
    return "; ".join(notes) or None


def simulation_safety(controller: Controller) -> SafetyLayer:
    """The safety layer of a simulated run: the robot's torque and rate limits, no ramp-in."""
    return SafetyLayer.from_limits(controller.robot.limits, ramp_time=SIMULATION_RAMP_TIME)


def run_loop(
    controller: Controller,
    io: RobotIO,
    steps: int | None,
    log: RunLog,
    progress: bool = True,
    safety: SafetyLayer | None = None,
    log_path: str | Path | None = None,
) -> RunLog:
    """Run ``steps`` periods (None: until stopped) through ``safety`` (default :func:`simulation_safety`) into ``log``
    (closed however it ends; .npz at ``log_path``); a stop ramps to zero and raises :class:`SafetyStop` or the error."""
    if safety is None:
        safety = simulation_safety(controller)
    if safety.n != controller.robot.n:  # before any command is sent (a stop would send the layer's zeros)
        log.close()
        raise InvalidInputError(f"safety layer: limits for {safety.n} joints, the robot has {controller.robot.n}")
    safety.reset()
    dt = io.dt
    hold = safety.ramp_time
    robot_end = getattr(io, "finish", None) is not None
    bar = tqdm(total=steps, disable=not progress, unit="step", mininterval=0.5, desc="control loop")
    has_gravity = hasattr(io, "gravity")  # the robot's own gravity model (else the controller's)
    read, write, clock = io.read, io.write, time.perf_counter  # bound once: the loop body runs at 1 kHz
    finite_state, safe, watch, monitor = safety.check_state, safety.filter, safety.watch, safety.monitor
    n, command_of, command_sent = controller.robot.n, controller.command, controller.command_sent
    record, monitored, stop_requests = log.record, log.monitored, _STOP_REQUESTS
    watch_tip = monitor is not None and monitor.tip_lower is not None
    k = 0
    pending = False  # a state was read and awaits its command
    previous_read: float | None = None
    try:
        for k in range(steps) if steps is not None else itertools.count():
            if stop_requests:
                raise Interrupted(stop_requests[0])
            q, dq, t = read()
            pending = True
            read_done = clock()
            if not valid_state(n, q, dq, t):  # the usual state passes one check; else the safety layer's
                reason = finite_state(q, dq, t)  # finite guard, then the controller's input check say why
                if reason is not None:
                    raise SafetyStop(reason, k)
                check_state(n, q, dq, t)
            start = clock()
            command = command_of(q, dq, t - hold if t > hold else 0.0, check=False)  # max(t − hold, 0)
            elapsed = clock() - start
            command = safe(command, k, dt, io.gravity if has_gravity else controller.problem.g)
            write_call = clock()
            write(command)
            pending = False
            command_sent(command)
            write_done = clock()
            record(k, controller, command, elapsed, io)
            if monitor is not None:  # the task-space monitor on the logged step
                reason = monitor.check(*monitored(watch_tip))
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
                safety.stop_reason, safety.stop_step = f"end of run; {note}", k
    except BaseException as err:
        note = _stop_safely(io, safety, pending)
        stopped = isinstance(err, (SafetyStop, SimulationUnstableError))  # both name their reason
        if stopped:
            reason = err.reason + safety.changes(controller.backend.capabilities.limits)
        elif isinstance(err, KeyboardInterrupt):  # a stop signal, or a Ctrl-C outside stop_signals
            reason = f"interrupted ({err.args[0] if isinstance(err, Interrupted) else 'Ctrl-C'})"
        else:
            reason = f"{type(err).__name__}: {err}"
        reason += f"; {note}" if note else ""
        safety.stop_reason, safety.stop_step = reason, k
        log.note_stop(reason, k)
        if stopped:  # the log is closed and saved (finally) before the caller sees the stop
            raise SafetyStop(reason, k, Path(log_path) if log_path is not None else log.path) from None
        raise
    finally:
        bar.close()
        log.close()
        if log_path is not None:
            log.save(log_path)
    return log


def run_loop_until_stopped(controller: Controller, io: RobotIO, steps: int, log: RunLog, progress: bool = True,
                           safety: SafetyLayer | None = None) -> None:
    """:func:`run_loop` that ends at a :class:`SafetyStop` (its reason in the log) instead of raising it."""
    with suppress(SafetyStop):
        run_loop(controller, io, steps, log, progress, safety)


NPZ_EXPORT_STEPS = 120_000
"""Sessions up to this many steps (2 min at 1 kHz) also write ``log.npz`` and return their arrays."""


def run_session(
    controller: Controller,
    io: RobotIO,
    steps: int | None,
    safety: SafetyLayer,
    out: str | Path | None = None,
    progress: bool = True,
    name: str = "robot",
    alpha: float = float("nan"),
    extra: dict | None = None,
) -> tuple[dict[str, np.ndarray], dict]:
    """A robot or dry run of ``steps`` (None: until stopped) after the ramp-in, logged to ``out``/log.h5, metrics.json
    (with ``extra``) also after a stop; (log arrays, empty beyond :data:`NPZ_EXPORT_STEPS`; metrics)."""
    from rcmqp.runtime.logfile import iter_blocks
    from rcmqp.runtime.metrics import summarize

    if steps is not None:
        steps += round(safety.ramp_time / io.dt)
    short = steps is not None and steps <= NPZ_EXPORT_STEPS
    scratch = tempfile.TemporaryDirectory() if out is None and not short else None
    out = Path(out) if out is not None else None
    where = out if out is not None else None if scratch is None else Path(scratch.name)
    log = RunLog(path=None if where is None else where / "log.h5", attrs={"name": name, "alpha": alpha})
    npz = out / "log.npz" if out is not None and short else None

    def metrics() -> dict:
        source = iter_blocks(log.path) if log.path is not None and log.count else log.arrays()
        result = summarize(source, io.dt, safety.wall, controller.backend.name, alpha, controller.robot.limits)
        result["safety"] = safety.report()
        if log.writer_peak_rss_mb is not None:
            result["log_writer_peak_rss_mb"] = log.writer_peak_rss_mb
        missed = getattr(io, "missed", getattr(io, "lost_cycles", None))
        if missed is not None:
            result["missed_cycles"] = int(missed)
        if hasattr(io, "report"):  # the robot's own account of the link (rate, missed cycles)
            result["robot"] = io.report()
        result.update(extra or {})
        if out is not None:
            write_json(out / "metrics.json", result)
        return result

    try:
        with stop_signals():
            run_loop(controller, io, steps, log, progress, safety, npz)
        arrays = {} if not short else dict(np.load(npz)) if npz is not None else log.arrays()
        return arrays, metrics()
    except BaseException:
        metrics()
        raise
    finally:
        if scratch is not None:
            scratch.cleanup()
