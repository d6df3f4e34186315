"""Several arms in one pinocchio model (a :class:`Platform` is a RobotModel of N arms, named
``<arm>/<name>``; docs/platform.md)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from rcmqp.exceptions import InvalidInputError
from rcmqp.limits.joint_limits import ENTRIES, JointLimits
from rcmqp.model.catalog import ARMS, default_tool, load_arm, ready_q
from rcmqp.model.description import TOOL_REF_FRAME, TOOL_TIP_FRAME, ToolMount, ToolSpec
from rcmqp.model.robot import RobotModel

SEPARATOR = "/"
"""Between an arm's name and its own joint or frame name: ``left/tool_tip``."""


def placement(xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> pin.SE3:
    """An SE3 from a position [m] and roll-pitch-yaw angles [rad] (URDF convention)."""
    return pin.SE3(pin.rpy.rpyToMatrix(np.asarray(rpy, dtype=float)), np.asarray(xyz, dtype=float))


@dataclass(frozen=True)
class ArmSpec:
    """One arm of a platform: ``name`` prefixes its joints and frames; ``robot`` is a catalog name or a URDF path
    (with ``flange``, ``mount`` and ``limits``); tool, start pose ``q0`` [rad] and limits default to the catalog's
    (a URDF's: its limits and the middle of its joint ranges); ``base`` places it in the world."""

    name: str
    robot: str | Path = "panda"
    tool: ToolSpec | None = None
    base: pin.SE3 = field(default_factory=pin.SE3.Identity)
    flange: str | None = None
    mount: ToolMount | None = None
    limits: JointLimits | str | None = None
    q0: np.ndarray | None = None

    def build(self) -> tuple[RobotModel, np.ndarray]:
        """The arm alone (unprefixed) and its start pose."""
        if not self.name or SEPARATOR in self.name:
            raise InvalidInputError(f"arm name must be non-empty and without {SEPARATOR!r}, got {self.name!r}")
        if isinstance(self.robot, str) and self.robot in ARMS and self.flange is None:
            if self.mount is not None or self.limits is not None:
                raise InvalidInputError(f"arm {self.name}: a catalog arm ({self.robot}) has its own mount and "
                                        "limits; give a URDF path and flange to change them")
            robot = load_arm(self.robot, self.tool or default_tool(self.robot))
            q0 = ready_q(self.robot) if self.q0 is None else self.q0
        else:
            if self.flange is None:
                raise InvalidInputError(f"arm {self.name}: {self.robot!r} is no catalog arm ({', '.join(ARMS)}); "
                                        "give a URDF path and its flange link")
            robot = RobotModel.from_urdf(Path(self.robot), self.flange, self.tool, self.limits, mount=self.mount)
            q0 = (robot.limits.q_min + robot.limits.q_max) / 2 if self.q0 is None else self.q0
        return robot, robot.check_configuration(q0, f"arm {self.name}: q0")


@dataclass(frozen=True)
class PlatformArm:
    """An arm inside a platform: its ``name``, the arm alone (``robot``, unprefixed), its ``base``
    placement, its joints' indices in the platform's q (``joints``) and start pose ``q0`` [rad]."""

    name: str
    robot: RobotModel
    base: pin.SE3
    joints: slice
    q0: np.ndarray

    def frame(self, name: str) -> str:
        """The platform's name of this arm's frame ``name``."""
        return f"{self.name}{SEPARATOR}{name}"

    @property
    def ref_frame(self) -> str:
        return self.frame(TOOL_REF_FRAME)

    @property
    def tip_frame(self) -> str:
        return self.frame(TOOL_TIP_FRAME)


def _prefixed(model: pin.Model, prefix: str) -> pin.Model:
    """A copy of ``model`` with every joint and frame name (but the universe) prefixed."""
    out = model.copy()
    for i in range(1, out.njoints):
        out.names[i] = prefix + out.names[i]
    for i in range(len(out.frames)):
        frame = out.frames[i]
        if frame.name != "universe":
            frame.name = prefix + frame.name
            out.frames[i] = frame
    return out


@dataclass(frozen=True)
class Platform(RobotModel):
    """N arms in one model (see the module docstring); ``arms`` in joint order."""

    arms: tuple[PlatformArm, ...] = ()

    @classmethod
    def build(cls, specs: list[ArmSpec]) -> Platform:
        """Join the arms of ``specs`` (in this order) into one model."""
        if not specs:
            raise InvalidInputError("a platform needs at least one arm")
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise InvalidInputError(f"arm names must be unique, got {names}")
        built = [(s, *s.build()) for s in specs]
        return cls.join([(s.name, robot, s.base, q0) for s, robot, q0 in built])

    @classmethod
    def join(cls, arms: list[tuple[str, RobotModel, pin.SE3, np.ndarray]]) -> Platform:
        """The platform of already built arms: (name, arm alone, base placement, start pose)."""
        model = pin.Model()
        gravity = arms[0][1].model.gravity.linear
        placed, start = [], 0
        for name, robot, base, q0 in arms:
            if not np.allclose(robot.model.gravity.linear, gravity):
                raise InvalidInputError(f"arm {name}: gravity {robot.model.gravity.linear} differs from {gravity}")
            model = pin.appendModel(model, _prefixed(robot.model, name + SEPARATOR), 0, base)
            placed.append(PlatformArm(name, robot, base, slice(start, start + robot.n), np.asarray(q0, float)))
            start += robot.n
        model.gravity = pin.Motion(gravity, np.zeros(3))
        first = placed[0]
        limits = JointLimits(*(np.concatenate([getattr(a.robot.limits, f) for a in placed]) for f in ENTRIES),
                             margin=max(a.robot.limits.margin for a in placed))  # at least each arm's
        return cls(
            model=model, urdf="", tool=first.robot.tool, limits=limits,
            joint_names=tuple(model.names[1:]), ref_frame=first.ref_frame, tip_frame=first.tip_frame,
            arms=tuple(placed),
        )

    @property
    def q0(self) -> np.ndarray:
        """The arms' start poses, stacked [rad]."""
        return np.concatenate([a.q0 for a in self.arms])

    def arm(self, name: str) -> PlatformArm:
        """The arm called ``name``; an unknown name raises an error listing the arms."""
        for a in self.arms:
            if a.name == name:
                return a
        raise InvalidInputError(f"no arm named {name!r}; the platform has {[a.name for a in self.arms]}")

    def with_scaled_masses(self, link_scale: float = 1.0, tool_scale: float = 1.0) -> Platform:
        """The platform of every arm's :meth:`RobotModel.with_scaled_masses`."""
        return Platform.join([(a.name, a.robot.with_scaled_masses(link_scale, tool_scale), a.base, a.q0)
                              for a in self.arms])
