"""A backend whose torque is clipped to the torque bounds afterwards (the naive way to limit)."""

from __future__ import annotations

import numpy as np

from rcmqp.formulation.problem import Problem
from rcmqp.solvers.base import Backend


class Clipped(Backend):
    """Runs ``inner`` and clips each joint torque to ±tau_max [N m] (full torque, gravity included).

    This is what a closed-form controller does on a robot with torque limits; the QP backends
    instead respect the bounds inside the optimization.
    """

    def __init__(self, inner: Backend, tau_max: np.ndarray) -> None:
        self.inner = inner
        self.tau_max = np.asarray(tau_max, dtype=float)
        self.name = f"{inner.name}+clip"

    def bind(self, robot, stack) -> None:
        self.inner.bind(robot, stack)

    def reset(self) -> None:
        self.inner.reset()

    def solve(self, problem: Problem) -> np.ndarray:
        tau = self.inner.solve(problem)
        clipped = np.clip(tau, -self.tau_max, self.tau_max)
        self.status = "clipped" if np.any(clipped != tau) else self.inner.status
        return clipped
