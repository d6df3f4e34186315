"""The backend a command chose (:class:`BackendChoice`) and the check that a torque box holds the arm up; free of
the simulation (the robot command uses them on the core install)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.joint_limits import JointLimits
from rcmqp.model.robot import RobotModel
from rcmqp.solvers.base import Backend
from rcmqp.solvers.qp.budget import Budget
from rcmqp.solvers.registry import entry, make_backend


def check_holds_gravity(robot: RobotModel, tau_max: np.ndarray, q0: np.ndarray, what: str = "torque limits") -> None:
    """Raise unless ±``tau_max`` [N m] holds the arm against gravity at ``q0`` [rad], naming the short joints."""
    g = pin.computeGeneralizedGravity(robot.model, robot.model.createData(), robot.check_configuration(q0, "q0"))
    short = np.flatnonzero(np.abs(g) > tau_max)
    if short.size:
        joints = "; ".join(f"joint {i + 1} needs {abs(g[i]):.2f} N m, limit {tau_max[i]:.2f} N m" for i in short)
        raise InvalidInputError(f"{what} cannot hold the arm against gravity at q0: {joints}")


@dataclass(frozen=True)
class BackendChoice:
    """A backend by table spelling (:func:`~rcmqp.solvers.registry.backend_name`) and the torque
    limit scale, applied here once: the backend, the metrics and the gravity check share its limits."""

    name: str = "closed-form"
    solver: str | None = None
    torque_limit_scale: float | None = None
    budget: Budget | None = None
    """How a QP's stages are bounded (None: the work cap)."""

    @property
    def residual(self) -> str:
        """The RCM residual ("2d" or "3d") the backend's law needs."""
        return entry(self.name, self.solver).residual

    def limits(self, robot: RobotModel) -> JointLimits | None:
        """``robot``'s limits with the scaled torque box (None without a scale)."""
        return None if self.torque_limit_scale is None else robot.limits.scaled_torque(self.torque_limit_scale)

    def build(self, robot: RobotModel) -> Backend:
        """The backend for ``robot``, a QP's stages bounded by ``budget`` where one is set."""
        options = {"budget": self.budget} if self.budget is not None and entry(self.name, self.solver).qp else {}
        return make_backend(self.name, self.solver, robot=robot, limits=self.limits(robot), **options)
