"""Admittance for the surgeon's hand: a mass–damper–spring tip reference driven by the force at the tip,
measured or estimated from the observer's external torques (equations and figures: docs/energy.md)."""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.linalg import expm

from rcmqp.app.scenarios import SpiralScenario
from rcmqp.app.trajectory import vector3
from rcmqp.exceptions import InvalidInputError
from rcmqp.model.robot import RobotModel
from rcmqp.solvers.base import Backend, BackendWrapper
from rcmqp.solvers.observer import DEFAULT_GAIN, ObservedBackend
from rcmqp.tasks import RCM

MODES = ("3d", "insertion", "attack-angle")
"""Where the hand may move the tip: anywhere, along the shaft line only, or on the sphere about the trocar."""

ESTIMATE_DAMPING = 1e-3
"""Damping λ [m] of the least-squares force estimate (well below the Jacobians' singular values, ~0.1 m)."""


class Admittance:
    """Tip reference (p, ṗ, p̈) [m, m/s, m/s²] of M p̈ + D ṗ + K (p − rest) = F [N] (M [kg], D [N s/m],
    K [N/m]), F and the motion restricted by ``mode`` (:data:`MODES`) about the fixed ``trocar`` [m]."""

    def __init__(self, rest, trocar, mass: float = 1.0, damping: float = 25.0, stiffness: float = 100.0,
                 mode: str = "3d") -> None:
        if mode not in MODES:
            raise InvalidInputError(f"admittance: unknown mode {mode!r}; available: {', '.join(MODES)}")
        if not (np.isfinite(mass) and mass > 0 and np.isfinite(damping) and damping >= 0
                and np.isfinite(stiffness) and stiffness >= 0):
            raise InvalidInputError(f"admittance: mass [kg] must be positive, damping [N s/m] and stiffness [N/m] "
                                    f"non-negative, got {mass}, {damping}, {stiffness}")
        self.rest, self.trocar = vector3(rest, "admittance: rest [m]"), vector3(trocar, "admittance: trocar [m]")
        self.radius = float(np.linalg.norm(self.rest - self.trocar))
        if self.radius < 1e-6:
            raise InvalidInputError("admittance: the rest point must not be the trocar point")
        self.axis = (self.rest - self.trocar) / self.radius
        self.mass, self.damping, self.stiffness, self.mode = float(mass), float(damping), float(stiffness), mode
        self._step: tuple[float, np.ndarray] | None = None  # (dt, [Φ | Γ]) of the last step length
        self.reset()

    def reset(self) -> None:
        """Back to rest, at no time yet (the next :meth:`advance` only sets the time)."""
        self.p, self.v, self.a = self.rest.copy(), np.zeros(3), np.zeros(3)
        self.t: float | None = None

    def allowed(self, force: np.ndarray, p: np.ndarray) -> np.ndarray:
        """The part of ``force`` [N] (or of any vector) the mode lets act at the point p [m]."""
        if self.mode == "3d":
            return force
        n = self.axis if self.mode == "insertion" else (p - self.trocar) / np.linalg.norm(p - self.trocar)
        along = n * n.dot(force)
        return along if self.mode == "insertion" else force - along

    def _transition(self, dt: float) -> np.ndarray:
        """[Φ | Γ] (2, 3): the exact step of (e, ė) over dt [s] with the force held (zero-order hold)."""
        if self._step is None or self._step[0] != dt:
            m, d, k = self.mass, self.damping, self.stiffness
            augmented = np.array([[0.0, 1.0, 0.0], [-k / m, -d / m, 1.0 / m], [0.0, 0.0, 0.0]])
            self._step = (dt, expm(augmented * dt)[:2])
        return self._step[1]

    def advance(self, force: np.ndarray, t: float) -> None:
        """Integrate from the last time to t [s] with ``force`` [N] held (on the sphere: projected back each step)."""
        if self.t is not None and t > self.t:
            self._integrate(np.asarray(force, dtype=float), t - self.t)
        self.t = t if self.t is None else max(self.t, t)
        self.a = self._acceleration(force)

    def _integrate(self, force: np.ndarray, dt: float) -> None:
        (f00, f01, g0), (f10, f11, g1) = self._transition(dt)
        f = self.allowed(force, self.p)
        e = self.allowed(self.p - self.rest, self.p)
        self.p = self.p + (f00 - 1.0) * e + f01 * self.v + g0 * f
        self.v = f10 * e + f11 * self.v + g1 * f
        if self.mode == "attack-angle":
            offset = self.p - self.trocar
            self.p = self.trocar + self.radius * offset / np.linalg.norm(offset)
            self.v = self.allowed(self.v, self.p)

    def _acceleration(self, force: np.ndarray) -> np.ndarray:
        """p̈ [m/s²] at the current state under ``force`` [N] (on the sphere with its centripetal part)."""
        p, v = self.p, self.v
        a = self.allowed(np.asarray(force, dtype=float) - self.damping * v - self.stiffness * (p - self.rest), p)
        a = a / self.mass
        if self.mode == "attack-angle":
            a = a - (v.dot(v) / self.radius) * (p - self.trocar) / self.radius
        return a

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The state of the last :meth:`advance` (the reference moves with the force, not with t)."""
        return self.p.copy(), self.v.copy(), self.a.copy()

    def write(self, t: float, out: np.ndarray) -> None:
        """p, ṗ, p̈ into ``out`` (9,) [m, m/s, m/s²]."""
        out[:3], out[3:6], out[6:] = self.p, self.v, self.a


def admittance_response(admittance: Admittance, times: np.ndarray, force: Callable[[float], np.ndarray]) -> np.ndarray:
    """Positions [m] (k, 3) of a fresh copy of ``admittance`` at ``times`` [s], driven by ``force(t)`` [N]
    held over each period from its start (what a force applied in the simulation does)."""
    model = copy.copy(admittance)
    model.reset()
    out = np.empty((len(times), 3))
    previous = None
    for k, t in enumerate(times):
        model.advance(force(previous) if previous is not None else np.zeros(3), float(t))
        out[k] = model.p
        previous = float(t)
    return out


class TipForce:
    """The force at the tool tip [N] from external joint torques τ_ext [N m]: the damped least-squares fit
    τ_ext ≈ J_tipᵀ F + J_cᵀ f_c, the trocar's lateral reaction f_c [N] fitted and left out."""

    def __init__(self, robot: RobotModel, damping: float = ESTIMATE_DAMPING) -> None:
        self.model, self.data = robot.model, robot.model.createData()
        self.tip, self.ref = robot.frame_id(robot.tip_frame), robot.frame_id(robot.ref_frame)
        self._damping = float(damping) ** 2 * np.eye(5)
        self.trocar_reaction = np.zeros(2)

    def _tip_jacobian(self, q: np.ndarray) -> np.ndarray:
        """J_tip (3, n) [m] at q [rad], the frames placed for q."""
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        return pin.getFrameJacobian(model, data, self.tip, pin.LOCAL_WORLD_ALIGNED)[:3]

    def torque(self, q: np.ndarray, force: np.ndarray) -> np.ndarray:
        """J_tipᵀ F [N m]: the joint torque of ``force`` [N] at the tip, at q [rad]."""
        return self._tip_jacobian(q).T @ force

    def __call__(self, q: np.ndarray, tau_ext: np.ndarray, trocar: np.ndarray) -> np.ndarray:
        """F [N] at q [rad] with the trocar at ``trocar`` [m]; f_c is kept in :attr:`trocar_reaction`."""
        model, data = self.model, self.data
        j_tip = self._tip_jacobian(q)
        j_ref = pin.getFrameJacobian(model, data, self.ref, pin.LOCAL_WORLD_ALIGNED)
        placement = data.oMf[self.ref]
        j_point = j_ref[:3] + pin.skew(placement.translation - trocar) @ j_ref[3:]  # the shaft point at the trocar
        A = np.vstack((j_tip, placement.rotation[:, :2].T @ j_point)).T  # (n, 5)
        x = np.linalg.solve(A.T @ A + self._damping, A.T @ tau_ext)
        self.trocar_reaction = x[3:]
        return x[:3]


class HandGuide(BackendWrapper):
    """``inner`` with the tip task's :class:`Admittance` reference advanced each step by the hand's force: ``sensor(t)``
    [N], else estimated from ``torques()`` (τ_ext [N m]), else none; ``delay_steps``: the state's lead [periods]."""

    def __init__(self, inner: Backend, sensor: Callable[[float], np.ndarray] | None = None,
                 torques: Callable[[], np.ndarray] | None = None, tip: str = "tip", delay_steps: int = 0) -> None:
        super().__init__(inner, "guide")
        self.sensor, self.torques, self.tip, self.delay_steps = sensor, torques, tip, delay_steps
        self.lead = 0.0
        self.history: dict[str, list] = {"t": [], "force": [], "reference": []}

    def bind(self, robot, stack) -> None:
        super().bind(robot, stack)
        reference = getattr(stack.task(self.tip), "reference", None)
        if not isinstance(reference, Admittance):
            raise InvalidInputError(f"hand guide: task {self.tip!r} must track an Admittance reference")
        rcm = [t for t in stack.tasks if isinstance(t, RCM)]
        if not rcm:
            raise InvalidInputError("hand guide: the stack needs an RCM task (the trocar the admittance is about)")
        self.reference, self.rcm = reference, rcm[0]
        self.estimate = TipForce(robot)

    def attach(self, terms) -> None:
        super().attach(terms)
        self.lead = self.delay_steps * terms.dt

    def reset(self) -> None:
        super().reset()
        self.reference.reset()
        self.history = {k: [] for k in self.history}

    def force(self, q: np.ndarray, t: float) -> np.ndarray:
        """The hand's force at the tip [N] at q [rad], t [s]."""
        if self.sensor is not None:
            return vector3(self.sensor(t - self.lead), "hand guide: sensor force [N]")
        if self.torques is not None:
            return self.estimate(q, self.torques(), self.rcm.trocar_position(t))
        return np.zeros(3)

    def step(self, terms, stack, q: np.ndarray, dq: np.ndarray, t: float) -> np.ndarray:
        force = self.force(q, t)
        self.reference.advance(force, t)
        for record, value in zip(self.history.values(), (t, force, self.reference.p), strict=True):
            record.append(value)
        return self.inner.step(terms, stack, q, dq, t)

    def solve(self, problem):
        raise InvalidInputError("hand guide: the admittance advances with the state; call step, not solve")

    def arrays(self) -> dict[str, np.ndarray]:
        """The history: t (k,) [s], force (k, 3) [N], reference (k, 3) [m]."""
        return {k: np.asarray(v) for k, v in self.history.items()}


def guided(inner: Backend, source: str = "observer", sensor: Callable[[float], np.ndarray] | None = None,
           observer_gain: float = DEFAULT_GAIN, delay_steps: int = 0) -> tuple[ObservedBackend, HandGuide]:
    """(backend, guide): ``inner`` hand-guided and compensated by the momentum observer of gain K_O [1/s], the force
    from the observer ("observer"), ``sensor`` ("sensor") or none ("off"); docs/energy.md."""
    if source not in ("observer", "sensor", "off"):
        raise InvalidInputError(f"hand guide: source must be observer, sensor or off, got {source!r}")
    if (source == "sensor") != (sensor is not None):
        raise InvalidInputError("hand guide: a sensor function is given with source 'sensor' only, and needed there")
    guide = HandGuide(inner, sensor, delay_steps=delay_steps)
    backend = ObservedBackend(guide, observer_gain, delay_steps=delay_steps)
    if source == "observer":
        guide.torques = lambda: backend.observer.r
    if source == "sensor":
        backend.known = lambda q, t: guide.estimate.torque(q, guide.force(q, t + guide.lead))
    return backend, guide


@dataclass
class GuideScenario(SpiralScenario):
    """A :class:`SpiralScenario` whose tip follows an :class:`Admittance` from its start (mode, M [kg],
    D [N s/m], K [N/m]) instead of the spiral."""

    mode: str = "3d"
    mass: float = 1.0
    damping: float = 25.0
    stiffness: float = 100.0

    def reference(self, robot: RobotModel) -> Admittance:  # type: ignore[override]
        _, p_t, _ = self.initial_points(robot)
        return Admittance(p_t, self.trocar_center(robot), self.mass, self.damping, self.stiffness, self.mode)
