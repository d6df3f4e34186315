"""MuJoCo scene from the robot's URDF: arm + tool, torque motors, trocar body, and visual-only drawn geometry."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
import pinocchio as pin

from rcmqp.exceptions import InvalidInputError
from rcmqp.model.description import TOOL_LINK, TOOL_REF_FRAME, TOOL_TIP_FRAME
from rcmqp.model.robot import RobotModel
from rcmqp.sim.meshes import mesh_parts

TROCAR_BODY = "trocar"
REFERENCE_PATH = "reference_path"
MUJOCO_COMPILER = '<mujoco><compiler fusestatic="false" discardvisual="false" inertiafromgeom="false"/></mujoco>'
VISUAL_GROUP = 2
"""Geom group of everything drawn (MuJoCo's viewer shows groups 0–2 by default)."""
FLOOR_HEIGHT = -0.4
"""The arm stands on a pedestal; the floor [m] lies below the tool's working space."""
CAMERAS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "overview": ((1.45, -1.15, 0.95), (0.2, 0.0, 0.25)),
    "side": ((0.3, -1.5, 0.35), (0.3, 0.0, 0.25)),
    "closeup": ((0.62, -0.5, 0.36), (0.3, 0.0, 0.13)),
}
"""Named cameras: position and look-at point [m] in the world frame."""

SHAFT_RGBA = (0.72, 0.72, 0.76, 1.0)
TIP_RGBA = (0.9, 0.1, 0.1, 1.0)
TROCAR_RGBA = (0.1, 0.35, 0.95, 0.6)
TISSUE_RGBA = (0.93, 0.55, 0.55, 0.35)
PATH_RGBA = (0.1, 0.75, 0.2, 1.0)


@dataclass(frozen=True)
class JointRealism:
    """Joint effects the controller's model lacks: viscous [N m s/rad], coulomb [N m] (frictionloss), armature
    [kg m^2] (rotor inertia); scalars or per-joint arrays, all zero by default."""

    viscous: float | np.ndarray = 0.0
    coulomb: float | np.ndarray = 0.0
    armature: float | np.ndarray = 0.0

    def per_joint(self, n: int) -> list[np.ndarray]:
        """viscous, coulomb and armature as arrays of shape (n,)."""
        arrays = []
        for name in ("viscous", "coulomb", "armature"):
            value = getattr(self, name)
            arr = np.full(n, float(value)) if np.ndim(value) == 0 else np.asarray(value, dtype=float)
            if arr.shape != (n,) or np.any(arr < 0) or not np.all(np.isfinite(arr)):
                raise InvalidInputError(f"JointRealism.{name} must be non-negative, scalar or shape ({n},)")
            arrays.append(arr)
        return arrays


def _add_drawn(parent: mujoco.MjsBody, rgba: Sequence[float], **geom) -> None:
    """A visual-only geom (no contact, no mass) on ``parent``."""
    parent.add_geom(contype=0, conaffinity=0, mass=0.0, density=0.0, group=VISUAL_GROUP, rgba=list(rgba), **geom)


def arm_spec(robot: RobotModel, realism: JointRealism | None = None, visuals: bool = True) -> mujoco.MjSpec:
    """One arm's MuJoCo spec: joints with ``realism``, unclipped torque motors named like the joints, its own gravity
    compensation (commands exclude gravity), sites ``tool_ref``/``tool_tip``; ``visuals``: meshes, shaft, tip marker."""
    if robot.mjcf:
        spec = mujoco.MjSpec.from_string(robot.mjcf)
    else:
        start = robot.urdf.index(">", robot.urdf.index("<robot")) + 1
        spec = mujoco.MjSpec.from_string(robot.urdf[:start] + MUJOCO_COMPILER + robot.urdf[start:])
    viscous, coulomb, armature = (realism or JointRealism()).per_joint(robot.n)
    for i, name in enumerate(robot.joint_names):
        joint = spec.joint(name)
        joint.damping = [viscous[i], 0.0, 0.0]
        joint.frictionloss = float(coulomb[i])
        joint.armature = float(armature[i])
        spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT, ctrllimited=False,
                          forcelimited=False).set_to_motor()
    for body in spec.bodies:
        if body.name != "world":
            body.gravcomp = 1.0
    tool = spec.body(TOOL_LINK)
    length = robot.tool.length
    tool.add_site(name=TOOL_REF_FRAME, pos=[0, 0, 0], size=[0.002, 0, 0], group=VISUAL_GROUP)
    tool.add_site(name=TOOL_TIP_FRAME, pos=[0, 0, length], size=[0.003, 0, 0], rgba=list(TIP_RGBA),
                  group=VISUAL_GROUP)
    if visuals:
        _add_drawn(tool, SHAFT_RGBA, type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, 0, length],
                   size=[robot.tool.radius, 0, 0])
        for k, visual in enumerate(robot.visuals):  # the link meshes (converted to OBJ/STL where needed)
            body = spec.body(visual.link)
            quat = pin.Quaternion(pin.rpy.rpyToMatrix(np.array(visual.rpy)))
            for j, part in enumerate(mesh_parts(visual.mesh)):
                mesh = spec.add_mesh(name=f"visual{k}_{j}", file=str(part.path), scale=list(visual.scale))
                mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
                _add_drawn(body, visual.rgba or part.rgba or (0.85, 0.85, 0.85, 1.0),
                           type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh.name, pos=list(visual.xyz),
                           quat=[quat.w, quat.x, quat.y, quat.z])
    return spec


def add_environment(spec: mujoco.MjSpec, pedestals: Sequence[Sequence[float]] = ((0.0, 0.0),)) -> None:
    """Floor, pedestals under the arm bases at ``pedestals`` (x, y [m]), lights, the named
    :data:`CAMERAS` and the free camera's default view."""
    spec.stat.center = [0.3, 0.0, 0.15]  # the free camera (viewer) looks at the trocar area
    spec.stat.extent = 0.8
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]
    spec.visual.global_.offwidth = 1920
    spec.visual.global_.offheight = 1080
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                     rgb1=[0.55, 0.65, 0.78], rgb2=[0.08, 0.1, 0.14], width=256, height=256)
    spec.add_texture(name="floor_checker", type=mujoco.mjtTexture.mjTEXTURE_2D,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, rgb1=[0.82, 0.84, 0.86], rgb2=[0.7, 0.72, 0.75],
                     width=512, height=512)
    spec.add_material(name="floor", textures=["", "floor_checker"], texrepeat=[8, 8], reflectance=0.05)
    world = spec.worldbody
    _add_drawn(world, (1, 1, 1, 1), name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.05],
               pos=[0, 0, FLOOR_HEIGHT], material="floor")
    for i, (x, y) in enumerate(pedestals):
        _add_drawn(world, (0.3, 0.32, 0.35, 1), name=f"pedestal{i}", type=mujoco.mjtGeom.mjGEOM_BOX,
                   size=[0.12, 0.12, -FLOOR_HEIGHT / 2], pos=[x - 0.03, y, FLOOR_HEIGHT / 2])
    world.add_light(name="key", pos=[0.8, -0.8, 2.0], dir=[-0.3, 0.3, -1.0], diffuse=[0.6, 0.6, 0.6],
                    castshadow=True)
    for name, (eye, target) in CAMERAS.items():  # looking at the target, world z up
        back = (np.array(eye) - target) / np.linalg.norm(np.array(eye) - target)  # a camera looks along its -z axis
        right = np.cross([0.0, 0.0, 1.0], back)
        right /= np.linalg.norm(right)
        q = pin.Quaternion(np.column_stack([right, np.cross(back, right), back]))
        world.add_camera(name=name, pos=list(eye), quat=[q.w, q.x, q.y, q.z], fovy=45)


def add_trocar(spec: mujoco.MjSpec, name: str = TROCAR_BODY, visuals: bool = True) -> None:
    """A mocap body ``name`` the simulation moves along the trocar trajectory; with ``visuals`` a
    cannula along world z and a patch of tissue (abdominal wall) around it, both moving with it."""
    trocar = spec.worldbody.add_body(name=name, mocap=True)
    if visuals:
        _add_drawn(trocar, TROCAR_RGBA, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.008, 0.025, 0])  # cannula
        _add_drawn(trocar, TISSUE_RGBA, type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.09, 0.09, 0.006])


def add_reference_path(spec: mujoco.MjSpec, points: np.ndarray, name: str = REFERENCE_PATH) -> None:
    """The tip reference path as a polyline of thin capsules through ``points`` [m] (shape (N, 3))."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2 or not np.all(np.isfinite(points)):
        raise InvalidInputError(f"reference path points must be finite with shape (N >= 2, 3), got {points.shape}")
    for k, (a, b) in enumerate(itertools.pairwise(points)):
        if np.linalg.norm(b - a) < 1e-9:
            continue
        _add_drawn(spec.worldbody, PATH_RGBA, name=f"{name}{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                   fromto=[*a, *b], size=[0.0008, 0, 0])


def set_options(spec: mujoco.MjSpec, dt: float) -> None:
    """Timestep ``dt`` [s], and contacts off (every geom is visual only: no collision pass costs step time)."""
    if not dt > 0:
        raise InvalidInputError(f"simulation timestep must be positive [s], got {dt}")
    spec.option.timestep = dt
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT


def world_spec(dt: float = 1e-3) -> mujoco.MjSpec:
    """An empty scene with :func:`build_scene`'s compiler settings and options, to attach arms to."""
    spec = mujoco.MjSpec()
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    set_options(spec, dt)
    return spec


ABDOMEN_RGBA = (0.95, 0.75, 0.65, 0.25)


@dataclass(frozen=True)
class Abdomen:
    """An abdomen drawn under the trocars: an ellipsoid with ``center`` [m] and semi-axes ``radii`` [m]."""

    center: tuple[float, float, float]
    radii: tuple[float, float, float]


def scene_arms(robot: RobotModel) -> list[tuple[str, RobotModel, pin.SE3]]:
    """(name prefix, the arm alone, base placement) of each arm: one unprefixed arm at the world
    origin for a plain RobotModel, ``<arm>/`` prefixes and the arms' bases for a platform."""
    from rcmqp.model.platform import SEPARATOR, Platform

    if isinstance(robot, Platform):
        return [(arm.name + SEPARATOR, arm.robot, arm.base) for arm in robot.arms]
    return [("", robot, pin.SE3.Identity())]


def build_scene(
    robot: RobotModel, dt: float = 1e-3, realism: JointRealism | None = None, *, visuals: bool = True,
    reference: np.ndarray | Sequence[np.ndarray] | None = None, abdomen: Abdomen | None = None,
) -> mujoco.MjModel:
    """Compile a MuJoCo model with the same kinematics and inertias as ``robot.model`` (every arm, a mocap
    trocar per tool; with ``visuals`` also the pedestal, reference paths and abdomen)."""
    arms = scene_arms(robot)
    if len(arms) == 1 and not arms[0][0]:  # one arm at the origin: its own spec is the scene
        spec = arm_spec(robot, realism, visuals)
    else:
        spec = world_spec(dt)
        spec.compiler.fusestatic = False
        start, per_joint = 0, None if realism is None else realism.per_joint(robot.n)
        for prefix, arm, base in arms:
            part = None if per_joint is None else JointRealism(*(v[start:start + arm.n] for v in per_joint))
            child = arm_spec(arm, part, visuals)
            start += arm.n
            quat = pin.Quaternion(base.rotation)
            frame = spec.worldbody.add_frame(pos=base.translation.tolist(), quat=[quat.w, quat.x, quat.y, quat.z])
            spec.attach(child, prefix=prefix, frame=frame)
    set_options(spec, dt)
    if visuals:
        add_environment(spec, [tuple(base.translation[:2]) for _, _, base in arms])
        paths = [] if reference is None else [reference] if np.ndim(reference) == 2 else list(reference)
        for i, points in enumerate(paths):
            add_reference_path(spec, points, REFERENCE_PATH if i == 0 else f"{REFERENCE_PATH}{i}_")
        if abdomen is not None:
            _add_drawn(spec.worldbody, ABDOMEN_RGBA, name="abdomen", type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
                       size=list(abdomen.radii), pos=list(abdomen.center))
    for prefix, _, _ in arms:
        add_trocar(spec, prefix + TROCAR_BODY, visuals)
    return spec.compile()
