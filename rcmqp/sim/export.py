"""The arm and tool written out for another simulator: the MJCF of rcmqp's own arm scene and the
URDF its pinocchio model is built from (``python -m rcmqp.sim.export DIR``)."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np

from rcmqp.exceptions import InvalidInputError
from rcmqp.io import prepare_out
from rcmqp.model.catalog import default_tool, load_arm, ready_q
from rcmqp.model.description import TOOL_LINK
from rcmqp.model.robot import RobotModel
from rcmqp.sim.scene import JointRealism, arm_spec, set_options

FR3_SIM_JOINTS = JointRealism(viscous=0.003, coulomb=0.2, armature=0.195)
"""Joint effects of the FR3 model franka-sim simulates by default (viscous [N m s/rad], Coulomb
[N m], armature [kg m²], all joints); its position hold needs the armature to stay stable."""

LIBFRANKA_FLANGE = "link8"
"""The link libfranka's model takes for the flange, by name (its end-effector frames hang there)."""
FR3_VELOCITY_LIMITS = ((6.0, 0.30), (2.585, 0.20), (3.5, 0.20), (4.0, 0.30), (17.0, 0.35), (5.5, 0.35), (17.0, 0.35))
"""Per joint of the FR3: the deceleration [rad/s²] and velocity offset [rad/s] of its
position-based velocity limits, which libfranka reads from every joint of the URDF it is served."""


def write_mjcf(robot: RobotModel, path: str | Path, realism: JointRealism | None = FR3_SIM_JOINTS,
               dt: float = 1e-3) -> Path:
    """The arm with its tool as MJCF (:func:`~rcmqp.sim.scene.arm_spec` without drawn geometry,
    ``realism`` on its joints, timestep ``dt`` [s]) at ``path``."""
    spec = arm_spec(robot, realism, visuals=False)
    set_options(spec, dt)
    path = Path(path)
    path.write_text(spec.to_xml())
    return path


def write_urdf(robot: RobotModel, path: str | Path, velocity_limits=FR3_VELOCITY_LIMITS) -> Path:
    """The URDF (tool included) that ``robot.model`` was built from, at ``path``, as libfranka reads
    it: the tool's parent link (the flange) named :data:`LIBFRANKA_FLANGE`, and ``velocity_limits``
    (deceleration, offset per joint; None: none) added to the joints."""
    urdf = robot.urdf
    tool_joint = re.search(rf'<parent link="([^"]+)"\s*/>\s*<child link="{TOOL_LINK}"', urdf)
    if tool_joint is None:
        raise InvalidInputError(f"write_urdf: the robot's URDF has no joint to the {TOOL_LINK!r} link")
    urdf = urdf.replace(f'"{tool_joint.group(1)}"', f'"{LIBFRANKA_FLANGE}"')
    if velocity_limits is not None:
        if len(velocity_limits) != robot.n:
            raise InvalidInputError(f"write_urdf: {len(velocity_limits)} velocity limits for {robot.n} joints")
        for name, (deceleration, offset) in zip(robot.joint_names, velocity_limits, strict=True):
            joint = re.compile(rf'(<joint name="{re.escape(name)}"[^>]*>.*?)(</joint>)', re.S)
            element = (f'<position_based_velocity_limits deceleration_limit="{deceleration}" '
                       f'velocity_offset="{offset}"/>')
            urdf, found = joint.subn(lambda m, e=element: m.group(1) + e + m.group(2), urdf, count=1)
            if not found:
                raise InvalidInputError(f"write_urdf: joint {name!r} not found in the robot's URDF")
    path = Path(path)
    path.write_text(urdf)
    return path


def main(argv: list[str] | None = None) -> None:
    """Write ``arm.xml``, ``arm.urdf`` and ``q0.txt`` (the spiral's start pose [rad]) into a folder."""
    parser = argparse.ArgumentParser(prog="python -m rcmqp.sim.export", description=main.__doc__)
    parser.add_argument("out", help="folder to write into")
    parser.add_argument("--tool-mass", type=float, default=0.2, help="tool mass [kg] (default 0.2)")
    args = parser.parse_args(argv)
    try:  # bad input is a usage error naming it, not a traceback
        tool = default_tool("panda", args.tool_mass)
    except InvalidInputError as err:
        parser.error(f"argument --tool-mass: {err}")
    try:
        out = prepare_out(args.out, "out")
    except InvalidInputError as err:
        parser.error(str(err))
    robot = load_arm("panda", tool)
    write_mjcf(robot, out / "arm.xml")
    write_urdf(robot, out / "arm.urdf")
    (out / "q0.txt").write_text(" ".join(f"{v:.17g}" for v in np.asarray(ready_q("panda"))) + "\n")
    print(f"wrote {out / 'arm.xml'}, {out / 'arm.urdf'} and {out / 'q0.txt'}")


if __name__ == "__main__":
    main()
