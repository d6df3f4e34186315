"""Before a run: the torque and torque rate the references demand at the start pose, against the limits."""

from __future__ import annotations

import sys
from collections.abc import Callable

import numpy as np
import pinocchio as pin

from rcmqp.limits.joint_limits import JointLimits
from rcmqp.model.robot import RobotModel
from rcmqp.runtime.safety import SafetyLayer

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
CHUNK = 10_000
"""Steps evaluated at once (bounded memory on runs of any length)."""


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


def feed_forward(robot: RobotModel, q0: np.ndarray, arms) -> tuple[Callable[[np.ndarray], np.ndarray], np.ndarray]:
    """(τ − g [N m] at an array of times [s], g at ``q0``) that ``arms``, (ref frame, tip frame, trocar, tip reference)
    each, demand (the lateral RCM and tip rows' dynamically consistent inverse at ``q0``, RNEA; docs/experiments.md)."""
    model, data = robot.model, robot.model.createData()
    q0 = np.asarray(q0, dtype=float)
    pin.computeJointJacobians(model, data, q0)
    pin.framesForwardKinematics(model, data, q0)
    rows, points = [], []
    for ref_name, tip_name, trocar, reference in arms:
        ref, tip = robot.frame_id(ref_name), robot.frame_id(tip_name)
        pose = data.oMf[ref]
        lateral = pose.rotation[:, :2].T
        c = _sample(trocar, np.zeros(1))[0, :3] - pose.translation  # the trocar from the ref frame [m]
        J = pin.getFrameJacobian(model, data, ref, _LWA)
        rows += [lateral @ (J[:3] - pin.skew(c) @ J[3:]), pin.getFrameJacobian(model, data, tip, _LWA)[:3]]
        points.append((ref, tip, lateral, c, trocar, reference))
    J = np.vstack(rows)
    M = pin.crba(model, data, q0)
    M = np.triu(M) + np.triu(M, 1).T
    MinvJt = np.linalg.solve(M, J.T)
    P = MinvJt @ np.linalg.inv(J @ MinvJt)  # the dynamically consistent inverse M⁻¹Jᵀ(JM⁻¹Jᵀ)⁻¹
    k = P.shape[1]
    g = pin.computeGeneralizedGravity(model, data, q0)

    def quadratic(x: np.ndarray) -> np.ndarray:
        """τ − g at q̇ = P x, ẍ = 0 [N m]: quadratic in the task velocity x."""
        dq = P @ x
        pin.forwardKinematics(model, data, q0, dq, np.zeros(model.nv))
        pin.updateFramePlacements(model, data)
        drift = []
        for ref, tip, lateral, c, _, _ in points:
            a, w = (pin.getFrameClassicalAcceleration(model, data, ref, _LWA),
                    pin.getFrameVelocity(model, data, ref, _LWA).angular)
            drift += [lateral @ (a.linear + np.cross(a.angular, c) + np.cross(w, np.cross(w, c))),
                      pin.getFrameClassicalAcceleration(model, data, tip, _LWA).linear]
        return pin.rnea(model, data, q0, dq, -P @ np.concatenate(drift)) - g

    e = np.eye(k)  # the symmetric form by polarization: H_ab = (f(e_a + e_b) − f(e_a − e_b)) / 4
    H = np.array([[(quadratic(e[a] + e[b]) - quadratic(e[a] - e[b])) / 4 for b in range(k)] for a in range(k)])
    H, A = H.reshape(k * k, -1), (M @ P).T

    def torque(t: np.ndarray) -> np.ndarray:
        velocity, acceleration = [], []
        for _, _, lateral, _, trocar, reference in points:  # per arm 2 lateral RCM rows and 3 tip rows
            moving, path = _sample(trocar, t), _sample(reference, t)
            velocity += [moving[:, 3:6] @ lateral.T, path[:, 3:6]]
            acceleration += [moving[:, 6:] @ lateral.T, path[:, 6:]]
        v = np.hstack(velocity)
        return np.hstack(acceleration) @ A + (v[:, :, None] * v[:, None, :]).reshape(len(t), -1) @ H

    return torque, g


def reference_demand(robot: RobotModel, q0: np.ndarray, arms, duration: float, dt: float, keeps_limits: bool,
                     limits: JointLimits | None = None, name: str = "") -> dict:
    """:func:`feed_forward` on the control steps of ``duration`` [s] against ``limits`` (default the robot's): the steps
    the safety layer would change, the largest torque and rate over their limits, and a warning (None if none binds,
    else also on stderr, naming the run ``name``) for a controller that ``keeps_limits`` or not."""
    limits, steps = limits or robot.limits, round(duration / dt)
    torque, g = feed_forward(robot, q0, arms)
    safety = SafetyLayer.from_limits(limits, ramp_time=0.0, monitor=None)
    full = rate = 0.0
    last, filtering = np.zeros(len(g)), False  # the previous command; the filter changes none until one is over
    for start in range(0, steps, CHUNK):
        tau = torque(np.arange(start, min(start + CHUNK, steps)) * dt)
        full = max(full, float((np.abs(tau + g) / limits.tau_max).max()))
        rate = max(rate, float((np.abs(np.diff(tau, axis=0, prepend=last[None])) / (limits.tau_rate_max * dt)).max()))
        if not filtering and (full > 1 or rate > 1):
            filtering, safety.previous = True, last
        for k, command in enumerate(tau if filtering else (), start):
            safety.filter(command, k, dt, g)
        last = tau[-1]
    warning = None
    if safety.changed_steps:
        then = ("the QP will hold them and the tip lag" if keeps_limits else
                "the command will be clipped or rate-limited (try --backend qp or a longer --duration)")
        warning = (f"at the start pose the reference demands up to {full:.2f}× the torque limit (over it on "
                   f"{safety.clipped_steps} of {steps} steps) and {rate:.2f}× the torque-rate limit (on "
                   f"{safety.rate_limited_steps}): {then}")
        print(f"rcmqp: warning{f' ({name})' if name else ''}: {warning}", file=sys.stderr, flush=True)
    return {"steps": steps, "clipped_steps": safety.clipped_steps, "rate_limited_steps": safety.rate_limited_steps,
            "torque_to_limit_max": round(full, 4), "rate_to_limit_max": round(rate, 4), "warning": warning}


def spiral_demand(scenario, keeps_limits: bool, limits: JointLimits | None = None, name: str = "") -> dict | None:
    """:func:`reference_demand` of a :class:`~rcmqp.app.scenarios.SpiralScenario`'s trocar and tip reference (None
    for a reference the run itself drives, such as an admittance: it has no demand known before the run)."""
    robot = scenario.robot()
    trocar, reference = scenario.trocar(robot), scenario.reference(robot)
    if not (hasattr(trocar, "expression") and hasattr(reference, "expression")):
        return None
    arms = [(robot.ref_frame, robot.tip_frame, trocar, reference)]
    return reference_demand(robot, scenario.q0, arms, scenario.duration, scenario.dt, keeps_limits, limits, name)
