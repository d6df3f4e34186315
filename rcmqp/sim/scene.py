"""MuJoCo scene generated from the robot's edited URDF: arm + tool, torque motors, trocar body."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.model.description import TOOL_LINK, TOOL_REF_FRAME, TOOL_TIP_FRAME
from rcmqp.model.robot import RobotModel

TROCAR_BODY = "trocar"
MUJOCO_COMPILER = '<mujoco><compiler fusestatic="false" discardvisual="true" inertiafromgeom="false"/></mujoco>'


@dataclass(frozen=True)
class JointRealism:
    """Joint effects the simulated robot has and the controller model does not.

    viscous [N m s/rad], coulomb [N m] (MuJoCo frictionloss), armature [kg m^2] (rotor inertia);
    scalars or per-joint arrays. All zero: the simulated arm equals the controller's model.
    """

    viscous: float | np.ndarray = 0.0
    coulomb: float | np.ndarray = 0.0
    armature: float | np.ndarray = 0.0


def _per_joint(value: float | np.ndarray, n: int, name: str) -> np.ndarray:
    arr = np.full(n, float(value)) if np.ndim(value) == 0 else np.asarray(value, dtype=float)
    if arr.shape != (n,) or np.any(arr < 0) or not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"JointRealism.{name} must be non-negative, scalar or shape ({n},)")
    return arr


def build_scene(robot: RobotModel, dt: float = 1e-3, realism: JointRealism | None = None) -> mujoco.MjModel:
    """Compile a MuJoCo model with the same kinematics and inertias as ``robot.model``.

    Torque motors (gear 1, no control clipping: the controller enforces its limits), gravity
    compensation by the simulated arm itself (as the FR3 does: commands exclude gravity), sites
    ``tool_ref``/``tool_tip`` on the tool body, and a mocap body ``trocar`` that can move.
    """
    if not dt > 0:
        raise InvalidInputError(f"simulation timestep must be positive [s], got {dt}")
    realism = realism or JointRealism()
    start = robot.urdf.index(">", robot.urdf.index("<robot")) + 1
    spec = mujoco.MjSpec.from_string(robot.urdf[:start] + MUJOCO_COMPILER + robot.urdf[start:])
    spec.option.timestep = dt
    n = robot.n
    viscous = _per_joint(realism.viscous, n, "viscous")
    coulomb = _per_joint(realism.coulomb, n, "coulomb")
    armature = _per_joint(realism.armature, n, "armature")
    for i, name in enumerate(robot.joint_names):
        joint = spec.joint(name)
        joint.damping = [viscous[i], 0.0, 0.0]
        joint.frictionloss = float(coulomb[i])
        joint.armature = float(armature[i])
        actuator = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        actuator.set_to_motor()
        actuator.ctrllimited = False
        actuator.forcelimited = False
    for body in spec.bodies:
        if body.name != "world":
            body.gravcomp = 1.0
    tool = spec.body(TOOL_LINK)
    length = robot.tool.length
    tool.add_site(name=TOOL_REF_FRAME, pos=[0, 0, 0])
    tool.add_site(name=TOOL_TIP_FRAME, pos=[0, 0, length])
    tool.add_geom(
        type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, 0, length], size=[robot.tool.radius, 0, 0],
        contype=0, conaffinity=0, rgba=[0.7, 0.7, 0.75, 1],
    )
    trocar = spec.worldbody.add_body(name=TROCAR_BODY, mocap=True)
    trocar.add_geom(
        type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.006, 0, 0], contype=0, conaffinity=0, rgba=[0, 0.3, 1, 0.5]
    )
    return spec.compile()
