"""Robot descriptions: a URDF cut at the flange and carrying a straight tool (the same text feeds pinocchio and
MuJoCo; docs/concepts.md), and the visual meshes of its links for drawing."""

from __future__ import annotations

import importlib.metadata
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rcmqp.exceptions import FrameNotFoundError, InvalidInputError
from rcmqp.limits.joint_limits import JointLimits

ROBOTS_IN_PACKAGE = "cmeel.prefix/share/example-robot-data/robots"
PANDA_FLANGE = "panda_link8"
TOOL_LINK = "tool"
TOOL_REF_FRAME = "tool_ref"
TOOL_TIP_FRAME = "tool_tip"
MOVING_JOINTS = ("revolute", "continuous", "prismatic")


@dataclass(frozen=True)
class LinkVisual:
    """A mesh drawn on a link: file, placement in the link frame (xyz [m], rpy [rad]), scale, and
    the URDF material colour (rgba in [0, 1]) or None where the URDF gives none."""

    link: str
    mesh: Path
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    rgba: tuple[float, float, float, float] | None = None


@dataclass(frozen=True)
class ToolSpec:
    """A straight rigid tool on the flange, shaft along its z-axis: length [m] from the r-frame (on the flange) to
    the tip (t-frame), mass [kg] spread uniformly along the shaft, shaft radius [m]."""

    length: float = 0.59
    mass: float = 0.2
    radius: float = 0.004

    def __post_init__(self) -> None:
        if not 0 < self.length < math.inf:
            raise InvalidInputError(f"ToolSpec.length must be positive and finite [m], got {self.length}")
        if not 0 <= self.mass < math.inf:
            raise InvalidInputError(f"ToolSpec.mass must be non-negative and finite [kg], got {self.mass}")
        if not 0 < self.radius < math.inf:
            raise InvalidInputError(f"ToolSpec.radius must be positive and finite [m], got {self.radius}")

    def inertia_about_com(self) -> np.ndarray:
        """Rotational inertia [kg m^2] of a solid cylinder about its centre, shaft along z."""
        m, r, length = self.mass, self.radius, self.length
        lateral = m * (3 * r**2 + length**2) / 12.0
        return np.diag([lateral, lateral, 0.5 * m * r**2])


def robots_dir() -> Path:
    """The robots/ folder of the installed example-robot-data package."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as err:
        raise InvalidInputError("the example-robot-data package is not installed") from err
    return Path(str(dist.locate_file(ROBOTS_IN_PACKAGE)))


def panda_urdf_path() -> Path:
    """Location of the Panda URDF shipped by the ``example-robot-data`` package."""
    path = robots_dir() / "panda_description/urdf/panda.urdf"
    if not path.is_file():
        raise InvalidInputError(f"example-robot-data has no Panda URDF at {path}")
    return path


def _descendant_links(root: ET.Element, link: str) -> set[str]:
    children: dict[str, list[str]] = {}
    for joint in root.findall("joint"):
        children.setdefault(joint.find("parent").get("link"), []).append(joint.find("child").get("link"))
    found, stack = set(), list(children.get(link, []))
    while stack:
        name = stack.pop()
        found.add(name)
        stack.extend(children.get(name, []))
    return found


def _fmt(values: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in values)


ToolMount = tuple[tuple[float, float, float], tuple[float, float, float]]
"""The tool's placement on the flange: (xyz [m], rpy [rad]) in the flange frame."""


def tool_urdf(urdf_text: str, flange: str, tool: ToolSpec, limits: JointLimits | None,
              mount: ToolMount | None = None) -> str:
    """URDF text of the arm cut at ``flange`` with ``tool`` rigidly attached at ``mount`` ((xyz [m], rpy [rad]) on
    the flange). ``limits`` replaces the moving joints' position, velocity and effort limits in kinematic order;
    without it a continuous joint becomes revolute within ±2π."""
    root = ET.fromstring(urdf_text)
    links = [link.get("name") for link in root.findall("link")]
    if flange not in links:
        raise FrameNotFoundError(flange, links, what="flange link")
    removed = _descendant_links(root, flange)
    for link in root.findall("link"):
        if link.get("name") in removed:
            root.remove(link)
        else:
            for element in link.findall("visual") + link.findall("collision"):
                link.remove(element)
    for joint in root.findall("joint"):
        if joint.find("child").get("link") in removed:
            root.remove(joint)
            continue
        for element in joint.findall("dynamics"):
            joint.remove(element)
    for element in root.findall("transmission") + root.findall("gazebo"):
        root.remove(element)

    moving = [j for j in root.findall("joint") if j.get("type") in MOVING_JOINTS]
    if limits is not None and len(moving) != limits.n:
        raise InvalidInputError(f"limits are for {limits.n} joints, the URDF has {len(moving)} moving joints")
    for i, joint in enumerate(moving):
        continuous = joint.get("type") == "continuous"
        if limits is None and not continuous:
            continue
        if continuous:
            joint.set("type", "revolute")
        limit = joint.find("limit")
        if limit is None:
            limit = ET.SubElement(joint, "limit", effort="0", velocity="0")
        bounds = {"lower": -2 * np.pi, "upper": 2 * np.pi} if limits is None else {
            "lower": limits.q_min[i], "upper": limits.q_max[i], "velocity": limits.dq_max[i],
            "effort": limits.tau_max[i]}
        for key, value in bounds.items():
            limit.set(key, repr(float(value)))

    tool_link = ET.SubElement(root, "link", name=TOOL_LINK)
    inertial = ET.SubElement(tool_link, "inertial")
    ET.SubElement(inertial, "origin", xyz=_fmt([0, 0, tool.length / 2]), rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=repr(float(max(tool.mass, 1e-9))))
    inertia = np.diag(tool.inertia_about_com())
    diagonal = {k: repr(float(v)) for k, v in zip(("ixx", "iyy", "izz"), inertia, strict=True)}
    ET.SubElement(inertial, "inertia", **diagonal, ixy="0", ixz="0", iyz="0")
    joint = ET.SubElement(root, "joint", name=f"{TOOL_LINK}_joint", type="fixed")
    ET.SubElement(joint, "parent", link=flange)
    ET.SubElement(joint, "child", link=TOOL_LINK)
    xyz, rpy = mount or ((0.0,) * 3, (0.0,) * 3)
    ET.SubElement(joint, "origin", xyz=_fmt(xyz), rpy=_fmt(rpy))
    return ET.tostring(root, encoding="unicode")


def _resolve_mesh(filename: str, urdf_dir: Path | None) -> Path | None:
    """File of a URDF mesh reference: ``package://NAME/rest`` is looked up as NAME/rest in the URDF
    folder's ancestors, ``file://`` and plain paths relative to the URDF folder."""
    if filename.startswith("package://"):
        package, _, rest = filename[len("package://"):].partition("/")
        for folder in [urdf_dir, *urdf_dir.parents] if urdf_dir else []:
            for candidate in (folder / package / rest, folder / rest if folder.name == package else None):
                if candidate is not None and candidate.is_file():
                    return candidate
        return None
    path = Path(filename.removeprefix("file://"))
    if not path.is_absolute() and urdf_dir is not None:
        path = urdf_dir / path
    return path if path.is_file() else None


def _floats(text: str | None, default: tuple[float, ...]) -> tuple[float, ...]:
    return default if text is None else tuple(float(v) for v in text.split())


def link_visuals(urdf_text: str, links: set[str], urdf_dir: Path | None) -> tuple[LinkVisual, ...]:
    """The mesh visuals of ``links`` in a URDF, in file order; meshes not found (e.g. a ``package://`` reference
    outside ``urdf_dir``'s ancestors) are left out: dynamics never depend on them."""
    root = ET.fromstring(urdf_text)
    colours = {
        m.get("name"): _floats(m.find("color").get("rgba"), (1.0, 1.0, 1.0, 1.0))
        for m in root.findall("material") if m.find("color") is not None
    }
    found: list[LinkVisual] = []
    for link in root.findall("link"):
        if link.get("name") not in links:
            continue
        for visual in link.findall("visual"):
            mesh = visual.find("geometry/mesh")
            path = None if mesh is None else _resolve_mesh(mesh.get("filename", ""), urdf_dir)
            if path is None:
                continue
            origin, material = visual.find("origin"), visual.find("material")
            rgba = None
            if material is not None:
                colour = material.find("color")
                rgba = _floats(colour.get("rgba"), ()) if colour is not None else colours.get(material.get("name"))
            xyz, rpy = (None, None) if origin is None else (origin.get("xyz"), origin.get("rpy"))
            found.append(LinkVisual(link.get("name"), path, _floats(xyz, (0.0,) * 3), _floats(rpy, (0.0,) * 3),
                                    _floats(mesh.get("scale"), (1.0,) * 3), rgba))
    return tuple(found)


def moving_joint_names(urdf_text: str) -> list[str]:
    """Names of the revolute, continuous and prismatic joints, in file order."""
    root = ET.fromstring(urdf_text)
    return [j.get("name") for j in root.findall("joint") if j.get("type") in MOVING_JOINTS]
