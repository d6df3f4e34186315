"""Measurement and actuation effects at the robot boundary (encoder noise, velocity estimate, command
delay, torque-rate limit) as a wrapper of a :class:`RobotIO` (docs/simulation.md)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from rcmqp.exceptions import InvalidInputError


@dataclass(frozen=True)
class Sensing:
    """Settings of :class:`SensedRobot`: encoder noise_std [rad], velocity_cutoff_hz [Hz] of the low-passed finite
    difference giving q̇ (None: the true q̇), delay_steps [periods], torque_rate_limit [N m/s], the noise's seed;
    ``None`` / 0 switches an effect off."""

    noise_std: float = 0.0
    velocity_cutoff_hz: float | None = None
    delay_steps: int = 0
    torque_rate_limit: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.noise_std) and self.noise_std >= 0):
            raise InvalidInputError(f"Sensing.noise_std must be non-negative [rad], got {self.noise_std}")
        if self.velocity_cutoff_hz is not None and not self.velocity_cutoff_hz > 0:
            raise InvalidInputError(f"Sensing.velocity_cutoff_hz must be positive [Hz], got {self.velocity_cutoff_hz}")
        if int(self.delay_steps) != self.delay_steps or self.delay_steps < 0:
            raise InvalidInputError(f"Sensing.delay_steps must be a non-negative integer, got {self.delay_steps}")
        if self.torque_rate_limit is not None and not self.torque_rate_limit > 0:
            raise InvalidInputError(f"Sensing.torque_rate_limit must be positive [N m/s], got {self.torque_rate_limit}")

    @property
    def active(self) -> bool:
        return bool(self.noise_std > 0 or self.velocity_cutoff_hz or self.delay_steps or self.torque_rate_limit)


IDEAL_SENSING = Sensing()
"""Perfect state, no delay, no rate limit."""

FR3_SENSING = Sensing(noise_std=5e-7, velocity_cutoff_hz=50.0, delay_steps=1, torque_rate_limit=1000.0, seed=0)
"""Realism defaults: 5e-7 rad encoder noise, q̇ low-passed at 50 Hz, one period of command delay, the FR3's
1000 N m/s torque-rate limit (why these, and how sensitive the runs are: docs/simulation.md)."""


class SensedRobot:
    """A :class:`~rcmqp.runtime.loop.RobotIO` adding :class:`Sensing` effects to another; ``applied`` is the
    torque [N m] that reached the robot at the last write, ``simulation`` the wrapped IO's (for the log)."""

    def __init__(self, io, sensing: Sensing) -> None:
        self.io = io
        self.sensing = sensing
        self.dt = float(io.dt)
        self.simulation = getattr(io, "simulation", None)
        self._rng = np.random.default_rng(sensing.seed)
        cutoff = sensing.velocity_cutoff_hz
        self._alpha = 1.0 if cutoff is None else self.dt / (self.dt + 1.0 / (2.0 * np.pi * cutoff))
        self._q_prev: np.ndarray | None = None
        self._v: np.ndarray | None = None
        self._step: np.ndarray | None = None  # scratch of the velocity filter, made at the first read
        self._queue: deque[np.ndarray] = deque()
        self._rate_step = None if sensing.torque_rate_limit is None else sensing.torque_rate_limit * self.dt
        self.applied: np.ndarray | None = None

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Measured q [rad], estimated q̇ [rad/s], time [s]."""
        q, dq, t = self.io.read()
        s = self.sensing
        if s.noise_std > 0:
            q = q + self._rng.normal(0.0, s.noise_std, q.shape)
        if s.velocity_cutoff_hz is None:
            return q, dq, t
        if self._q_prev is None:  # first sample: start the filter at the true velocity (robot at rest)
            self._v = np.array(dq, dtype=float)
            self._step = np.zeros_like(self._v)
        else:  # in place: v += a ((q − q_prev) / dt − v)
            v, step = self._v, self._step
            np.subtract(q, self._q_prev, out=step)
            step /= self.dt
            step -= v
            step *= self._alpha
            v += step
        self._q_prev = q
        return q, self._v.copy(), t

    def write(self, command: np.ndarray) -> None:
        """Queue ``command`` [N m]; apply the (delayed, rate-limited) one for one period."""
        s = self.sensing
        self._queue.append(np.array(command, dtype=float))
        arriving = self._queue.popleft() if len(self._queue) > s.delay_steps else np.zeros_like(command, dtype=float)
        if s.torque_rate_limit is not None:
            previous, step = np.zeros_like(arriving) if self.applied is None else self.applied, self._rate_step
            # np.minimum(np.maximum(x, lo), hi) is np.clip for finite x, without clip's wrapper cost
            arriving = previous + np.minimum(np.maximum(arriving - previous, -step), step)
        self.applied = arriving
        self.io.write(arriving)
