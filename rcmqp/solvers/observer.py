"""Momentum-based external-torque observer (De Luca et al. 2006) and its compensation (Remark 1).

Observer, with generalized momentum p = M(q) q̇ and ṗ = τ + Cᵀ(q, q̇) q̇ − g(q) + τ_ext:

    r(t) = K_O ( p(t) − ∫₀ᵗ (τ + Cᵀ q̇ − g + r) ds − p(0) ),

so ṙ = K_O (τ_ext − r): each joint's estimate follows the true external torque through a
first-order lag with time constant 1/K_O [s]. τ is the total torque *that reached the arm*: the
command actually sent (after the safety layer's bounds and rate limit), ``delay_steps`` control
periods old, plus the arm's gravity. Discretized with the control period: the integral is advanced
with the previous period's values (zero-order hold of the command, as the robot applies it), which
is stable for K_O·dt < 2.

Why the applied torque and not the controller's own output: any difference between the two
enters r as if it were an external torque, and the compensation −r feeds it back into the next
command. Where the safety layer's rate limit clips the command, r would hold the clipped part and
−r ask for more: a wind-up. A wrong delay makes r follow the command's step changes.

Known limit: at the shallow insertion of case d (α = 0.25, moving trocar) with one period of
command delay and the sensing realism, the compensated loop still diverges within ~3 s. The cause
is not the estimate (it reads ~0.1 N m before the onset) but the loop it closes: the P-law's
effective joint damping there (eigenvalues of M⁻¹ ∂τ/∂q̇ up to ~900 rad/s) leaves almost no phase
margin to a 1 ms delay, torque ripple reaches the 1000 N m/s rate limit, and the simulated joint
friction is what dissipates it. The observer estimates that friction and cancels it; without the
observer and without joint friction the same case diverges the same way. A softer RCM task
(kp 500 N/m instead of 1500) keeps it stable with the observer.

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


class MomentumObserver:
    """Estimates τ_ext [N m] from (q, q̇, t) and the torque that reached the arm.

    gain K_O [1/s]: scalar or per joint, positive; delay_steps: control periods between sending a
    command and the arm applying it (the robot's command latency). Call :meth:`update` once per
    control step with the measured state, then :meth:`sent` with the command (without gravity)
    sent for that step.
    """

    def __init__(self, robot: RobotModel, gain: float | np.ndarray = 50.0, delay_steps: int = 0) -> None:
        n = robot.n
        k = np.full(n, float(gain)) if np.ndim(gain) == 0 else np.asarray(gain, dtype=float)
        if k.shape != (n,) or not np.all(np.isfinite(k)) or np.any(k <= 0):
            raise InvalidInputError(f"observer gain K_O must be positive, scalar or shape ({n},), got {gain}")
        if int(delay_steps) != delay_steps or delay_steps < 0:
            raise InvalidInputError(f"observer delay_steps must be a non-negative integer, got {delay_steps}")
        self.robot = robot
        self.gain = k
        self.delay_steps = int(delay_steps)
        self._data = robot.model.createData()
        self.reset()

    def reset(self) -> None:
        """Forget the history; the next update starts the integral (r = 0 there)."""
        n = self.robot.n
        self.r = np.zeros(n)
        self._p0: np.ndarray | None = None
        self._integral = np.zeros(n)
        self._beta = np.zeros(n)  # Cᵀ q̇ − g at the previous update
        self._g = np.zeros(n)  # g at the previous update
        self._sent: deque[np.ndarray] = deque()  # commands without gravity on their way to the arm
        self._t = 0.0

    def update(self, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        """Advance to state (q [rad], q̇ [rad/s]) at time t [s]; return the estimate r [N m]."""
        model, data = self.robot.model, self._data
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        C = pin.computeCoriolisMatrix(model, data, q, dq)
        g = pin.computeGeneralizedGravity(model, data, q)
        p = M @ dq
        if self._p0 is None:
            self._p0 = p.copy()
        else:
            dt = t - self._t
            if not dt > 0:
                raise InvalidInputError(f"observer: time must increase, got {t} after {self._t}")
            tau = self._g.copy()  # the arm adds gravity to the command that reached it (none yet: zero)
            if len(self._sent) > self.delay_steps:
                tau += self._sent.popleft()
            self._integral += dt * (tau + self._beta + self.r)
        self.r = self.gain * (p - self._integral - self._p0)
        self._beta = C.T @ dq - g
        self._g = g.copy()
        self._t = t
        return self.r.copy()

    def sent(self, command: np.ndarray) -> None:
        """Record the command [N m, without gravity] sent after the last update; the arm applies
        it ``delay_steps`` periods later."""
        self._sent.append(np.array(command, dtype=float))


class ObservedBackend(BackendWrapper):
    """A backend plus the observer's sign-inverted estimate, split by the RCM projector.

    τ = τ_inner + w_f N_cᵀ (−r) + w_c (I − N_cᵀ)(−r), with N_cᵀ = I − J_cᵀ Λ_c J_c M⁻¹ from the
    step's problem. free_weight w_f and constrained_weight w_c in [0, 1] (both 1: full
    compensation τ̂_ext = −r); delay_steps: the robot's command latency [control periods].
    ``history`` keeps t, r and both compensation parts per step.

    The observer integrates the command that was sent: the loop reports it through
    :meth:`command_sent` (after the safety layer). A step whose command was not reported (the
    backend used without the loop) counts as having sent this backend's own output.
    """

    def __init__(
        self, inner: Backend, gain: float | np.ndarray = 50.0, free_weight: float = 1.0,
        constrained_weight: float = 1.0, delay_steps: int = 0,
    ) -> None:
        for name, w in (("free_weight", free_weight), ("constrained_weight", constrained_weight)):
            if not 0.0 <= w <= 1.0:
                raise InvalidInputError(f"ObservedBackend.{name} must be in [0, 1], got {w}")
        super().__init__(inner, "observer")
        self.gain = gain
        self.free_weight = free_weight
        self.constrained_weight = constrained_weight
        self.delay_steps = delay_steps
        self.observer: MomentumObserver | None = None
        self.history: dict[str, list] = {"t": [], "r": [], "free": [], "constrained": []}
        self._unreported: np.ndarray | None = None  # own output (without gravity) not yet reported as sent

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        self.observer = MomentumObserver(robot, self.gain, self.delay_steps)

    def reset(self) -> None:
        super().reset()
        if self.observer is not None:
            self.observer.reset()
        self.history = {k: [] for k in self.history}
        self._unreported = None

    def command_sent(self, command: np.ndarray) -> None:
        """The command [N m, without gravity] actually sent for the last solve."""
        super().command_sent(command)
        if self.observer is not None:
            self.observer.sent(command)
        self._unreported = None

    def step(self, terms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        return self.adjust(self.inner.step(terms, stack, q, dq, t), self.inner.problem)

    def solve(self, problem: Problem) -> np.ndarray:
        return self.adjust(self.inner.solve(problem), problem)

    def adjust(self, tau: np.ndarray, problem) -> np.ndarray:
        if self.observer is None or problem is None:
            raise InvalidInputError("ObservedBackend: bind() was not called")
        if self._unreported is not None:
            self.observer.sent(self._unreported)
        r = self.observer.update(problem.q, problem.dq, problem.t)
        constraint = problem.levels[0]
        Jc = constraint.jacobian
        estimate = -r
        constrained = Jc.T @ (constraint.inertia @ (Jc @ (problem.Minv @ estimate)))  # (I − N_cᵀ) τ̂
        free = estimate - constrained  # N_cᵀ τ̂
        tau = tau + self.free_weight * free + self.constrained_weight * constrained
        self._unreported = tau - problem.g
        h = self.history
        h["t"].append(problem.t)
        h["r"].append(r)
        h["free"].append(free)
        h["constrained"].append(constrained)
        return tau

    def arrays(self) -> dict[str, np.ndarray]:
        """The history as arrays: t (k,), r, free, constrained (k, n) [s, N m]."""
        return {k: np.asarray(v) for k, v in self.history.items()}
