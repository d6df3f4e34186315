"""Before a run: the torque and torque rate the references demand at the start pose, against the limits."""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from rcmqp.limits.joint_limits import JointLimits
from rcmqp.model.robot import RobotModel
from rcmqp.runtime.safety import SafetyLayer

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class _ArrayOps:
    """The scalar functions of a trajectory's ``expression`` on arrays of times."""

    sin, cos = staticmethod(np.sin), staticmethod(np.cos)

    @staticmethod
    def piecewise(cases, otherwise):
        conditions = [np.asarray(c) for c, _ in cases]
        shape = np.broadcast_shapes(*(c.shape for c in conditions))
        return tuple(np.select(conditions, [np.broadcast_to(v[i], shape) for _, v in cases],
                               np.broadcast_to(otherwise[i], shape)) for i in range(len(otherwise)))


def _sample(trajectory, t: np.ndarray) -> np.ndarray:
    """p, ṗ, p̈ of ``trajectory`` at the times ``t`` [s], shape (len(t), 9)."""
    return np.column_stack([np.broadcast_to(x, t.shape) for x in trajectory.expression(_ArrayOps, t)])


@dataclass(frozen=True)
class Demand:
    """The feed-forward command [N m, without gravity] along the references at the start pose: of its ``steps``, those
    the safety layer would clip into ±tau_max (``clipped``) or rate-limit to tau_rate_max·dt (``rate_limited``)."""

    steps: int
    clipped: int
    rate_limited: int
    torque_ratio: float
    """Largest |τ + g| / tau_max over joints and steps (> 1: clipped)."""
    rate_ratio: float
    """Largest |Δτ| / (tau_rate_max·dt) over joints and steps (> 1: rate-limited)."""

    def describe(self, keeps_limits: bool) -> dict:
        """JSON-ready figures and the :meth:`warning` for a controller that keeps the limits or not."""
        return {"steps": self.steps, "clipped_steps": self.clipped, "rate_limited_steps": self.rate_limited,
                "torque_to_limit_max": round(self.torque_ratio, 4), "rate_to_limit_max": round(self.rate_ratio, 4),
                "warning": self.warning(keeps_limits)}

    def warning(self, keeps_limits: bool) -> str | None:
        """A one-line warning when the limits bind (None when they do not)."""
        if not (self.clipped or self.rate_limited):
            return None
        then = ("the QP will hold them and the tip lag" if keeps_limits else
                "the closed form's command will be clipped or rate-limited (try --backend qp or a longer --duration)")
        return (f"at the start pose the reference demands up to {self.torque_ratio:.2f}× the torque limit (over it on "
                f"{self.clipped} of {self.steps} steps) and {self.rate_ratio:.2f}× the torque-rate limit (on "
                f"{self.rate_limited}): {then}")


def feed_forward(robot: RobotModel, q0: np.ndarray, arms, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(τ − g per time of ``t`` [N m], g at ``q0``) that ``arms``, (ref frame, tip frame, trocar, tip reference) each,
    demand: ``q̈ = J⁺(ẍ − J̇q̇)``, ``q̇ = J⁺ẋ`` with J the lateral RCM and tip rows at ``q0``, τ by RNEA."""
    model, data = robot.model, robot.model.createData()
    q0 = np.asarray(q0, dtype=float)
    pin.computeJointJacobians(model, data, q0)
    pin.framesForwardKinematics(model, data, q0)
    rows, targets, points = [], [], []
    for ref_name, tip_name, trocar, reference in arms:
        ref, tip = robot.frame_id(ref_name), robot.frame_id(tip_name)
        pose = data.oMf[ref]
        lateral = pose.rotation[:, :2].T
        c = _sample(trocar, t[:1])[0, :3] - pose.translation  # the trocar from the ref frame [m]
        J = pin.getFrameJacobian(model, data, ref, _LWA)
        rows += [lateral @ (J[:3] - pin.skew(c) @ J[3:]), pin.getFrameJacobian(model, data, tip, _LWA)[:3]]
        moving, path = _sample(trocar, t), _sample(reference, t)
        targets.append(np.hstack([moving[:, 3:6] @ lateral.T, path[:, 3:6], moving[:, 6:] @ lateral.T, path[:, 6:]]))
        points.append((ref, tip, lateral, c))
    J = np.vstack(rows)
    M = pin.crba(model, data, q0)
    M = np.triu(M) + np.triu(M, 1).T
    MinvJt = np.linalg.solve(M, J.T)
    P = MinvJt @ np.linalg.inv(J @ MinvJt)  # the dynamically consistent inverse M⁻¹Jᵀ(JM⁻¹Jᵀ)⁻¹
    k = P.shape[1]
    velocity = np.hstack([x[:, :5] for x in targets])  # per arm 2 lateral + 3 tip rows
    acceleration = np.hstack([x[:, 5:] for x in targets])
    g = pin.computeGeneralizedGravity(model, data, q0)

    def quadratic(x: np.ndarray) -> np.ndarray:
        """τ − g at q̇ = P x, ẍ = 0 [N m]: quadratic in the task velocity x."""
        dq = P @ x
        pin.forwardKinematics(model, data, q0, dq, np.zeros(model.nv))
        pin.updateFramePlacements(model, data)
        drift = []
        for ref, tip, lateral, c in points:
            a, w = (pin.getFrameClassicalAcceleration(model, data, ref, _LWA),
                    pin.getFrameVelocity(model, data, ref, _LWA).angular)
            drift += [lateral @ (a.linear + np.cross(a.angular, c) + np.cross(w, np.cross(w, c))),
                      pin.getFrameClassicalAcceleration(model, data, tip, _LWA).linear]
        return pin.rnea(model, data, q0, dq, -P @ np.concatenate(drift)) - g

    e = np.eye(k)
    diagonal = [quadratic(x) for x in e]
    H = np.zeros((k, k, model.nv))
    for a, b in zip(*np.triu_indices(k, 1), strict=True):  # the symmetric form's off-diagonal halves
        H[a, b] = H[b, a] = (quadratic(e[a] + e[b]) - diagonal[a] - diagonal[b]) / 2
    H[range(k), range(k)] = diagonal
    pairs = (velocity[:, :, None] * velocity[:, None, :]).reshape(len(t), k * k)
    return acceleration @ (M @ P).T + pairs @ H.reshape(k * k, -1), g


def reference_demand(robot: RobotModel, q0: np.ndarray, arms, duration: float, dt: float,
                     limits: JointLimits | None = None) -> Demand:
    """The :class:`Demand` of :func:`feed_forward` on the control steps of ``duration`` [s] against ``limits``
    (default the robot's); when a step is over them, the safety layer filters the command to count its changes."""
    limits = limits or robot.limits
    t = np.arange(round(duration / dt)) * dt
    tau, g = feed_forward(robot, q0, arms, t)
    full = float((np.abs(tau + g) / limits.tau_max).max())
    rate = float((np.abs(np.diff(tau, axis=0, prepend=0.0)) / (limits.tau_rate_max * dt)).max())
    safety = SafetyLayer.from_limits(limits, ramp_time=0.0, monitor=None)
    if full > 1 or rate > 1:
        for k, command in enumerate(tau):
            safety.filter(command, k, dt, g)
    return Demand(len(t), safety.clipped_steps, safety.rate_limited_steps, full, rate)


def spiral_demand(scenario, keeps_limits: bool, limits: JointLimits | None = None, name: str = "") -> dict:
    """:meth:`Demand.describe` of a :class:`~rcmqp.app.scenarios.SpiralScenario`'s trocar and tip reference
    against ``limits`` (default the robot's); the warning, if any, also on stderr (naming the run ``name``)."""
    robot = scenario.robot()
    arms = [(robot.ref_frame, robot.tip_frame, scenario.trocar(robot), scenario.reference(robot))]
    return announce(reference_demand(robot, scenario.q0, arms, scenario.duration, scenario.dt, limits), keeps_limits,
                    name)


def announce(demand: Demand, keeps_limits: bool, name: str = "") -> dict:
    """:meth:`Demand.describe`, its warning (if any) printed to stderr first (naming the run ``name``)."""
    figures = demand.describe(keeps_limits)
    if figures["warning"] is not None:
        print(f"rcmqp: warning{f' ({name})' if name else ''}: {figures['warning']}", file=sys.stderr, flush=True)
    return figures
