"""A controller: task stack + backend, mapping (q, q̇, t) to joint torques."""

from __future__ import annotations

import math

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.formulation.stack import TaskStack
from rcmqp.model.robot import RobotModel
from rcmqp.model.terms import ModelTerms
from rcmqp.solvers.base import Backend
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.tasks import RCM

_FLOAT = np.dtype(float)


JOINT_LIMIT_TOLERANCE = 0.05
"""How far [rad] a checked state's q may lie beyond the joint limits (a measured arm rests on them; more is
a wrong state or unit)."""


def valid_state(n: int, q, dq, t) -> bool:
    """True for the usual valid state (float64 arrays of shape (n,), a float t, all finite), in one expression;
    False also for some valid states, which :func:`check_state` decides."""
    return (type(q) is np.ndarray and type(dq) is np.ndarray and q.dtype is _FLOAT and dq.dtype is _FLOAT
            and q.shape == dq.shape == (n,) and type(t) is float
            and math.isfinite(sum(q.tolist()) + sum(dq.tolist()) + t))


def check_state(n: int, q, dq, t) -> None:
    """Raise :class:`InvalidInputError` unless q and dq are finite real numpy arrays of shape (n,) and t
    is a finite number."""
    if valid_state(n, q, dq, t):
        return
    for name, x in (("q", q), ("dq", dq)):
        if not isinstance(x, np.ndarray):
            raise InvalidInputError(f"controller: {name} must be a numpy array of shape ({n},), got {type(x).__name__}")
        if x.dtype.kind not in "fiu":  # pinocchio and numpy would fail on them with their own errors
            raise InvalidInputError(f"controller: {name} must be a numpy array of real numbers, got dtype {x.dtype}")
        if x.shape != (n,):
            raise InvalidInputError(f"controller: q and dq must have shape ({n},), got {q.shape} and {dq.shape}")
        if not np.all(np.isfinite(x)):
            raise InvalidInputError(f"controller: {name} contains NaN or inf: {x!r}")
    if isinstance(t, bool) or not isinstance(t, (int, float, np.floating, np.integer)) or not math.isfinite(t):
        raise InvalidInputError(f"controller: t must be a finite time [s], got {t!r}")


class Controller:
    """Binds a stack and a backend to a robot: :meth:`command` gives τ − g [N m] (the loop's call), :meth:`step`
    the full torque τ, each leaving that step's :attr:`problem`; dt [s]: the control period."""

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
        for frame in (robot.ref_frame, robot.tip_frame):  # the tool's points, in every step's problem
            self.terms.require(frame)
        for task in stack.row_tasks:
            task.signal(0.0)  # a trajectory of the wrong shape or non-finite raises here, naming the task
        stack.bind(self.terms)
        self.backend.bind(robot, stack)
        self.backend.attach(self.terms)

    @property
    def problem(self) -> Problem | None:
        """The problem of the last step (rows, targets, model terms at that state)."""
        return self.backend.problem

    _last_t = -math.inf
    """The time [s] of the last checked step (time may not go back without a reset)."""

    def reset(self, q0: np.ndarray, check_trocar: bool = True) -> None:
        """Set the initial configuration (null-space reference) and reset the backend's state; with
        ``check_trocar`` each RCM trocar must lie on the tool shaft at q0, t = 0 (within 5 mm)."""
        q0 = self.robot.check_configuration(q0, "q0")
        if check_trocar:
            self.terms.update(q0, np.zeros(self.robot.n), 0.0)
            for task in self.stack.tasks:
                if isinstance(task, RCM):
                    task.check_on_shaft(self.terms, self.robot.tool.length)
        self.stack.reset(q0)
        self.backend.reset()
        self._last_t = -math.inf

    def step(self, q: np.ndarray, dq: np.ndarray, t: float, check: bool = True) -> np.ndarray:
        """Full joint torque τ [N m] at q [rad], q̇ [rad/s] (finite arrays of shape (n,)) and t [s];
        ``check=False`` for a caller that checked the state with :func:`check_state`."""
        if check:
            self._check(q, dq, t, run=False)
        return self.backend.step(self.terms, self.stack, q, dq, t)

    def command(self, q: np.ndarray, dq: np.ndarray, t: float, check: bool = True) -> np.ndarray:
        """The command τ − g [N m] a Franka arm takes (it compensates gravity itself), as :meth:`step`; the steps
        of a run, so t may not go back without a :meth:`reset` (:meth:`step` analyses any state at any t)."""
        if check:
            self._check(q, dq, t)
        return self.backend.command(self.terms, self.stack, q, dq, t)

    def _check(self, q: np.ndarray, dq: np.ndarray, t: float, run: bool = True) -> None:
        """The state's form, q within the joint limits widened by :data:`JOINT_LIMIT_TOLERANCE` and, for the
        steps of a ``run``, time not going back since the last one (without a reset)."""
        check_state(self._n, q, dq, t)
        if run and t < self._last_t:
            raise InvalidInputError(f"t = {t} s is before the previous step's t = {self._last_t} s; "
                                    "reset() the controller to start a new run")
        limits, tol = self.robot.limits, JOINT_LIMIT_TOLERANCE
        outside = np.flatnonzero((q < limits.q_min - tol) | (q > limits.q_max + tol))
        if outside.size:
            j = int(outside[0])
            raise InvalidInputError(f"q[{j}] ({self.robot.joint_names[j]}) = {q[j]} rad is outside its limits "
                                    f"[{limits.q_min[j]}, {limits.q_max[j]}] by more than {tol} rad")
        if run:
            self._last_t = t

    def command_sent(self, command: np.ndarray) -> None:
        """Tell the backend which command [N m, without gravity] was sent for the last step."""
        self.backend.command_sent(command)
