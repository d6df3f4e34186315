"""A controller: task stack + backend, mapping (q, q̇, t) to joint torques."""

from __future__ import annotations

import math

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.formulation.stack import TaskStack
from rcmqp.model.robot import RobotModel
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.base import Backend, torque_without_gravity
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.tasks import RCM

_FLOAT = np.dtype(float)


def valid_state(n: int, q, dq, t) -> bool:
    """The usual case of a valid state in one expression: q and dq float64 numpy arrays of shape
    (n,), t a float, all finite (their sum is: NaN and ±inf propagate into it). False also for
    other valid states (int arrays, a numpy time, finite values whose sum overflows):
    :func:`check_state` decides those."""
    return (type(q) is np.ndarray and type(dq) is np.ndarray and q.dtype is _FLOAT and dq.dtype is _FLOAT
            and q.shape == dq.shape == (n,) and type(t) is float
            and math.isfinite(sum(q.tolist()) + sum(dq.tolist()) + t))


def check_state(n: int, q, dq, t) -> None:
    """Raise :class:`InvalidInputError` unless q and dq are finite numpy arrays of shape (n,) and t
    is a finite number."""
    if valid_state(n, q, dq, t):
        return
    for name, x in (("q", q), ("dq", dq)):
        if not isinstance(x, np.ndarray):
            raise InvalidInputError(f"controller: {name} must be a numpy array of shape ({n},), got {type(x).__name__}")
        if x.shape != (n,):
            raise InvalidInputError(f"controller: q and dq must have shape ({n},), got {q.shape} and {dq.shape}")
        if not np.all(np.isfinite(x)):
            raise InvalidInputError(f"controller: {name} contains NaN or inf: {x!r}")
    if not isinstance(t, (int, float, np.floating, np.integer)) or not math.isfinite(t):
        raise InvalidInputError(f"controller: t must be a finite time [s], got {t!r}")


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
        self._n = robot.n  # (a pinocchio attribute: read once, not per step)
        self.stack = stack
        self.backend = backend or ClosedForm()
        self.terms = ModelTerms(robot, dt)
        for task in stack.row_tasks:
            task.signal(0.0)  # a trajectory of the wrong shape or non-finite raises here, naming the task
        stack.bind(self.terms)
        self.backend.bind(robot, stack)
        self.backend.attach(self.terms)

    @property
    def problem(self) -> Problem | None:
        """The problem of the last step (rows, targets, model terms at that state)."""
        return self.backend.problem

    def reset(self, q0: np.ndarray, check_trocar: bool = True) -> None:
        """Set the initial configuration (null-space reference) and reset the backend's state.

        With ``check_trocar`` the RCM trocar must lie on the tool shaft at q0 at t = 0 (within
        5 mm; :meth:`rcmqp.tasks.RCM.check_on_shaft`), else the run would start by yanking the
        tool towards it. Off only for evaluations at arbitrary states (tests of the algebra).
        """
        q0 = self.robot.check_configuration(q0, "q0")
        if check_trocar:
            self.terms.update(q0, np.zeros(self.robot.n), 0.0)
            for task in self.stack.tasks:
                if isinstance(task, RCM):
                    task.check_on_shaft(self.terms, self.robot.tool.length)
        self.stack.reset(q0)
        self.backend.reset()

    def __call__(self, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """Full joint torque [N m] at joint positions q [rad], velocities dq [rad/s] (numpy arrays of
        shape (n,), finite) and time t [s]."""
        check_state(self._n, q, dq, t)
        return self.backend.step(self.terms, self.stack, q, dq, t)

    def step_unchecked(self, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """:meth:`__call__` without its input check, for a caller that has checked (q, dq, t) with
        :func:`check_state` itself (the control loop checks each state once)."""
        return self.backend.step(self.terms, self.stack, q, dq, t)

    def command_unchecked(self, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """:meth:`step_unchecked` followed by :meth:`torque_without_gravity` in one call: the command
        [N m] a Franka arm takes, for a caller that has checked (q, dq, t). A backend that computes it
        itself (``step_without_gravity``: the compiled closed form, in its Function) is asked for it."""
        backend = self.backend
        own = getattr(backend, "step_without_gravity", None)
        if own is not None:
            return own(self.terms, self.stack, q, dq, t)
        return torque_without_gravity(backend.step(self.terms, self.stack, q, dq, t), self.terms.g)

    def problem_size_rcm(self) -> int:
        """Number of rows of the first task of the constraint level (the RCM residual size)."""
        return self.stack.levels[0][0].size

    def command_sent(self, command: np.ndarray) -> None:
        """Tell the backend which command [N m, without gravity] was sent for the last step."""
        self.backend.command_sent(command)

    def torque_without_gravity(self, tau: np.ndarray) -> np.ndarray:
        """tau minus the gravity torque at the last evaluated state [N m]."""
        return torque_without_gravity(tau, self.terms.g)
