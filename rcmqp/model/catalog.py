"""The arms of example-robot-data that rcmqp can drive: URDF, flange, tool mount, limits and a start
pose with the shaft pointing down (docs/platform.md)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.model.description import ToolMount, ToolSpec, robots_dir
from rcmqp.model.robot import PANDA_READY_Q, RobotModel


@dataclass(frozen=True)
class ArmType:
    """An arm of example-robot-data: URDF under its robots/ folder, the flange link, the start pose [rad] (tool
    down), the tool's mount on the flange, a limits preset (None: the URDF's) and the tool length [m] for its size."""

    urdf: str
    flange: str
    ready_q: tuple[float, ...]
    mount: ToolMount = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    limits: str | None = None
    tool_length: float = 0.59


ARMS: dict[str, ArmType] = {
    "panda": ArmType("panda_description/urdf/panda.urdf", "panda_link8", tuple(PANDA_READY_Q), limits="fr3"),
    "ur3": ArmType("ur_description/urdf/ur3_robot.urdf", "tool0", (0.036, -1.162, 1.131, 1.602, 1.571, 0.0),
                   tool_length=0.35),
    "ur5": ArmType("ur_description/urdf/ur5_robot.urdf", "tool0", (0.09, -1.165, 1.03, 1.706, 1.571, 0.0)),
    "ur10": ArmType("ur_description/urdf/ur10_robot.urdf", "tool0", (0.06, -1.293, 1.51, 1.353, 1.571, 0.0)),
    "xarm7": ArmType("xarm_description/urdf/xarm7.urdf", "link7", (0.0, -0.42, 0.0, 0.76, 0.0, 1.18, 0.0),
                     tool_length=0.45),
    "kinova": ArmType("kinova_description/robots/kinova.urdf", "j2s6s200_end_effector",
                      (0.809, 2.565, 5.182, -2.009, 4.953, 0.471), tool_length=0.4),
    # the flange z-axis of the Talos wrist points back into the arm: the tool is turned by π about x
    "talos_arm": ArmType("talos_data/robots/talos_left_arm.urdf", "arm_left_7_link",
                         (1.083, -0.755, -1.426, -0.452, -0.836, 0.057), mount=((0.0, 0.0, 0.0), (np.pi, 0.0, 0.0)),
                         tool_length=0.35),
}
"""Arms by name (``rcmqp run spiral --robot NAME``)."""


def arm_type(name: str) -> ArmType:
    """The catalog entry ``name``; an unknown name raises an error listing the arms."""
    if name not in ARMS:
        raise InvalidInputError(f"unknown robot {name!r}; available: {', '.join(ARMS)}")
    return ARMS[name]


def default_tool(name: str, mass: float = 0.2) -> ToolSpec:
    """The tool of the arm's size (length from the catalog) with ``mass`` [kg]."""
    return ToolSpec(length=arm_type(name).tool_length, mass=mass)


def load_arm(name: str, tool: ToolSpec | None = None) -> RobotModel:
    """The catalog arm ``name`` with ``tool`` (default :func:`default_tool`) on its mount."""
    entry = arm_type(name)
    path = robots_dir() / entry.urdf
    return RobotModel.from_urdf(path, entry.flange, tool or default_tool(name), entry.limits, mount=entry.mount)


def ready_q(name: str) -> np.ndarray:
    """The start pose of catalog arm ``name`` [rad]."""
    return np.array(arm_type(name).ready_q)
