"""Reference trajectories ``traj(t) -> (p, v, a)`` [m, m/s, m/s²]: the paper's spiral and trocar motions, each formula
written once in :meth:`expression` on an ops namespace (floats, or traced into the compiled step)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.ops import FLOATS


def vector3(value: np.ndarray, name: str) -> np.ndarray:
    """An own copy of a finite 3-vector (a caller's array may change after the trajectory is built)."""
    value = np.array(value, dtype=float)
    if value.shape != (3,) or not np.all(np.isfinite(value)):
        raise InvalidInputError(f"{name} must be a finite 3-vector, got {value!r}")
    return value


class PointFormula:
    """A point trajectory written once as ``expression(ops, t)``: the 9 scalars p, ṗ, p̈ [m, m/s, m/s²] at t."""

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        out = np.array(self.expression(FLOATS, t))
        return out[:3], out[3:6], out[6:]

    def write(self, t: float, out: np.ndarray) -> None:
        """p, ṗ, p̈ at t into ``out`` (9,), without allocating (the control step's path)."""
        out[...] = self.expression(FLOATS, t)


@dataclass(frozen=True)
class TrapezoidalProfile:
    """Path parameter s(t) in [0, 1] with a trapezoidal velocity profile over ``duration`` [s]; ``accel_fraction``
    in (0, 0.5]: share of the duration spent accelerating (and as much decelerating)."""

    duration: float
    accel_fraction: float = 0.2

    def __post_init__(self) -> None:
        if not self.duration > 0:
            raise InvalidInputError(f"profile duration must be positive [s], got {self.duration}")
        if not 0 < self.accel_fraction <= 0.5:
            raise InvalidInputError(f"accel_fraction must be in (0, 0.5], got {self.accel_fraction}")

    def __call__(self, t: float) -> tuple[float, float, float]:
        """s, ds/dt [1/s], d2s/dt2 [1/s^2] at time t [s] (held at the ends outside [0, T])."""
        return self.expression(FLOATS, t)

    def expression(self, ops, t):
        """(s, ṡ, s̈) at t, in ``ops``' scalar functions (floats or a casadi symbol)."""
        T = self.duration
        ta = self.accel_fraction * T
        v = 1.0 / (T - ta)  # cruise rate so that s(T) = 1
        up, down = self.ramp(ops, t, ta, v), self.ramp(ops, T - t, ta, v)
        phases = (  # (inside the phase, (s, ṡ, s̈)): rest, accelerate, cruise, decelerate (the ramp mirrored)
            (t <= 0.0, (0.0, 0.0, 0.0)),
            (t < ta, up),
            (t <= T - ta, (0.5 * v * ta + v * (t - ta), v, 0.0)),  # s(t_a) = v t_a / 2 for either ramp
            (t < T, (1.0 - down[0], down[1], -down[2])),
        )
        return ops.piecewise(phases, (1.0, 0.0, 0.0))  # the first phase that holds; at rest from T on

    def ramp(self, ops, t, ta: float, v: float) -> tuple:
        """(s, ṡ, s̈) at t [s] into the accelerating phase of length ``ta`` [s] up to the rate ``v`` [1/s]."""
        a = v / ta
        return 0.5 * a * t * t, a * t, a


@dataclass(frozen=True)
class SmoothProfile(TrapezoidalProfile):
    """As :class:`TrapezoidalProfile` (same phases, cruise rate and s(t) at the phase ends), with the
    acceleration ramped by a raised cosine, s̈ = (A/2)(1 − cos 2πt/t_a): continuous, jerk ≤ πA/t_a."""

    def ramp(self, ops, t, ta: float, v: float) -> tuple:
        half, w = v / ta, 2.0 * math.pi / ta  # A/2, A = 2v/t_a the peak acceleration
        c = ops.cos(w * t)
        return half * (0.5 * t * t + (c - 1.0) / (w * w)), half * (t - ops.sin(w * t) / w), half * (1.0 - c)


PROFILES = {"trapezoid": TrapezoidalProfile, "smooth": SmoothProfile}
"""Timing profiles of a reference by name: the paper's trapezoid, and its jerk-bounded variant."""


@dataclass(frozen=True)
class Spiral(PointFormula):
    """Helix along world z from ``start`` (the tip's first position), axis one ``radius`` [m] away along −x; ``pitch``
    [m per turn], ``turns``, ``direction`` +1 up or −1 down (deeper), timed by ``profile``."""

    start: np.ndarray
    radius: float = 0.02
    pitch: float = 0.015
    turns: float = 4.0
    direction: float = -1.0
    profile: TrapezoidalProfile = TrapezoidalProfile(20.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "start", vector3(self.start, "Spiral.start"))
        object.__setattr__(self, "_start", tuple(self.start.tolist()))
        if not self.radius > 0 or not self.turns > 0:
            raise InvalidInputError("Spiral radius and turns must be positive")
        if self.direction not in (-1.0, 1.0):
            raise InvalidInputError("Spiral direction must be +1 or -1")

    def expression(self, ops, t) -> tuple:
        """The 9 scalars p, ṗ, p̈ at t, in ``ops``' scalar functions."""
        s, ds, dds = self.profile.expression(ops, t)
        theta_total = 2 * math.pi * self.turns
        th, dth, ddth = theta_total * s, theta_total * ds, theta_total * dds
        r, kz = self.radius, self.direction * self.pitch / (2 * math.pi)
        c, sn = ops.cos(th), ops.sin(th)
        x0, y0, z0 = self._start
        return (x0 + r * (c - 1.0), y0 + r * sn, z0 + kz * th,
                -r * sn * dth, r * c * dth, kz * dth,
                -r * (c * dth * dth + sn * ddth), r * (-sn * dth * dth + c * ddth), kz * ddth)


_AT_REST = np.zeros(3)
_AT_REST.flags.writeable = False  # the zero velocity and acceleration of a point at rest, shared (read only)


@dataclass(frozen=True)
class FixedPoint:
    """A point at rest [m]; its position is read only (a new point is a new FixedPoint)."""

    position: np.ndarray
    at_rest = True
    """It never moves: the simulation places it once, a task reads its signal once."""

    def __post_init__(self) -> None:
        position = vector3(self.position, "FixedPoint.position")
        position.flags.writeable = False  # an in-place edit would be ignored: it raises instead
        object.__setattr__(self, "position", position)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.position, _AT_REST, _AT_REST

    def write(self, t: float, out: np.ndarray) -> None:
        """p, ṗ, p̈ at t into ``out`` (9,) [m, m/s, m/s²]."""
        out[:3] = self.position
        out[3:] = 0.0

    def expression(self, ops, t) -> tuple:
        """The 9 scalars p, ṗ, p̈ (constants)."""
        return (*self.position.tolist(), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SinusoidalPoint(PointFormula):
    """``center + amplitude * sin(2 pi f t) * axis``: amplitude [m], frequency [Hz], unit axis."""

    center: np.ndarray
    amplitude: float = 0.04
    frequency: float = 0.2
    axis: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", vector3(self.center, "SinusoidalPoint.center"))
        axis = vector3(self.axis, "SinusoidalPoint.axis")
        if np.linalg.norm(axis) == 0:
            raise InvalidInputError("SinusoidalPoint.axis must be non-zero")
        object.__setattr__(self, "axis", axis / np.linalg.norm(axis))
        if self.frequency < 0:
            raise InvalidInputError("SinusoidalPoint.frequency must be non-negative [Hz]")

    def expression(self, ops, t) -> tuple:
        """The 9 scalars p, ṗ, p̈ at t, in ``ops``' scalar functions."""
        w = 2 * math.pi * self.frequency
        s, c = ops.sin(w * t), ops.cos(w * t)
        amp = [self.amplitude * float(x) for x in self.axis]
        center = self.center.tolist()
        return (*(p + a * s for p, a in zip(center, amp, strict=True)), *(a * w * c for a in amp),
                *(-a * w * w * s for a in amp))
