"""Controllers by name (the paper's P, Z and U–K) on a chosen backend, for the CLI and scripts."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from rcmqp.exceptions import InvalidInputError
from rcmqp.model.robot import RobotModel
from rcmqp.solvers.base import Backend
from rcmqp.solvers.closed_form import ClosedForm
from rcmqp.solvers.wrappers import Clipped

CONTROLLERS = ("P", "Z", "UK", "UK-original")
"""P: the proposed projected law; Z: projection-Jacobian baseline; UK: Udwadia–Kalaba in the
paper's constraint-consistent form; UK-original: U–K adding τ_nic as is (Minelli & Secchi)."""


def make_controller_backend(
    controller: str = "P",
    backend: str = "closed-form",
    solver: str | None = None,
    robot: RobotModel | None = None,
    torque_limit_scale: float | None = None,
) -> tuple[Backend, str]:
    """The backend for ``controller`` and the RCM residual it needs ("2d" or "3d").

    backend "closed-form" (P, Z, UK), "compiled" (P only: the same law in one compiled casadi
    Function) or "qp" (P only, with ``solver``). With a
    ``torque_limit_scale`` the closed forms are clipped to the scaled torque bounds, while QPs
    respect them as constraints.
    """
    if controller not in CONTROLLERS:
        raise InvalidInputError(f"unknown controller {controller!r}; available: {', '.join(CONTROLLERS)}")
    if backend not in ("closed-form", "compiled", "qp"):
        raise InvalidInputError(f"unknown backend {backend!r}; available: closed-form, compiled, qp")
    if backend == "qp":
        if controller != "P":
            raise InvalidInputError(f"controller {controller} has no QP form; use --backend closed-form")
        from rcmqp.solvers.registry import make_backend

        qp = make_backend("qp", solver=solver or "proxsuite", robot=robot, torque_limit_scale=torque_limit_scale)
        return qp, "2d"
    if solver is not None:
        raise InvalidInputError("--solver applies to --backend qp only")
    if backend == "compiled" and controller != "P":
        raise InvalidInputError(f"controller {controller} has no compiled form; use --backend closed-form")
    if controller == "P":
        if backend == "compiled":
            from rcmqp.solvers.compiled.closed_form import CompiledClosedForm

            chosen: Backend = CompiledClosedForm()
        else:
            chosen = ClosedForm()
        residual = "2d"
    elif controller == "Z":
        from rcmqp.solvers.baselines.z_approach import ZApproach

        chosen, residual = ZApproach(), "2d"
    else:
        from rcmqp.solvers.baselines.udwadia_kalaba import UdwadiaKalaba

        chosen, residual = UdwadiaKalaba(original=controller == "UK-original"), "3d"
    if torque_limit_scale is not None:
        if robot is None:
            raise InvalidInputError("torque_limit_scale needs the robot model")
        chosen = Clipped(chosen, robot.limits.scaled_torque(torque_limit_scale).tau_max)
    return chosen, residual


def check_holds_gravity(robot: RobotModel, tau_max: np.ndarray, q0: np.ndarray, what: str = "torque limits") -> None:
    """Raise unless ±``tau_max`` [N m] can hold the arm against gravity at ``q0`` [rad] on every
    joint (with torque limits below g(q0) the arm sinks from the first step); the message names
    the joints and the numbers."""
    g = pin.computeGeneralizedGravity(robot.model, robot.model.createData(), robot.check_configuration(q0, "q0"))
    short = np.flatnonzero(np.abs(g) > tau_max)
    if short.size:
        joints = "; ".join(f"joint {i + 1} needs {abs(g[i]):.2f} N m, limit {tau_max[i]:.2f} N m" for i in short)
        raise InvalidInputError(f"{what} cannot hold the arm against gravity at q0: {joints}")
