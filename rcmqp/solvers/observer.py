"""Momentum-based external-torque observer (De Luca et al. 2006), a model-based estimate of the
joint state over the command delay, and the observer's compensation (Remark 1).

Observer, with generalized momentum p = M(q) q̇ and ṗ = τ + Cᵀ(q, q̇) q̇ − g(q) + τ_ext:

    r(t) = K_O ( p(t) − ∫₀ᵗ (τ + Cᵀ q̇ − g + r) ds − p(0) ),

so ṙ = K_O (τ_ext − r): each joint's estimate follows the true external torque through a
first-order lag with time constant 1/K_O [s]. τ is the total torque *that reached the arm*: the
command actually sent (after the safety layer's bounds and rate limit), ``delay_steps`` control
periods old, plus the arm's gravity. Discretized with the control period: the integral is advanced
with the previous period's values (zero-order hold of the command, as the robot applies it), which
is stable for K_O·dt < 2. Any difference between that τ and what the arm got enters r as if it were
an external torque, and the compensation −r feeds it back: the controller's own output instead of
the rate-limited one winds up, a wrong delay makes r follow the command's step changes.

State estimate (:class:`StateEstimator`). With realistic sensing (a velocity differentiated from
encoder positions and low-passed, one or two periods of command delay) the compensated P-law is
unstable at shallow insertion. The P-law's force-level gains act on the small effective mass
of the shaft at a trocar near the tip, so its joint-space damping M⁻¹ ∂τ/∂q̇ has eigenvalues of
300–600 rad/s at α = 0.25 (60 Hz closed-loop modes at the moving trocar's shallowest point); a
sampled loop with d periods of delay keeps a damping rate λ only for λ·dt < 2 sin(π / (2(2d + 1))),
i.e. < 1000 rad/s for d = 1 and < 620 rad/s for d = 2, and a 50 Hz velocity low-pass adds 3 ms of
lag on top. Without the observer, Coulomb friction holds the wrist joints still and damps what is
left. The observer cancels that friction, so the wrist slides. When a wrist joint then sticks at a
velocity reversal the arm loses a degree of freedom and a mode rises above 1000 rad/s. The
compensated loop then diverges within a period of the moving trocar, for any K_O tried (10–200
1/s). So the fault is in the state the controller is given, not in the estimate −r.
The backend therefore runs the controller on its own estimate. (q̂, q̇̂) is advanced each period
with the model, the torque that acted and r, and corrected by the position innovation. That estimate
is then predicted over the commands still in flight to the instant the new command reaches the arm.
The model supplies the fast dynamics, so the estimate has no filter lag and a fraction of the
differentiated encoder noise. The prediction removes the delay from the loop for the model.
There are two such estimates. The observer needs one whose correction is faster than K_O (it
turns the innovation into r); the controller gets one with a slow correction
(:data:`CONTROL_STATE_GAIN`), because encoder noise in its velocity reaches the torque through the
P-law's large joint-space gains and, at 1000 N m/s, the rate limit.

Compensation (paper, Remark 1): τ̂_ext = −r, decomposed with the constraint's dynamically
consistent projector into a free part N_cᵀ τ̂_ext (does not accelerate the RCM residual) and a
constrained part (I − N_cᵀ) τ̂_ext; each part can be weighted. :class:`ObservedBackend` wraps
any :class:`~rcmqp.solvers.base.Backend` and adds the compensation to its torque.

Everything the robot does not model shows up in r: pushes, trocar tissue, joint friction and the
controller's model mismatch.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pinocchio as pin

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.model.robot import RobotModel
from rcmqp.solvers.base import Backend, BackendWrapper

DEFAULT_GAIN = 200.0
"""Default observer gain K_O [1/s] (time constant 5 ms). At the moving trocar's shallow insertion the
tip error left by the wrist's Coulomb friction falls about as 1/K_O: 2.2 / 0.75 / 0.41 mm at 50 1/s
and 0.59 / 0.20 / 0.10 mm at 200 1/s in case d. With the state estimate, 200 1/s stays stable with
1e-5 rad encoder noise and two periods of delay at 0 and +20 % model mass (the robustness grid;
at −20 % its cell stops at 5.4 s); a higher gain passes more of that noise."""

OBSERVER_STATE_GAIN = 0.3
"""Smallest position-correction gain α of the observer's :class:`StateEstimator`."""

CONTROL_STATE_GAIN = 0.07
"""Default position-correction gain α of the estimate the controller runs on (β = 0.0025). Its
velocity passes about 1/75 of the white encoder noise that a 50 Hz low-passed finite difference
passes (7σ/s against 520σ/s). When it was chosen, α = 0.07 kept all 27 observer cells of the
robustness grid (case d, 10 s) stable; 0.1 lost the one with 1e-5 rad noise, one period of delay
and −20 % mass, and a single estimate shared with the observer (α = 0.3) lost three. On the
current code one cell stops (1e-5 rad, two periods, −20 %), as it does at 0.05 and 0.077. The price is a slower
answer to what r has not caught up with yet. During an 8 N flange push at K_O = 200 1/s the mean
RCM residual is 0.04 mm, against 0.013 mm at α = 0.3 and 0.18 mm without the observer; at
K_O = 50 1/s it is 0.15–0.18 mm. With cleaner encoders a larger α can be given."""

SENSING_ACCELERATION_NOISE = 0.032
"""σ_w [rad/s²]: the joint acceleration per period that the model (with r) does not explain, the
process noise of :func:`state_gain_for_noise`. Chosen so that the FR3 default encoder noise
(5e-7 rad) gives α = 0.3, :data:`OBSERVER_STATE_GAIN`; an assumption, not identified."""

MAX_SENSING_STATE_GAIN = 0.5
"""Largest α of :func:`state_gain_for_noise` (noise-free encoders): half of each innovation
is still the model's, which keeps the prediction's smoothing when the arm sticks."""


def state_gain_for_noise(noise_std: float, dt: float,
                         acceleration_noise: float = SENSING_ACCELERATION_NOISE) -> float:
    """Position-correction gain α of a :class:`StateEstimator` for encoder noise σ_n [rad] at
    period dt [s]: the steady-state Kalman gain of a position–velocity filter whose model errs by
    white acceleration σ_w [rad/s²] per period. With the tracking index Λ = σ_w dt² / σ_n,
    r = (4 + Λ − √(8Λ + Λ²)) / 4 and α = 1 − r² (Kalata 1984; its β is the Benedict–Bordner
    β = α²/(2 − α) of :class:`StateEstimator` to within 3 %), at most
    :data:`MAX_SENSING_STATE_GAIN`. At 1 ms: 0.5 for σ_n ≤ 1.3e-7 rad, 0.3 at 5e-7, 0.077 at 1e-5."""
    if not (np.isfinite(noise_std) and noise_std >= 0 and np.isfinite(dt) and dt > 0
            and np.isfinite(acceleration_noise) and acceleration_noise > 0):
        raise InvalidInputError(f"state_gain_for_noise: noise std [rad] must be non-negative, dt [s] and "
                                f"acceleration noise [rad/s²] positive, got {noise_std}, {dt}, {acceleration_noise}")
    if noise_std == 0:
        return MAX_SENSING_STATE_GAIN
    index = acceleration_noise * dt**2 / noise_std
    r = (4.0 + index - np.sqrt(8.0 * index + index**2)) / 4.0
    return float(min(1.0 - r**2, MAX_SENSING_STATE_GAIN))


class MomentumObserver:
    """Estimates τ_ext [N m] from (q, q̇, t) and the torque that reached the arm.

    gain K_O [1/s]: scalar or per joint, positive. Call :meth:`update` once per control step with
    the state and the command [N m, without gravity] that acted over the period since the last call.
    """

    def __init__(self, robot: RobotModel, gain: float | np.ndarray = DEFAULT_GAIN) -> None:
        n = robot.n
        k = np.full(n, float(gain)) if np.ndim(gain) == 0 else np.asarray(gain, dtype=float)
        if k.shape != (n,) or not np.all(np.isfinite(k)) or np.any(k <= 0):
            raise InvalidInputError(f"observer gain K_O must be positive, scalar or shape ({n},), got {gain}")
        self.robot = robot
        self.gain = k
        self._data = robot.model.createData()
        self._lower = np.tril_indices(n, -1)
        self.reset()

    def reset(self) -> None:
        """Forget the history; the next update starts the integral (r = 0 there)."""
        n = self.robot.n
        self.r = np.zeros(n)
        self._p0: np.ndarray | None = None
        self._integral = np.zeros(n)
        self._beta = np.zeros(n)  # Cᵀ q̇ − g at the previous update
        self._g = np.zeros(n)  # g at the previous update
        self._t = 0.0

    def update(self, q: np.ndarray, dq: np.ndarray, t: float, applied: np.ndarray) -> np.ndarray:
        """Advance to state (q [rad], q̇ [rad/s]) at time t [s], the arm having applied ``applied``
        [N m, without gravity; the arm adds its own] since the last update; return r [N m]."""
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
            self._integral += dt * (applied + self._g + self._beta + self.r)
        self.r = self.gain * (p - self._integral - self._p0)
        self._beta = C.T @ dq - g
        self._g = g.copy()
        self._t = t
        return self.r.copy()


class StateEstimator:
    """Joint state (q̂ [rad], q̇̂ [rad/s]) from measured positions, the torque that acted and an
    external-torque estimate, with the robot model (pinocchio's ABA).

    Each period the previous estimate is advanced over the elapsed time dt with q̈ = M⁻¹(u + g + r
    − h) (u the command that acted, the arm adding its own gravity g; semi-implicit Euler, as the
    simulator and the robot's zero-order hold), then corrected by the position innovation
    e = q_meas ⊖ q̂⁻: q̂ = q̂⁻ ⊕ α e, q̇̂ = q̇̂⁻ + (β/dt) e, β = α²/(2 − α) (the Benedict–Bordner
    pair, the least velocity noise for a given α). gain α in (0, 1), scalar or per joint: smaller
    passes less encoder noise and corrects the model's errors more slowly. With r from elsewhere
    this is stable for every α. The measured velocity is used only to start.

    Fed back into the momentum observer (:meth:`for_observer`), the innovation becomes r: per joint,
    r/M changes by K_O β e/dt per period, so (q̂, q̇̂, r/M) is a third-order filter with gains
    (α, β, γ = K_O β dt). Its error polynomial is w³ + (α + β + γ) w² + (β + 2γ) w + γ in w = z − 1,
    stable only for K_O dt < α/(1 − α).
    """

    def __init__(self, robot: RobotModel, gain: float | np.ndarray) -> None:
        n = robot.n
        alpha = np.full(n, float(gain)) if np.ndim(gain) == 0 else np.asarray(gain, dtype=float)
        if alpha.shape != (n,) or not np.all((alpha > 0) & (alpha < 1)):
            raise InvalidInputError(f"state estimate gain α must be in (0, 1), scalar or shape ({n},), got {gain}")
        self.robot = robot
        self.alpha = alpha
        self.beta = alpha**2 / (2.0 - alpha)
        self._data = robot.model.createData()
        self.reset()

    @classmethod
    def for_observer(cls, robot: RobotModel, observer_gain: float | np.ndarray, dt: float) -> StateEstimator:
        """The estimate the momentum observer of gain K_O [1/s] runs on, at control period dt [s]:
        per joint α = max(:data:`OBSERVER_STATE_GAIN`, 2 K_O dt / (1 + 2 K_O dt)), at least
        half-way inside the stability bound. For K_O = 200 1/s and dt = 1 ms that is α = 0.3."""
        k = np.asarray(observer_gain, dtype=float)
        if not (np.all(np.isfinite(k)) and np.all(k > 0) and np.isfinite(dt) and dt > 0):
            raise InvalidInputError(f"state estimate: observer gain K_O [1/s] and dt [s] must be positive, "
                                    f"got {observer_gain} and {dt}")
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
    """A backend plus the observer's sign-inverted estimate, split by the RCM projector, run on a
    model-based state estimate.

    τ = τ_inner + w_f N_cᵀ (−r) + w_c (I − N_cᵀ)(−r), with N_cᵀ = I − J_cᵀ Λ_c J_c M⁻¹ from the
    step's problem. free_weight w_f and constrained_weight w_c in [0, 1] (both 1: full
    compensation τ̂_ext = −r); delay_steps: the robot's command latency [control periods].
    estimate_state: the observer runs on :attr:`estimator` (:meth:`StateEstimator.for_observer`).
    The inner backend is evaluated at :attr:`control_estimator`'s state (α = ``state_gain``),
    predicted ``delay_steps`` periods ahead to when the command reaches the arm. The gravity in
    its torque is the arm's there, so
    :meth:`~rcmqp.runtime.controller.Controller.command` gives the command for that
    state. False: both at the measured state, as given. ``history`` keeps t, r and both
    compensation parts per step.

    With both weights 0 it adds nothing to the torque: the backend then runs on the estimate
    alone, as sensing (the robustness grid's observer-off cells, with ``state_gain`` from
    :func:`state_gain_for_noise`).

    The observer integrates the command that was sent: the loop reports it through
    :meth:`command_sent` (after the safety layer). A step whose command was not reported (the
    backend used without the loop) counts as having sent this backend's own output. :attr:`problem`
    is the problem at the measured state (what the log records). Estimate and prediction need
    :meth:`step`; :meth:`solve` of a given problem uses that problem's state.
    """

    def __init__(
        self, inner: Backend, gain: float | np.ndarray = DEFAULT_GAIN, free_weight: float = 1.0,
        constrained_weight: float = 1.0, delay_steps: int = 0, estimate_state: bool = True,
        state_gain: float = CONTROL_STATE_GAIN,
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

    def _advance(self, n: int) -> np.ndarray:
        """The command that acted over the period that just ended (zero before the first arrived)."""
        if self._unreported is not None:
            self._sent.append(self._unreported)
            self._unreported = None
        return self._sent.popleft() if len(self._sent) > self.delay_steps else np.zeros(n)

    def _in_flight(self, n: int) -> list[np.ndarray]:
        """The commands that will act over the next ``delay_steps`` periods, oldest first."""
        return [np.zeros(n)] * (self.delay_steps - len(self._sent)) + list(self._sent)

    def step(self, terms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        if self.observer is None:
            raise InvalidInputError("ObservedBackend: bind() was not called")
        applied = self._advance(len(q))
        if self.estimator is None or self.control_estimator is None:
            self._measured = None
            r = self.observer.update(q, dq, t, applied)
            return self._compensate(self.inner.step(terms, stack, q, dq, t), self.inner.problem, r, t)
        r_last = self.observer.r
        r = self.observer.update(*self.estimator.update(q, dq, t, applied, r_last), t, applied)
        q_est, dq_est = self.control_estimator.update(q, dq, t, applied, r_last)
        q_next, dq_next = self.control_estimator.predict(q_est, dq_est, self._in_flight(len(q)), r, terms.dt)
        predicted_terms = self._predicted_terms if self._predicted_terms is not None else terms
        tau = self.inner.step(predicted_terms, stack, q_next, dq_next, t + self.delay_steps * terms.dt)
        predicted = self.inner.problem
        tau = self._compensate(tau, predicted, r, t)
        terms.update(q, dq, t)  # the log and the loop's gravity read the measured state
        self._measured = stack.evaluate(terms)
        return tau - predicted.g + terms.g

    def solve(self, problem: Problem) -> np.ndarray:
        if self.observer is None:
            raise InvalidInputError("ObservedBackend: bind() was not called")
        self._measured = None
        r = self.observer.update(problem.q, problem.dq, problem.t, self._advance(len(problem.q)))
        return self._compensate(self.inner.solve(problem), problem, r, problem.t)

    def _compensate(self, tau: np.ndarray, problem: Problem, r: np.ndarray, t: float) -> np.ndarray:
        """``tau`` plus the weighted compensation of r, split with ``problem``'s projector; the
        history records it at the measurement time t [s]."""
        constraint = problem.levels[0]
        Jc = constraint.jacobian
        estimate = -r
        constrained = Jc.T @ (constraint.inertia @ (Jc @ (problem.Minv @ estimate)))  # (I − N_cᵀ) τ̂
        free = estimate - constrained  # N_cᵀ τ̂
        tau = tau + self.free_weight * free + self.constrained_weight * constrained
        self._unreported = tau - problem.g
        h = self.history
        h["t"].append(t)
        h["r"].append(r)
        h["free"].append(free)
        h["constrained"].append(constrained)
        return tau

    def arrays(self) -> dict[str, np.ndarray]:
        """The history as arrays: t (k,), r, free, constrained (k, n) [s, N m]."""
        return {k: np.asarray(v) for k, v in self.history.items()}
