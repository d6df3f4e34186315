"""The robot model: pinocchio built from a URDF with a straight tool on the flange."""

from __future__ import annotations

import hashlib
import math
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
    """A fixed-base arm with a straight tool: pinocchio's ``model``, the edited ``urdf`` the simulator loads too,
    the frame names of r and t, and the meshes of the arm's links (``visuals``, for drawing only)."""

    model: pin.Model
    urdf: str
    tool: ToolSpec
    limits: JointLimits
    joint_names: tuple[str, ...]
    ref_frame: str = TOOL_REF_FRAME
    tip_frame: str = TOOL_TIP_FRAME
    visuals: tuple[LinkVisual, ...] = ()
    mjcf: str = ""
    """The edited MJCF text both pinocchio and MuJoCo read, for an arm from an MJCF file (else empty)."""
    source: str | None = None
    """The model file the arm came from and its SHA-256, ``"path (sha256 …)"`` (None: built in)."""

    def __post_init__(self) -> None:
        self.limits.complete("a robot")  # the controller's checks, the log and the metrics read every entry

    @property
    def n(self) -> int:
        """Number of joints."""
        return self.model.nv

    @classmethod
    def from_urdf(cls, urdf_path: str | Path, flange: str, tool: ToolSpec | None = None,
                  limits: JointLimits | str | dict | None = None, mount: ToolMount | None = None) -> RobotModel:
        """Build from a user URDF, everything past ``flange`` replaced by ``tool`` at ``mount`` ((xyz [m],
        rpy [rad]) on the flange; meshes are looked up beside it). ``limits``: a JointLimits, a preset name
        (``"fr3"``), or the URDF's own with a dict of overrides (see :func:`file_limits`)."""
        path = Path(urdf_path)
        if not path.is_file():
            raise InvalidInputError(f"URDF file not found: {path}")
        tool = tool or ToolSpec()
        preset = _preset(limits) if isinstance(limits, str | JointLimits) else None
        text = path.read_text()
        urdf = tool_urdf(text, flange, tool, preset, mount)
        model = pin.buildModelFromXML(urdf)
        if model.nq != model.nv:
            raise InvalidInputError("only arms with revolute/prismatic joints (nq == nv) are supported")
        names = tuple(model.names[1:])
        limits = preset or file_limits("the URDF", names, model.lowerPositionLimit, model.upperPositionLimit,
                                       model.velocityLimit, model.effortLimit, limits or {})
        if list(names) != moving_joint_names(urdf):
            raise InvalidInputError("the URDF joints are not a serial chain in file order")
        _add_tool_frames(model, tool)
        kept = {frame.name for frame in model.frames if frame.type == pin.FrameType.BODY}
        return cls(model=model, urdf=urdf, tool=tool, limits=limits, joint_names=names,
                   visuals=link_visuals(text, kept, path.parent), source=file_source(path))

    @classmethod
    def from_mjcf(cls, mjcf_path: str | Path, flange: str, tool: ToolSpec | None = None,
                  limits: JointLimits | str | dict | None = None, mount: ToolMount | None = None) -> RobotModel:
        """Build from an MJCF file cut past body ``flange``, carrying ``tool`` (MuJoCo simulates the same
        edited MJCF). Position and effort limits come from the file, the rest from ``limits``."""
        from rcmqp.model.mjcf import mjcf_arm  # MuJoCo reads the file: only an MJCF arm needs it

        tool = tool or ToolSpec()
        arm = mjcf_arm(mjcf_path, flange, tool, mount)
        model = arm.model
        names = tuple(model.names[1:])
        resolved = _preset(limits) if isinstance(limits, str | JointLimits) else file_limits(
            str(mjcf_path), names, arm.q_min, arm.q_max, np.full(len(names), np.nan), arm.tau_max, limits or {})
        if resolved.n != model.nv:
            raise InvalidInputError(f"limits are for {resolved.n} joints, {mjcf_path} has {model.nv}")
        _add_tool_frames(model, tool)
        return cls(model=model, urdf="", tool=tool, limits=resolved, joint_names=names, mjcf=arm.text,
                   source=file_source(Path(mjcf_path)))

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
        """A copy with link inertias scaled by ``link_scale`` and the tool's by ``tool_scale`` (a mismatched model)."""
        if not (0 < link_scale < math.inf and 0 < tool_scale < math.inf):  # NaN or inf made the model NaN
            raise InvalidInputError(f"mass scales must be positive and finite, got link_scale={link_scale}, "
                                    f"tool_scale={tool_scale}")
        tool, model = self.tool, self.model.copy()
        body = model.frames[model.getFrameId(TOOL_LINK)]
        tool_inertia = body.placement.act(pin.Inertia(max(tool.mass, 1e-9), np.array([0.0, 0.0, tool.length / 2]),
                                                      tool.inertia_about_com()))
        for j in range(1, model.njoints):
            if j == body.parentJoint:
                arm = _scaled_inertia(model.inertias[j] - tool_inertia, link_scale)
                model.inertias[j] = arm + _scaled_inertia(tool_inertia, tool_scale)
            else:
                model.inertias[j] = _scaled_inertia(model.inertias[j], link_scale)
        return replace(self, model=model, tool=replace(tool, mass=tool.mass * tool_scale))


@dataclass(frozen=True)
class RobotFile:
    """An arm from a model file: ``path`` (a URDF, or an MJCF ending in .xml/.mjcf), the ``flange`` the tool
    goes on, the tool's length [m] and limit overrides (keys of :data:`LIMIT_KEYS`)."""

    path: str
    flange: str
    tool_length: float = 0.59
    limits: tuple[tuple[str, tuple[float, ...]], ...] = ()

    def load(self, tool_mass: float = 0.2) -> RobotModel:
        """The arm with a straight tool of ``tool_mass`` [kg]."""
        tool = ToolSpec(length=self.tool_length, mass=tool_mass)
        overrides = {key: np.array(values) if len(values) > 1 else values[0] for key, values in self.limits}
        if Path(self.path).suffix.lower() in (".xml", ".mjcf"):
            return RobotModel.from_mjcf(self.path, self.flange, tool, overrides)
        return RobotModel.from_urdf(self.path, self.flange, tool, overrides)

    def describe(self) -> dict:
        """JSON-ready: the file with its SHA-256, the flange, the tool length [m] and the limit overrides."""
        return {"file": file_source(Path(self.path)), "flange": self.flange, "tool_length_m": self.tool_length,
                "limits": {key: list(values) for key, values in self.limits}}


def _preset(limits: JointLimits | str) -> JointLimits:
    if isinstance(limits, JointLimits):
        return limits.complete("a robot")
    if limits not in PRESETS:
        raise InvalidInputError(f"unknown limits preset {limits!r}; available: {', '.join(PRESETS)}")
    return PRESETS[limits]


def _add_tool_frames(model: pin.Model, tool: ToolSpec) -> None:
    """The tool reference (on the flange) and tip frames on the tool body."""
    tool_body = model.frames[model.getFrameId(TOOL_LINK)]
    at_tip = pin.SE3(np.eye(3), np.array([0.0, 0.0, tool.length]))
    for name, placement in ((TOOL_REF_FRAME, tool_body.placement), (TOOL_TIP_FRAME, tool_body.placement * at_tip)):
        model.addFrame(pin.Frame(name, tool_body.parentJoint, placement, pin.FrameType.OP_FRAME))


def file_source(path: Path) -> str:
    """``"path (sha256 <hex>)"`` of a model file."""
    return f"{path.resolve()} (sha256 {hashlib.sha256(path.read_bytes()).hexdigest()})"


LIMIT_KEYS = {"q_min": "lower position limit [rad]", "q_max": "upper position limit [rad]",
              "dq_max": "velocity limit [rad/s]", "tau_max": "effort limit [N m]",
              "tau_rate_max": "torque-rate limit [N m/s]"}

DEFAULT_TORQUE_RATE = 1000.0
"""Torque-rate limit [N m/s] of an arm whose file and options give none (the FR3's)."""


def file_limits(source: str, joints: tuple[str, ...], q_min, q_max, dq_max, tau_max, override: dict) -> JointLimits:
    """Joint limits from a model file's values, each replaced by ``override[key]`` where given (a scalar or
    one value per joint; keys of :data:`LIMIT_KEYS`); a value the file lacks (NaN, inf, or a zero velocity
    or effort) and no override gives is an error naming the joints and the key."""
    unknown = set(override) - set(LIMIT_KEYS)
    if unknown:
        raise InvalidInputError(f"unknown limit key(s) {sorted(unknown)}; known: {', '.join(LIMIT_KEYS)}")
    n = len(joints)
    values = {"q_min": q_min, "q_max": q_max, "dq_max": dq_max, "tau_max": tau_max,
              "tau_rate_max": np.full(n, DEFAULT_TORQUE_RATE)}
    resolved = {}
    for key, what in LIMIT_KEYS.items():
        value = np.array(values[key], dtype=float)
        if key in override:
            given = np.asarray(override[key], dtype=float)
            if given.shape not in ((), (n,)) or not np.all(np.isfinite(given)):
                raise InvalidInputError(f"limit {key}: give a finite number or {n} of them, got {override[key]!r}")
            value = np.broadcast_to(given, (n,)).copy()
        missing = ~np.isfinite(value) | ((value <= 0) if key in ("dq_max", "tau_max", "tau_rate_max") else False)
        if np.any(missing):
            names = [joints[i] for i in np.flatnonzero(missing)]
            raise InvalidInputError(f"{source} gives no {what} for joint(s) {', '.join(names)}; give it as the "
                                    f"limit {key!r} (a number, or one per joint)")
        resolved[key] = value
    return JointLimits(**resolved)


def _scaled_inertia(inertia: pin.Inertia, scale: float) -> pin.Inertia:
    return pin.Inertia(inertia.mass * scale, inertia.lever, inertia.inertia * scale)
