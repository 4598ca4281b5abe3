"""A URDF as ROS loads it: the kinematic elements, checked, with everything else set aside.

ROS's parser (urdfdom) reads ``<link>``, ``<joint>`` and ``<material>`` under ``<robot>`` and skips
the rest: ``<transmission>`` (read separately by ros_control, in the old PR2 form with a ``type``
attribute or the new one with a ``<type>`` element), ``<gazebo>``, ``<ros2_control>`` and any vendor
tag. The URDF parser bundled with pytorch-kinematics instead refuses an old-style transmission
("Required element not set in XML: type"), so ``kinematic_xml`` hands the parsers only what urdfdom
reads, after checking the tree the way urdfdom does: every fault is one line naming the element and
what to change, never a complaint about an element ROS ignores.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from annotator.errors import RobotModelError

# What urdfdom reads under <robot>; everything else is not kinematics.
KINEMATIC_TAGS = ("link", "joint", "material")
JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed", "floating", "planar")


def kinematic_xml(text: str, urdf: Path) -> str:
    """The URDF text with only its links, joints and materials; RobotModelError where ROS would refuse it."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as err:
        line, col = err.position
        raise RobotModelError(
            f"{urdf}: not well-formed XML at line {line}, column {col + 1} ({_reason(err)}); fix the file"
        ) from err
    if _local(root.tag) != "robot":
        raise RobotModelError(f"{urdf}: the root element is <{_local(root.tag)}>, not <robot>; not a URDF")
    for child in list(root):
        if not isinstance(child.tag, str) or _local(child.tag) not in KINEMATIC_TAGS:
            root.remove(child)
    check_tree(root, urdf)
    return ET.tostring(root, encoding="unicode")


def urdf_names(urdf: Path, where: str = "") -> tuple[set[str], dict[str, str]]:
    """The link names and ``{joint: type}`` of a URDF, checked as ROS checks it (``kinematic_xml``);
    XML only, no torch: what a pipeline's names are checked against when it is loaded. ``where`` (e.g.
    ``pipeline.toml: [robot] urdf``) prefixes any error."""
    try:
        text = Path(urdf).read_text(encoding="utf-8")
        root = ET.fromstring(kinematic_xml(text, Path(urdf)))
    except (OSError, UnicodeDecodeError) as err:
        raise RobotModelError(f"{where + ': ' if where else ''}{urdf}: cannot be read ({err}); fix [robot] urdf") from err
    except RobotModelError as err:
        if not where:
            raise
        raise RobotModelError(f"{where}: {err}") from err
    links = {str(e.get("name", "")).strip() for e in root.findall("link")}
    joints = {str(e.get("name", "")).strip(): str(e.get("type", "")) for e in root.findall("joint")}
    return links, joints


def check_tree(robot: ET.Element, urdf: Path) -> None:
    """RobotModelError naming the first fault urdfdom refuses: unnamed or duplicate links, joints
    without a known type, parent or child, joints between unknown links, a link with two parents, and
    a tree with no or several roots."""
    links: list[str] = []
    for link in robot.findall("link"):
        name = link.get("name", "").strip()
        if not name:
            raise RobotModelError(f"{urdf}: a <link> has no name; name it")
        if name in links:
            raise RobotModelError(f"{urdf}: link '{name}' is defined twice; remove or rename one")
        links.append(name)
    if not links:
        raise RobotModelError(f"{urdf}: <robot> has no <link>; not a robot description")
    known = set(links)
    parent_of: dict[str, str] = {}
    joints: set[str] = set()
    for joint in robot.findall("joint"):
        name = joint.get("name", "").strip()
        if not name:
            raise RobotModelError(f"{urdf}: a <joint> has no name; name it")
        if name in joints:
            raise RobotModelError(f"{urdf}: joint '{name}' is defined twice; remove or rename one")
        joints.add(name)
        jtype = joint.get("type", "")
        if jtype not in JOINT_TYPES:
            got = f"type '{jtype}'" if jtype else "no type"
            raise RobotModelError(
                f"{urdf}: joint '{name}' has {got}; give it one of {', '.join(JOINT_TYPES)}"
            )
        ends: dict[str, str] = {}
        for end in ("parent", "child"):
            elem = joint.find(end)
            target = elem.get("link", "").strip() if elem is not None else ""
            if not target:
                raise RobotModelError(f"{urdf}: joint '{name}' has no <{end} link=\"...\"/>; add it")
            if target not in known:
                raise RobotModelError(
                    f"{urdf}: joint '{name}' names {end} link '{target}', which the URDF does not define; "
                    "add the link or fix the joint"
                )
            ends[end] = target
        child = ends["child"]
        if child in parent_of:
            raise RobotModelError(
                f"{urdf}: link '{child}' is the child of two joints ('{parent_of[child]}' and '{name}'); "
                "a URDF is a tree - remove one"
            )
        if jtype in ("revolute", "prismatic") and joint.find("limit") is None:
            raise RobotModelError(
                f"{urdf}: {jtype} joint '{name}' has no <limit>; add <limit lower upper effort velocity>"
            )
        parent_of[child] = name
    roots = [link for link in links if link not in parent_of]
    if len(roots) != 1:
        what = "no root link (the joints form a loop)" if not roots else f"{len(roots)} root links ({', '.join(roots[:4])})"
        raise RobotModelError(f"{urdf}: the links form {what}; connect them into one tree with joints")


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _reason(err: BaseException) -> str:
    return " ".join(str(err).split())[:160]
