"""Momentum observer of external joint torques, a model-based state estimate over the command
delay, and the observer's compensation as a backend wrapper (equations: docs/observer.md)."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import numpy as np
import pinocchio as pin

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.limits.joint_limits import per_joint
from rcmqp.model.robot import RobotModel
from rcmqp.solvers.base import Backend, BackendWrapper

DEFAULT_GAIN = 200.0
"""Default observer gain K_O [1/s] (time constant 5 ms)."""

OBSERVER_STATE_GAIN = 0.3
"""Smallest position-correction gain α of the observer's :class:`StateEstimator`."""

CONTROL_STATE_GAIN = 0.07
"""Default position-correction gain α of the estimate the controller runs on (β = 0.0025)."""

SENSING_ACCELERATION_NOISE = 0.032
"""σ_w [rad/s²]: the per-period joint acceleration the model does not explain (an assumption)."""

MAX_SENSING_STATE_GAIN = 0.5
"""Largest α of :func:`state_gain_for_noise` (noise-free encoders)."""


def state_gain_for_noise(noise_std: float, dt: float) -> float:
    """Position-correction gain α of a :class:`StateEstimator` for encoder noise σ_n [rad] at period
    dt [s]: the steady-state Kalman gain of a position–velocity filter, at most 0.5."""
    if not (np.isfinite(noise_std) and noise_std >= 0 and np.isfinite(dt) and dt > 0):
        raise InvalidInputError(f"state_gain_for_noise: noise std [rad] must be non-negative and dt [s] positive, "
                                f"got {noise_std}, {dt}")
    if noise_std == 0:
        return MAX_SENSING_STATE_GAIN
    index = SENSING_ACCELERATION_NOISE * dt**2 / noise_std
    r = (4.0 + index - np.sqrt(8.0 * index + index**2)) / 4.0
    return float(min(1.0 - r**2, MAX_SENSING_STATE_GAIN))


class MomentumObserver:
    """Estimates τ_ext [N m] from (q, q̇, t) and the torque that reached the arm [N m, without gravity], updated once
    per step; gain K_O [1/s], scalar or per joint."""

    def __init__(self, robot: RobotModel, gain: float | np.ndarray = DEFAULT_GAIN) -> None:
        self.robot = robot
        self.gain = per_joint("observer", "gain K_O", gain, robot.n)
        self._data = robot.model.createData()
        self._lower = np.tril_indices(robot.n, -1)
        self.reset()

    def reset(self) -> None:
        """Forget the history; the next update starts the integral (r = 0 there)."""
        n = self.robot.n
        self.r = np.zeros(n)
        self._p0: np.ndarray | None = None
        self._integral = np.zeros(n)
        self._beta = np.zeros(n)  # Cᵀ q̇ − g at the previous update
        self._g = np.zeros(n)  # g at the previous update
        self.measured = np.zeros(n)
        """The measured external torque [N m] of the last update (acting over the coming period)."""
        self._t = 0.0

    def update(self, q: np.ndarray, dq: np.ndarray, t: float, applied: np.ndarray,
               known: np.ndarray | None = None) -> np.ndarray:
        """Advance to (q [rad], q̇ [rad/s]) at t [s] after ``applied`` [N m, without gravity] since the last update;
        ``known``: the measured external torque [N m], not estimated; return r [N m], the rest of τ_ext."""
        model, data = self.robot.model, self._data
        M = pin.crba(model, data, q)  # upper triangle only
        M[self._lower] = M.T[self._lower]
        C = pin.computeCoriolisMatrix(model, data, q, dq)
        g = pin.computeGeneralizedGravity(model, data, q)
        p = M @ dq
        if self._p0 is None:
            self._p0 = p.copy()
        else:
            dt = t - self._t
            if not dt > 0:
                raise InvalidInputError(f"observer: time must increase, got {t} after {self._t}")
            self._integral += dt * (applied + self.measured + self._g + self._beta + self.r)
        self.r = self.gain * (p - self._integral - self._p0)
        self._beta = C.T @ dq - g
        self._g = g.copy()
        self.measured[...] = 0.0 if known is None else known
        self._t = t
        return self.r.copy()


class StateEstimator:
    """Joint state (q̂ [rad], q̇̂ [rad/s]) from measured positions, the torque that acted and an external torque
    estimate, predicted by the model and corrected with gain α in (0, 1), scalar or per joint (docs/observer.md)."""

    def __init__(self, robot: RobotModel, gain: float | np.ndarray) -> None:
        alpha = per_joint("state estimate", "gain α", gain, robot.n)
        if np.any(alpha >= 1):
            raise InvalidInputError(f"state estimate gain α must be in (0, 1), got {gain}")
        self.robot = robot
        self.alpha = alpha
        self.beta = alpha**2 / (2.0 - alpha)
        self._data = robot.model.createData()
        self.reset()

    @classmethod
    def for_observer(cls, robot: RobotModel, observer_gain: float | np.ndarray, dt: float) -> StateEstimator:
        """The estimate the momentum observer of gain K_O [1/s] runs on at period dt [s] (α: docs/observer.md)."""
        k = per_joint("state estimate", "observer gain K_O [1/s]", observer_gain, robot.n)
        if not (np.isfinite(dt) and dt > 0):
            raise InvalidInputError(f"state estimate: dt [s] must be positive, got {dt}")
        return cls(robot, np.maximum(OBSERVER_STATE_GAIN, 2.0 * k * dt / (1.0 + 2.0 * k * dt)))

    def reset(self) -> None:
        """Forget the estimate; the next update starts from the measurement."""
        self.q: np.ndarray | None = None
        self.dq: np.ndarray | None = None
        self._t = 0.0

    def advance(self, q: np.ndarray, dq: np.ndarray, command: np.ndarray, external: np.ndarray,
                dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The model's state dt [s] after (q, q̇) under ``command`` [N m, without gravity] and
        ``external`` [N m]."""
        model, data = self.robot.model, self._data
        g = pin.computeGeneralizedGravity(model, data, q)
        ddq = pin.aba(model, data, q, dq, command + g + external)
        dq = dq + dt * ddq
        return pin.integrate(model, q, dt * dq), dq

    def update(self, q: np.ndarray, dq: np.ndarray, t: float, applied: np.ndarray,
               external: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Estimate at time t [s] from the measured q [rad] (q̇ [rad/s] only at the first call), the
        command ``applied`` since the last call and the external torque ``external`` [N m]."""
        if self.q is None:
            self.q, self.dq = np.array(q, dtype=float), np.array(dq, dtype=float)
        else:
            dt = t - self._t
            if not dt > 0:
                raise InvalidInputError(f"state estimate: time must increase, got {t} after {self._t}")
            q_prior, dq_prior = self.advance(self.q, self.dq, applied, external, dt)
            innovation = pin.difference(self.robot.model, q_prior, q)
            self.q = pin.integrate(self.robot.model, q_prior, self.alpha * innovation)
            self.dq = dq_prior + (self.beta / dt) * innovation
        self._t = t
        return self.q.copy(), self.dq.copy()

    def predict(self, q: np.ndarray, dq: np.ndarray, commands, external: np.ndarray,
                dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(q, q̇) advanced by one period dt [s] per command of ``commands`` (oldest first)."""
        for command in commands:
            q, dq = self.advance(q, dq, command, external, dt)
        return q, dq


class ObservedBackend(BackendWrapper):
    """A backend plus the observer's compensation of τ̂ = r + ``known(q, t)`` (measured external torque [N m], else 0),
    optionally on a state estimate ``delay_steps`` ahead; ``history``: keep each step's estimate (docs/observer.md)."""

    def __init__(
        self, inner: Backend, gain: float | np.ndarray = DEFAULT_GAIN, free_weight: float = 1.0,
        constrained_weight: float = 1.0, delay_steps: int = 0, estimate_state: bool = True,
        state_gain: float = CONTROL_STATE_GAIN, known: Callable[[np.ndarray, float], np.ndarray] | None = None,
        history: bool = True,
    ) -> None:
        for name, w in (("free_weight", free_weight), ("constrained_weight", constrained_weight)):
            if not 0.0 <= w <= 1.0:
                raise InvalidInputError(f"ObservedBackend.{name} must be in [0, 1], got {w}")
        if int(delay_steps) != delay_steps or delay_steps < 0:
            raise InvalidInputError(f"ObservedBackend.delay_steps must be a non-negative integer, got {delay_steps}")
        super().__init__(inner, "observer")
        self.gain = gain
        self.free_weight = free_weight
        self.constrained_weight = constrained_weight
        self.delay_steps = int(delay_steps)
        self.estimate_state = bool(estimate_state)
        self.state_gain = state_gain
        self.keep_history = bool(history)
        self.known = known
        self.observer: MomentumObserver | None = None
        self.estimator: StateEstimator | None = None  # the observer's
        self.control_estimator: StateEstimator | None = None  # the one the inner backend runs on
        self.history: dict[str, list] = {"t": [], "r": [], "free": [], "constrained": []}
        self._sent: deque[np.ndarray] = deque()  # commands without gravity on their way to the arm
        self._unreported: np.ndarray | None = None  # own output (without gravity) not yet reported as sent
        self._measured: Problem | None = None  # the problem at the measured state, when the inner one is not
        self._predicted_terms = None  # the inner backend's terms when it runs on the predicted state

    @property
    def problem(self) -> Problem | None:  # type: ignore[override]
        return self._measured if self._measured is not None else self.inner.problem

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        self.observer = MomentumObserver(robot, self.gain)
        self.estimator = self.control_estimator = None
        if self.estimate_state:
            self.control_estimator = StateEstimator(robot, self.state_gain)

    def attach(self, terms) -> None:
        if self.estimate_state:
            # the inner backend evaluates the predicted state in its own terms: the measured
            # state's evaluation after it (for the log) must not overwrite its problem's views
            self._predicted_terms = terms.sibling()
            self.inner.attach(self._predicted_terms)
            self.estimator = StateEstimator.for_observer(terms.robot, self.gain, terms.dt)
        else:
            self._predicted_terms = None
            super().attach(terms)

    def reset(self) -> None:
        super().reset()
        for part in (self.observer, self.estimator, self.control_estimator):
            if part is not None:
                part.reset()
        self.history = {k: [] for k in self.history}
        self._sent.clear()
        self._unreported = None
        self._measured = None

    def command_sent(self, command: np.ndarray) -> None:
        """The command [N m, without gravity] actually sent for the last solve."""
        super().command_sent(command)
        self._sent.append(np.array(command, dtype=float))
        self._unreported = None

    def _inputs(self, q: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray | None]:
        """The command that acted over the last period (zero before the first) and ``known`` [N m] (or None)."""
        if self.observer is None:
            raise InvalidInputError("ObservedBackend: bind() was not called")
        if self._unreported is not None:
            self._sent.append(self._unreported)
            self._unreported = None
        applied = self._sent.popleft() if len(self._sent) > self.delay_steps else np.zeros(len(q))
        return applied, None if self.known is None else np.asarray(self.known(q, t), dtype=float)

    def _in_flight(self, n: int) -> list[np.ndarray]:
        """The commands that will act over the next ``delay_steps`` periods, oldest first."""
        return [np.zeros(n)] * (self.delay_steps - len(self._sent)) + list(self._sent)

    def step(self, terms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        applied, known = self._inputs(q, t)
        if self.estimator is None or self.control_estimator is None:
            self._measured = None
            r = self.observer.update(q, dq, t, applied, known)
            return self._compensate(self.inner.step(terms, stack, q, dq, t), self.inner.problem, r, t, known)
        last = self.observer.r + self.observer.measured  # the external torque over the period that ended
        r = self.observer.update(*self.estimator.update(q, dq, t, applied, last), t, applied, known)
        q_est, dq_est = self.control_estimator.update(q, dq, t, applied, last)
        external = r if known is None else r + known
        q_next, dq_next = self.control_estimator.predict(q_est, dq_est, self._in_flight(len(q)), external, terms.dt)
        tau = self.inner.step(self._predicted_terms, stack, q_next, dq_next, t + self.delay_steps * terms.dt)
        predicted = self.inner.problem
        tau = self._compensate(tau, predicted, r, t, known)
        terms.update(q, dq, t)  # the log and the loop's gravity read the measured state
        self._measured = stack.evaluate(terms)
        return tau - predicted.g + terms.g

    def solve(self, problem: Problem) -> np.ndarray:
        self._measured = None
        applied, known = self._inputs(problem.q, problem.t)
        r = self.observer.update(problem.q, problem.dq, problem.t, applied, known)
        return self._compensate(self.inner.solve(problem), problem, r, problem.t, known)

    def _compensate(self, tau: np.ndarray, problem: Problem, r: np.ndarray, t: float,
                    known: np.ndarray | None = None) -> np.ndarray:
        """``tau`` plus the weighted compensation of r and ``known``; the history records it at time t [s]."""
        constraint = problem.levels[0]
        Jc = constraint.jacobian
        estimate = -r if known is None else -(r + known)
        constrained = Jc.T @ (constraint.inertia @ (Jc @ (problem.Minv @ estimate)))  # (I − N_cᵀ) τ̂
        free = estimate - constrained  # N_cᵀ τ̂
        tau = tau + self.free_weight * free + self.constrained_weight * constrained
        self._unreported = tau - problem.g
        if self.keep_history:
            for record, value in zip(self.history.values(), (t, r, free, constrained), strict=True):
                record.append(value)
        return tau

    def arrays(self) -> dict[str, np.ndarray]:
        """The history as arrays: t (k,), r, free, constrained (k, n) [s, N m]."""
        return {k: np.asarray(v) for k, v in self.history.items()}
