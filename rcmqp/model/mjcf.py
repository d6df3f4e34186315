"""An MJCF arm cut at its flange and carrying the tool: one MJCF text that pinocchio (the controller's
model) and MuJoCo (the simulator) both read, with the limits the file gives."""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin

from rcmqp.exceptions import FrameNotFoundError, InvalidInputError
from rcmqp.model.description import TOOL_LINK, ToolMount, ToolSpec


@dataclass(frozen=True)
class MjcfArm:
    """The edited MJCF text, its pinocchio model (tool body included) and, per joint, the limits the
    file gives (NaN where it gives none): position [rad], effort [N m]."""

    text: str
    model: pin.Model
    q_min: np.ndarray
    q_max: np.ndarray
    tau_max: np.ndarray


def _fixed_inertials(spec: mujoco.MjSpec) -> None:
    """Every body's inertia written out as MuJoCo compiles it (from geoms where the file gives none),
    so that removing the geoms keeps the dynamics and pinocchio reads the same numbers."""
    compiled = spec.compile()
    for body in spec.bodies:
        if body.name == "world" or not body.name:
            continue
        i = compiled.body(body.name).id
        body.explicitinertial = True
        body.mass = float(compiled.body_mass[i])
        body.ipos = compiled.body_ipos[i].tolist()
        body.iquat = compiled.body_iquat[i].tolist()
        body.inertia = compiled.body_inertia[i].tolist()
        body.fullinertia = [np.nan] * 6


def _effort_limits(compiled: mujoco.MjModel, joints: list[str]) -> np.ndarray:
    """Per joint its torque bound [N m] from the joint's actuatorfrcrange or a joint actuator's
    forcerange (NaN where the file gives neither)."""
    tau = np.full(len(joints), np.nan)
    for i, name in enumerate(joints):
        j = compiled.joint(name).id
        if compiled.jnt_actfrclimited[j]:
            tau[i] = float(np.min(np.abs(compiled.jnt_actfrcrange[j])))
    for a in range(compiled.nu):
        if compiled.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT or not compiled.actuator_forcelimited[a]:
            continue
        name = compiled.joint(compiled.actuator_trnid[a, 0]).name
        if name in joints and np.isnan(tau[joints.index(name)]):
            gear = abs(float(compiled.actuator_gear[a, 0])) or 1.0
            tau[joints.index(name)] = gear * float(np.min(np.abs(compiled.actuator_forcerange[a])))
    return tau


def _strip(spec: mujoco.MjSpec) -> None:
    """Everything but bodies, joints and inertias goes (geoms, sites, actuators, sensors, assets, ...); joint springs,
    damping, friction and armature are zeroed (the controller's model has none; realism adds them)."""
    for group in (spec.actuators, spec.sensors, spec.tendons, spec.equalities, spec.pairs, spec.excludes, spec.keys,
                  spec.geoms, spec.sites, spec.cameras, spec.lights, spec.meshes, spec.materials, spec.textures,
                  spec.hfields, spec.skins, spec.flexes):
        for element in list(group):
            spec.delete(element)
    for joint in spec.joints:
        joint.damping = np.zeros_like(joint.damping)
        joint.stiffness = np.zeros_like(joint.stiffness)
        joint.armature = 0.0
        joint.frictionloss = 0.0


def mjcf_arm(path: str | Path, flange: str, tool: ToolSpec, mount: ToolMount | None = None) -> MjcfArm:
    """The arm of the MJCF file ``path`` cut past body ``flange``, with ``tool`` on it at ``mount``
    ((xyz [m], rpy [rad]) in the flange frame; default its origin, shaft along its z-axis)."""
    path = Path(path)
    if not path.is_file():
        raise InvalidInputError(f"MJCF file not found: {path}")
    try:
        spec = mujoco.MjSpec.from_file(str(path))
        compiled = spec.compile()
    except Exception as err:  # MuJoCo's parser and compiler raise plain exceptions
        raise InvalidInputError(f"{path}: MuJoCo cannot load it: {err}") from None
    bodies = [b.name for b in spec.bodies if b.name and b.name != "world"]
    if flange not in bodies:
        raise FrameNotFoundError(flange, bodies, what="flange body")
    kinds = {int(compiled.jnt_type[j]) for j in range(compiled.njnt)}
    if not kinds <= {int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)}:
        raise InvalidInputError(f"{path}: only fixed-base arms of hinge and slide joints are supported")
    flange_body = spec.body(flange)
    for child in list(flange_body.bodies):
        spec.delete(child)
    _fixed_inertials(spec)
    joints = [j.name for j in spec.joints]
    if any(not name for name in joints):
        raise InvalidInputError(f"{path}: every joint of the arm needs a name")
    kept = spec.compile()
    tau = _effort_limits(compiled, joints)
    q_min, q_max = np.full(len(joints), np.nan), np.full(len(joints), np.nan)
    for i, name in enumerate(joints):
        j = kept.joint(name).id
        if kept.jnt_limited[j]:
            q_min[i], q_max[i] = kept.jnt_range[j]
    _strip(spec)
    xyz, rpy = mount or ((0.0,) * 3, (0.0,) * 3)
    quat = pin.Quaternion(pin.rpy.rpyToMatrix(np.array(rpy, dtype=float)))
    body = flange_body.add_body(name=TOOL_LINK, pos=list(xyz), quat=[quat.w, quat.x, quat.y, quat.z])
    body.explicitinertial = True
    body.mass = float(max(tool.mass, 1e-9))
    body.ipos = [0.0, 0.0, tool.length / 2]
    body.inertia = np.diag(tool.inertia_about_com()).tolist()
    spec.compiler.degree = False
    text = spec.to_xml()
    with tempfile.TemporaryDirectory() as folder:  # pinocchio's MJCF parser reads files only
        file = Path(folder) / "arm.xml"
        file.write_text(text)
        return MjcfArm(text, pin.buildModelFromMJCF(str(file)), q_min, q_max, tau)
