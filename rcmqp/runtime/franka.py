"""The real Franka FR3 as a :class:`~rcmqp.runtime.loop.RobotIO` through pylibfranka (an optional extra, imported
when a :class:`FrankaRobot` is made); it writes the joint torque without gravity (docs/robot.md)."""

from __future__ import annotations

import importlib
import time
from types import ModuleType
from typing import Any

import numpy as np

from rcmqp.exceptions import RcmqpError

SUCCESS_WINDOW = 100
"""The robot's ``control_command_success_rate`` is the share of the last this many commands it received."""

START_SPEED_MAX = 0.05
"""[rad/s]: a run starts only with every joint slower than this (the arm at rest)."""
START_POSE_TOLERANCE = 0.2
"""[rad]: a run starts only with every joint this close to the scenario's start pose."""


class FrankaUnavailableError(RcmqpError):
    """pylibfranka is not installed (``pip install rcmqp[franka]``)."""


def check_start(q: np.ndarray, dq: np.ndarray, q_start: np.ndarray) -> None:
    """Refuse (:class:`RcmqpError`, naming the joint) unless the arm at ``q`` [rad], ``dq`` [rad/s] is
    at rest and within :data:`START_POSE_TOLERANCE` of ``q_start`` [rad]."""
    if np.max(np.abs(dq)) > START_SPEED_MAX:
        raise RcmqpError(f"the robot is moving (|dq| up to {np.max(np.abs(dq)):.3f} rad/s); start at rest")
    off = np.abs(np.asarray(q, dtype=float) - q_start)
    if np.max(off) > START_POSE_TOLERANCE:
        j = int(np.argmax(off))
        raise RcmqpError(f"the arm is {off[j]:.3f} rad from the start pose at joint {j + 1} (more than "
                         f"{START_POSE_TOLERANCE} rad); move it to q0 = {np.round(q_start, 4).tolist()} rad first")


class FrankaRobot:
    """The FR3 in pylibfranka's active torque control: ip, realtime (``kEnforce``/``kIgnore``), dt [s], model_values
    (gravity and Coriolis [N m] each read); robot / library: injected robot and ``Torques`` module (docs/robot.md)."""

    def __init__(
        self,
        ip: str | None = None,
        realtime: bool = True,
        dt: float = 1e-3,
        model_values: bool = True,
        robot: Any = None,
        library: ModuleType | None = None,
    ) -> None:
        if robot is None and ip is None:
            raise RcmqpError("FrankaRobot needs the robot's ip (or a robot object)")
        if library is None:
            try:
                library = importlib.import_module("pylibfranka")
            except ImportError as err:
                raise FrankaUnavailableError(f"the robot needs pylibfranka ({err}); install it with "
                                             "`pip install rcmqp[franka]`") from err
        self.library = library
        if robot is None:
            config = self.library.RealtimeConfig
            try:
                robot = self.library.Robot(ip, config.kEnforce if realtime else config.kIgnore)
            except Exception as err:  # pylibfranka's NetworkException, IncompatibleVersion, ...
                raise RcmqpError(f"cannot connect to the FR3 at {ip}: {type(err).__name__}: {err}") from err
        self.robot = robot
        self.dt = dt
        self.n = 7
        self.model = robot.load_model() if model_values else None
        self.control: Any = None
        self.state: Any = None
        self.gravity: np.ndarray | None = None
        self.coriolis: np.ndarray | None = None
        self.error: Exception | None = None
        self.lost_cycles = 0
        self.cycles = 0
        self.success_rate_min = 1.0
        self._t0: float | None = None
        self._t = 0.0
        self._first_read: float | None = None  # perf_counter [s]
        self._last_read = 0.0

    def initial_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions [rad] and velocities [rad/s] before control starts (``Robot.read_once``)."""
        state = self.robot.read_once()
        return np.array(state.q, dtype=float), np.array(state.dq, dtype=float)

    def start(self) -> None:
        """Enter torque control (``Robot.start_torque_control``); the first command must follow.
        Refused once libfranka has ended the motion (:attr:`error`): it is not restarted."""
        if self.error is not None:
            raise self._ended()
        if self.control is None:
            self.control = self.robot.start_torque_control()

    def _ended(self) -> RcmqpError:
        return RcmqpError("no torque control running" + (": libfranka ended the motion" if self.error else ""))

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Wait for the next robot state (``readOnce`` blocks until it arrives, every 1 ms)."""
        self.start()
        try:
            state, period = self.control.readOnce()
        except Exception as err:  # a reflex (ControlException) or a lost connection (NetworkException)
            self.error, self.control = err, None  # the motion is over: a further readOnce would wait for ever
            raise
        self._last_read = time.perf_counter()
        if self._first_read is None:
            self._first_read = self._last_read
        self.state = state
        self.cycles += 1
        if self.cycles > SUCCESS_WINDOW:
            self.success_rate_min = min(self.success_rate_min, state.control_command_success_rate)
        elapsed = period.to_sec()
        if self.cycles > 1 and elapsed > 1.5 * self.dt:
            self.lost_cycles += round(elapsed / self.dt) - 1
        t = state.time.to_sec()
        if self._t0 is None:
            self._t0 = t
        self._t = t - self._t0
        if self.model is not None:
            self.gravity = np.array(self.model.gravity(state), dtype=float)
            self.coriolis = np.array(self.model.coriolis(state), dtype=float)
        return np.array(state.q, dtype=float), np.array(state.dq, dtype=float), self._t

    def report(self) -> dict:
        """Cycles read, rate [Hz] by the wall clock and the robot's, missed cycles, and the lowest
        ``control_command_success_rate`` (1: no command lost) once the robot's window was full."""
        wall = self._last_read - self._first_read if self._first_read is not None else 0.0
        return {"cycles": self.cycles, "rate_hz": (self.cycles - 1) / wall if wall > 0 else None,
                "robot_rate_hz": (self.cycles - 1) / self._t if self._t > 0 else None,
                "missed_cycles": self.lost_cycles, "command_success_rate_min": self.success_rate_min}

    def write(self, command: np.ndarray) -> None:
        """Send joint torques [N m] without gravity (``writeOnce(Torques)``)."""
        if self.control is None:
            raise self._ended()
        try:
            self.control.writeOnce(self.library.Torques([float(v) for v in command]))
        except Exception as err:
            self.error, self.control = err, None
            raise

    def finish(self) -> None:
        """End the motion: one more cycle with zero torque and ``motion_finished = True``."""
        if self.control is None:
            return
        control, self.control = self.control, None
        final = self.library.Torques([0.0] * self.n)
        final.motion_finished = True
        try:
            control.readOnce()
            control.writeOnce(final)
        except Exception:
            self.robot.stop()
            raise

    def stop(self) -> None:
        """Stop any motion (``Robot.stop``); use after a failure when :meth:`finish` is impossible."""
        self.control = None
        self.robot.stop()
