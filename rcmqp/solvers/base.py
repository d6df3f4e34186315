"""What every controller backend provides: torque from a :class:`~rcmqp.formulation.problem.Problem`."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from rcmqp.formulation.problem import Problem


class Backend(ABC):
    """Maps a step problem to joint torques [N m] (gravity included).

    ``status`` names the outcome of the last solve ("ok" for closed forms).
    """

    name: str = "backend"
    status: str = "ok"

    def bind(self, robot, stack) -> None:  # noqa: B027 - optional hook
        """Called once with the robot model and stack before the first solve."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget any state carried between steps (warm starts, previous torque, bases); called by
        :meth:`rcmqp.runtime.controller.Controller.reset` before a new run."""

    def command_sent(self, command: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Told, after each solve, the command [N m, without gravity] the loop actually sent
        (after the safety layer); backends that estimate from the applied torque use it."""

    @abstractmethod
    def solve(self, problem: Problem) -> np.ndarray:
        """Joint torque for ``problem``."""
