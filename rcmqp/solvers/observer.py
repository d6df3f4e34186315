"""Momentum-based external-torque observer (De Luca et al. 2006) and its compensation (Remark 1).

Observer, with generalized momentum p = M(q) q̇ and ṗ = τ + Cᵀ(q, q̇) q̇ − g(q) + τ_ext:

    r(t) = K_O ( p(t) − ∫₀ᵗ (τ + Cᵀ q̇ − g + r) ds − p(0) ),

so ṙ = K_O (τ_ext − r): each joint's estimate follows the true external torque through a
first-order lag with time constant 1/K_O [s]. τ is the total motor torque (gravity included).
Discretized with the control period: the integral is advanced with the previous step's values
(zero-order hold of the command, as the robot applies it), which is stable for K_O·dt < 2.

Compensation (paper, Remark 1): τ̂_ext = −r, decomposed with the constraint's dynamically
consistent projector into a free part N_cᵀ τ̂_ext (does not accelerate the RCM residual) and a
constrained part (I − N_cᵀ) τ̂_ext; each part can be weighted. :class:`ObservedBackend` wraps
any :class:`~rcmqp.solvers.base.Backend` and adds the compensation to its torque.

Everything the robot does not model shows up in r: pushes, trocar tissue, joint friction and the
controller's model mismatch.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from rcmqp.exceptions import InvalidInputError
from rcmqp.formulation.problem import Problem
from rcmqp.model.robot import RobotModel
from rcmqp.solvers.base import Backend, BackendWrapper


class MomentumObserver:
    """Estimates τ_ext [N m] from (q, q̇, t) and the motor torque applied since the last update.

    gain K_O [1/s]: scalar or per joint, positive. Call :meth:`update` once per control step with
    the measured state, then :meth:`commanded` with the total torque sent for that step.
    """

    def __init__(self, robot: RobotModel, gain: float | np.ndarray = 50.0) -> None:
        n = robot.n
        k = np.full(n, float(gain)) if np.ndim(gain) == 0 else np.asarray(gain, dtype=float)
        if k.shape != (n,) or not np.all(np.isfinite(k)) or np.any(k <= 0):
            raise InvalidInputError(f"observer gain K_O must be positive, scalar or shape ({n},), got {gain}")
        self.robot = robot
        self.gain = k
        self._data = robot.model.createData()
        self.reset()

    def reset(self) -> None:
        """Forget the history; the next update starts the integral (r = 0 there)."""
        n = self.robot.n
        self.r = np.zeros(n)
        self._p0: np.ndarray | None = None
        self._integral = np.zeros(n)
        self._beta = np.zeros(n)  # Cᵀ q̇ − g at the previous update
        self._g = np.zeros(n)
        self._tau: np.ndarray | None = None  # total torque applied since the previous update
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
            tau = self._g if self._tau is None else self._tau  # no command yet: zero torque beyond gravity
            self._integral += dt * (tau + self._beta + self.r)
        self.r = self.gain * (p - self._integral - self._p0)
        self._beta = C.T @ dq - g
        self._g = g.copy()
        self._tau = None
        self._t = t
        return self.r.copy()

    def commanded(self, tau: np.ndarray) -> None:
        """Record the total torque [N m] (gravity included) applied until the next update."""
        self._tau = np.array(tau, dtype=float)


class ObservedBackend(BackendWrapper):
    """A backend plus the observer's sign-inverted estimate, split by the RCM projector.

    τ = τ_inner + w_f N_cᵀ (−r) + w_c (I − N_cᵀ)(−r), with N_cᵀ = I − J_cᵀ Λ_c J_c M⁻¹ from the
    step's problem. free_weight w_f and constrained_weight w_c in [0, 1] (both 1: full
    compensation τ̂_ext = −r). ``history`` keeps t, r and both compensation parts per step.
    The observer is fed this backend's own output as the applied torque (a command delay or
    rate limit downstream is therefore seen by it as a small extra disturbance).
    """

    def __init__(
        self, inner: Backend, gain: float | np.ndarray = 50.0, free_weight: float = 1.0,
        constrained_weight: float = 1.0,
    ) -> None:
        for name, w in (("free_weight", free_weight), ("constrained_weight", constrained_weight)):
            if not 0.0 <= w <= 1.0:
                raise InvalidInputError(f"ObservedBackend.{name} must be in [0, 1], got {w}")
        super().__init__(inner, "observer")
        self.gain = gain
        self.free_weight = free_weight
        self.constrained_weight = constrained_weight
        self.observer: MomentumObserver | None = None
        self.history: dict[str, list] = {"t": [], "r": [], "free": [], "constrained": []}

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        self.observer = MomentumObserver(robot, self.gain)

    def reset(self) -> None:
        super().reset()
        if self.observer is not None:
            self.observer.reset()
        self.history = {k: [] for k in self.history}

    def step(self, terms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        return self.adjust(self.inner.step(terms, stack, q, dq, t), self.inner.problem)

    def solve(self, problem: Problem) -> np.ndarray:
        return self.adjust(self.inner.solve(problem), problem)

    def adjust(self, tau: np.ndarray, problem) -> np.ndarray:
        if self.observer is None or problem is None:
            raise InvalidInputError("ObservedBackend: bind() was not called")
        r = self.observer.update(problem.q, problem.dq, problem.t)
        constraint = problem.levels[0]
        Jc = constraint.jacobian
        estimate = -r
        constrained = Jc.T @ (constraint.inertia @ (Jc @ (problem.Minv @ estimate)))  # (I − N_cᵀ) τ̂
        free = estimate - constrained  # N_cᵀ τ̂
        tau = tau + self.free_weight * free + self.constrained_weight * constrained
        self.observer.commanded(tau)
        h = self.history
        h["t"].append(problem.t)
        h["r"].append(r)
        h["free"].append(free)
        h["constrained"].append(constrained)
        return tau

    def arrays(self) -> dict[str, np.ndarray]:
        """The history as arrays: t (k,), r, free, constrained (k, n) [s, N m]."""
        return {k: np.asarray(v) for k, v in self.history.items()}
