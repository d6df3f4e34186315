"""The robot model: pinocchio built from a URDF with a straight tool on the flange."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pinocchio as pin

from rcmqp.exceptions import FrameNotFoundError, InvalidInputError
from rcmqp.limits.joint_limits import FR3_LIMITS, JointLimits
from rcmqp.model.description import (
    PANDA_FLANGE,
    TOOL_LINK,
    TOOL_REF_FRAME,
    TOOL_TIP_FRAME,
    LinkVisual,
    ToolMount,
    ToolSpec,
    link_visuals,
    moving_joint_names,
    panda_urdf_path,
    tool_urdf,
)

PRESETS: dict[str, JointLimits] = {"fr3": FR3_LIMITS}

PANDA_READY_Q = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
"""A comfortable start pose of the Panda/FR3 with the flange pointing down [rad]."""


@dataclass(frozen=True)
class RobotModel:
    """A fixed-base arm with a straight tool.

    Attributes: ``model`` (pinocchio), ``urdf`` (edited URDF text, the same one the simulator
    loads), ``tool``, ``limits``, ``ref_frame``/``tip_frame`` (frame names of r and t),
    ``joint_names``, ``visuals`` (meshes of the arm's links, for drawing only).
    """

    model: pin.Model
    urdf: str
    tool: ToolSpec
    limits: JointLimits
    joint_names: tuple[str, ...]
    ref_frame: str = TOOL_REF_FRAME
    tip_frame: str = TOOL_TIP_FRAME
    visuals: tuple[LinkVisual, ...] = ()

    @property
    def n(self) -> int:
        """Number of joints."""
        return self.model.nv

    @classmethod
    def from_urdf(
        cls,
        urdf_path: str | Path,
        flange: str,
        tool: ToolSpec | None = None,
        limits: JointLimits | str | None = None,
        mount: ToolMount | None = None,
    ) -> RobotModel:
        """Build from a user URDF: everything past ``flange`` is replaced by ``tool``.

        ``limits`` is a JointLimits, a preset name (``"fr3"``) or None (the URDF's own limits);
        ``mount`` the tool's placement on the flange, (xyz [m], rpy [rad]) (default: the flange
        origin, shaft along the flange z-axis).
        """
        path = Path(urdf_path)
        if not path.is_file():
            raise InvalidInputError(f"URDF file not found: {path}")
        return cls.from_urdf_text(path.read_text(), flange, tool, limits, urdf_dir=path.parent, mount=mount)

    @classmethod
    def from_urdf_text(
        cls, text: str, flange: str, tool: ToolSpec | None = None, limits: JointLimits | str | None = None,
        urdf_dir: str | Path | None = None, mount: ToolMount | None = None,
    ) -> RobotModel:
        """As :meth:`from_urdf`; ``urdf_dir`` is where relative and ``package://`` mesh paths are
        looked up (without it the arm is simulated and drawn without its meshes)."""
        tool = tool or ToolSpec()
        if isinstance(limits, str):
            if limits not in PRESETS:
                raise InvalidInputError(f"unknown limits preset {limits!r}; available: {', '.join(PRESETS)}")
            limits = PRESETS[limits]
        urdf = tool_urdf(text, flange, tool, limits, mount)
        model = pin.buildModelFromXML(urdf)
        if model.nq != model.nv:
            raise InvalidInputError("only arms with revolute/prismatic joints (nq == nv) are supported")
        if limits is None:
            limits = JointLimits(
                model.lowerPositionLimit.copy(),
                model.upperPositionLimit.copy(),
                model.velocityLimit.copy(),
                model.effortLimit.copy(),
                np.full(model.nv, 1000.0),
            )
        names = tuple(model.names[1:])
        if list(names) != moving_joint_names(urdf):
            raise InvalidInputError("the URDF joints are not a serial chain in file order")
        tool_body = model.frames[model.getFrameId(TOOL_LINK)]
        at_tip = pin.SE3(np.eye(3), np.array([0.0, 0.0, tool.length]))
        model.addFrame(pin.Frame(TOOL_REF_FRAME, tool_body.parentJoint, tool_body.placement, pin.FrameType.OP_FRAME))
        model.addFrame(
            pin.Frame(TOOL_TIP_FRAME, tool_body.parentJoint, tool_body.placement * at_tip, pin.FrameType.OP_FRAME)
        )
        kept = {frame.name for frame in model.frames if frame.type == pin.FrameType.BODY}
        visuals = link_visuals(text, kept, Path(urdf_dir) if urdf_dir is not None else None)
        return cls(model=model, urdf=urdf, tool=tool, limits=limits, joint_names=names, visuals=visuals)

    @classmethod
    def panda(cls, tool: ToolSpec | None = None, preset: str | None = "fr3") -> RobotModel:
        """Panda URDF from example-robot-data (FR3 kinematics) with ``preset`` limits applied."""
        return cls.from_urdf(panda_urdf_path(), PANDA_FLANGE, tool, preset)

    def frame_id(self, name: str) -> int:
        """Index of a frame; unknown names raise an error listing the frames that exist."""
        if not self.model.existFrame(name):
            raise FrameNotFoundError(name, [f.name for f in self.model.frames])
        return self.model.getFrameId(name)

    def check_configuration(self, q: np.ndarray, name: str = "q") -> np.ndarray:
        """Return ``q`` as a float array, raising if its shape or values are wrong."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n,):
            raise InvalidInputError(f"{name} must have shape ({self.n},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise InvalidInputError(f"{name} contains NaN or inf")
        return q

    def with_scaled_masses(self, link_scale: float = 1.0, tool_scale: float = 1.0) -> RobotModel:
        """A copy whose link inertias are scaled by ``link_scale`` and tool inertia by ``tool_scale``.

        Used to give a controller a mismatched model of the simulated robot.
        """
        if link_scale <= 0 or tool_scale <= 0:
            raise InvalidInputError("mass scales must be positive")
        scaled = replace(self.tool, mass=self.tool.mass * tool_scale)
        model = self.model.copy()
        tool_inertia = _tool_inertia_in_joint(self)
        last = model.frames[model.getFrameId(TOOL_LINK)].parentJoint
        for j in range(1, model.njoints):
            inertia = model.inertias[j]
            if j == last:
                arm = inertia - tool_inertia
                inertia = pin.Inertia(arm.mass * link_scale, arm.lever, arm.inertia * link_scale)
                model.inertias[j] = inertia + _scaled_inertia(tool_inertia, tool_scale)
            else:
                model.inertias[j] = _scaled_inertia(inertia, link_scale)
        return replace(self, model=model, tool=scaled)


def _scaled_inertia(inertia: pin.Inertia, scale: float) -> pin.Inertia:
    return pin.Inertia(inertia.mass * scale, inertia.lever, inertia.inertia * scale)


def _tool_inertia_in_joint(robot: RobotModel) -> pin.Inertia:
    tool = robot.tool
    body = robot.model.frames[robot.model.getFrameId(TOOL_LINK)]
    local = pin.Inertia(max(tool.mass, 1e-9), np.array([0.0, 0.0, tool.length / 2]), tool.inertia_about_com())
    return body.placement.act(local)
