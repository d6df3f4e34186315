"""A controller: task stack + backend, mapping (q, q̇, t) to joint torques."""

from __future__ import annotations

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.formulation.stack import TaskStack
from rcmqp.model.robot import RobotModel
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.base import Backend
from rcmqp.solvers.closed_form import ClosedForm


class Controller:
    """Binds a stack and a backend to a robot; ``controller(q, dq, t)`` returns the full joint torque
    [N m] including gravity, :meth:`torque_without_gravity` what a Franka arm takes (it compensates
    gravity itself). dt [s]: the control period (look-ahead of position bounds). The last step's
    problem and the backend status are kept for logging.
    """

    def __init__(self, robot: RobotModel, stack: TaskStack, backend: Backend | None = None,
                 dt: float = 1e-3) -> None:
        if not isinstance(stack, TaskStack):
            stack = TaskStack(stack)
        if not (np.isfinite(dt) and dt > 0):
            raise InvalidInputError(f"controller: dt must be a positive period [s], got {dt}")
        self.robot = robot
        self.stack = stack
        self.backend = backend or ClosedForm()
        self.terms = ModelTerms(robot, dt)
        stack.bind(self.terms)
        self.backend.bind(robot, stack)
        self.backend.attach(self.terms)

    @property
    def problem(self) -> Problem | None:
        """The problem of the last step (rows, targets, model terms at that state)."""
        return self.backend.problem

    def reset(self, q0: np.ndarray) -> None:
        """Set the initial configuration (null-space reference) and reset the backend's state."""
        self.stack.reset(self.robot.check_configuration(q0, "q0"))
        self.backend.reset()

    def __call__(self, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        n = self.robot.n
        if q.shape != (n,) or dq.shape != (n,):
            raise InvalidInputError(f"controller: q and dq must have shape ({n},), got {q.shape} and {dq.shape}")
        return self.backend.step(self.terms, self.stack, q, dq, t)

    def problem_size_rcm(self) -> int:
        """Number of rows of the first task of the constraint level (the RCM residual size)."""
        return self.stack.levels[0][0].size

    def command_sent(self, command: np.ndarray) -> None:
        """Tell the backend which command [N m, without gravity] was sent for the last step."""
        self.backend.command_sent(command)

    def torque_without_gravity(self, tau: np.ndarray) -> np.ndarray:
        """tau minus the gravity torque at the last evaluated state [N m]."""
        return tau - self.terms.g
