"""An energy tank that keeps the null-space compliance passive by scaling its stiffness (docs/energy.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.solvers.base import Backend, BackendWrapper, find_backend
from rcmqp.solvers.shares import projected_torque

RISE_TIME = 0.1
"""Shortest time [s] over which the stiffness' scale s may rise from 0 to 1 (it falls at once)."""


@dataclass(frozen=True)
class TankSettings:
    """Tank levels [J]: ``minimum`` ≤ ``initial`` ≤ ``maximum``; ``fill`` the share [1] of the compliance's
    dissipated energy it stores; ``band`` [J] above the minimum over which the stiffness fades out."""

    minimum: float = 0.05
    initial: float = 1.0
    maximum: float = 2.0
    fill: float = 1.0
    band: float = 0.05

    def __post_init__(self) -> None:
        values = (self.minimum, self.initial, self.maximum, self.fill, self.band)
        if not (all(math.isfinite(v) for v in values) and 0.0 <= self.minimum <= self.initial <= self.maximum
                and 0.0 <= self.fill <= 1.0 and self.band > 0.0):
            raise InvalidInputError("energy tank: needs 0 <= minimum <= initial <= maximum [J], fill in [0, 1] and "
                                    f"band > 0 [J], got minimum={self.minimum}, initial={self.initial}, "
                                    f"maximum={self.maximum}, fill={self.fill}, band={self.band}")


class EnergyTank(BackendWrapper):
    """Runs ``inner`` with the posture task's stiffness kp scaled by s ∈ [0, 1] each step (its damping kd kept), s
    chosen so that the tank, which pays what the compliance injects beyond its own potential s·V and stores (a share
    of) what it dissipates, stays in [minimum, maximum]; ``state`` = [level [J], s] of the last step."""

    def __init__(self, inner: Backend, settings: TankSettings | None = None) -> None:
        super().__init__(inner, "tank")
        self.settings = settings or TankSettings()
        self.state = np.zeros(2)
        self.reset()

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        if stack.posture is None:
            raise InvalidInputError("energy tank: the stack has no null-space compliance (NullSpaceImpedance)")
        self._posture = stack.posture
        self._nominal = stack.posture.kp.copy()  # the stiffness as given, restored after each step

    def reset(self) -> None:
        """Reset ``inner`` and fill the tank to its initial level, s = 1, no history."""
        super().reset()
        self.state[:] = self.settings.initial, 1.0
        self._last: tuple | None = None  # q̇, t, V_1 and the projected spring (at s = 1) and damping of the last step

    def step(self, terms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        posture = self._posture
        kp, kd, q_ref = posture.kp, posture.kd, posture.q_ref
        gradient = kp * (q - q_ref)  # ∂V_1/∂q [N m] of the unscaled spring V_1
        potential = 0.5 * float((q - q_ref).dot(gradient))
        scale = self._scale(dq, t, potential, gradient)
        nominal = self._nominal
        nominal[...] = kp
        kp *= scale
        try:
            tau = self.inner.step(terms, stack, q, dq, t)
        finally:
            kp[...] = nominal
        spring, damper = projected_torque(self.inner.problem, np.column_stack([-gradient, -kd * dq])).T
        self._last = (dq, t, potential, spring, damper)
        return tau

    def _scale(self, dq: np.ndarray, t: float, potential: float, gradient: np.ndarray) -> float:
        """Book the last period's injection [J] into the tank, then choose s for the coming one."""
        level, scale = self.state
        s = self.settings
        if self._last is None:
            self.state[:] = level, 1.0
            return 1.0
        dq0, t0, potential0, spring, damper = self._last
        dt = t - t0
        mean = 0.5 * (dq0 + dq)
        level = self._book(level, scale * (dt * float(mean.dot(spring)) + potential - potential0)
                           + dt * float(mean.dot(damper)))
        rate = float(dq.dot(spring + gradient))  # the spring's injection rate [W] at s = 1 now, with the last projector
        storage = level - s.minimum + scale * potential  # [J] above the minimum, in the tank and the spring
        target = min(1.0, storage / (s.band + potential))  # the margin left after storing s V is s · band
        if target > scale:  # s rises at most at 1/RISE_TIME
            target = min(target, scale + dt / RISE_TIME)
        if rate > 0.0 and dt > 0:  # the coming period spends at most half that margin, plus what the damper takes
            target = min(target, (0.5 * (storage - target * potential) / dt - float(dq.dot(damper))) / rate)
        target = max(0.0, target)
        level = self._book(level, (target - scale) * potential)
        self.state[:] = level, target
        return target

    def _book(self, level: float, injected: float) -> float:
        """The level [J] after the compliance injected ``injected`` [J] (< 0: it dissipated; a share is stored)."""
        s = self.settings
        return min(s.maximum, level - injected if injected > 0.0 else level - s.fill * injected)


def tank_of(backend: Backend) -> EnergyTank | None:
    """The energy tank among ``backend`` and the backends it wraps, or None."""
    return find_backend(backend, lambda b: isinstance(b, EnergyTank))
