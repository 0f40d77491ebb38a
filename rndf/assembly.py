"""Cutting a robot's URDF into kinematic chains and attaching one robot to another.

The arm-hand system is modelled as chains, each with its own network: the iiwa arm, and the
Allegro hand's palm, thumb and fingers. A chain is a subtree of the hand's URDF re-rooted at
its own base frame:

- the palm chain is the palm link alone (no joints), its base frame the hand's;
- a finger chain starts at a joint that hangs from the palm (``joint_0.0`` for the index
  finger). Its base frame is that joint's origin frame in the palm (the joint at zero), so the
  chain's URDF holds the joint with an identity origin, and the joint's original origin
  becomes the chain's *mount* in the hand frame (:func:`joint_origin`).

The index, middle and ring fingers of the Allegro hand are the same chain (the same meshes,
joint origins, axes and limits) at three mounts, so one finger model serves all three.

:func:`attach` joins two URDFs with a fixed joint, for the exact reference of the whole
system (ground truth, PyBullet). All URDFs here are written with ``package://`` mesh URIs so
that their text, which checkpoints record, does not depend on where packages are installed.
"""

from __future__ import annotations

import copy
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from rndf.assets import resolve_mesh_uri
from rndf.meshes import origin_matrix

__all__ = [
    "attach",
    "extract_chain",
    "format_origin",
    "joint_origin",
    "matrix_to_xyz_rpy",
    "rename",
    "resolve_mesh_paths",
    "root_link",
    "with_package_uris",
    "write_resolved_urdf",
]


def _parse(urdf_text: str) -> ET.Element:
    return ET.fromstring(urdf_text)


def _to_text(root: ET.Element) -> str:
    ET.indent(root, space="  ")
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _joints_by_parent(root: ET.Element) -> dict[str, list[ET.Element]]:
    children: dict[str, list[ET.Element]] = {}
    for joint in root.findall("joint"):
        parent = joint.find("parent")
        if parent is not None:
            children.setdefault(parent.attrib["link"], []).append(joint)
    return children


def _subtree(root: ET.Element, link: str) -> tuple[list[str], list[ET.Element]]:
    """Links and joints below ``link`` (``link`` included), depth first."""
    children = _joints_by_parent(root)
    links, joints, stack = [], [], [link]
    while stack:
        name = stack.pop(0)
        links.append(name)
        for joint in children.get(name, []):
            joints.append(joint)
            child = joint.find("child")
            assert child is not None
            stack.append(child.attrib["link"])
    return links, joints


def joint_origin(urdf_text: str, joint: str) -> np.ndarray:
    """(4, 4) float64: the origin of ``joint`` (its child's frame in its parent's, at zero)."""
    element = _parse(urdf_text).find(f"joint[@name='{joint}']")
    if element is None:
        raise ValueError(f"joint {joint!r} is not in the URDF")
    return origin_matrix(*_origin_attributes(element))


def _origin_attributes(element: ET.Element) -> tuple[list[float], list[float]]:
    origin = element.find("origin")
    xyz = [float(v) for v in (origin.attrib.get("xyz", "0 0 0") if origin is not None else "0 0 0").split()]
    rpy = [float(v) for v in (origin.attrib.get("rpy", "0 0 0") if origin is not None else "0 0 0").split()]
    return xyz, rpy


def extract_chain(urdf_text: str, *, name: str, root_link: str, first_joint: str | None,
                  base_link: str) -> str:
    """The URDF of one chain: the subtree below ``first_joint`` (or ``root_link`` alone when
    ``first_joint`` is None) under a new geometry-free root ``base_link``, the first joint's
    origin replaced by identity (the chain's base frame is that joint's frame at zero)."""
    source = _parse(urdf_text)
    robot = ET.Element("robot", {"name": name})
    link_elements = {link.attrib["name"]: link for link in source.findall("link")}
    if first_joint is None:
        if root_link not in link_elements:
            raise ValueError(f"link {root_link!r} is not in the URDF")
        # the root link alone (children are other chains), under a fixed joint: kinematics
        # libraries want a tree with at least one joint
        ET.SubElement(robot, "link", {"name": base_link})
        robot.append(copy.deepcopy(link_elements[root_link]))
        fixed = ET.SubElement(robot, "joint", {"name": f"{base_link}_to_{root_link}", "type": "fixed"})
        ET.SubElement(fixed, "parent", {"link": base_link})
        ET.SubElement(fixed, "child", {"link": root_link})
        ET.SubElement(fixed, "origin", {"xyz": "0 0 0", "rpy": "0 0 0"})
        return _to_text(robot)
    joint = source.find(f"joint[@name='{first_joint}']")
    if joint is None:
        raise ValueError(f"joint {first_joint!r} is not in the URDF")
    child = joint.find("child")
    assert child is not None
    links, joints = _subtree(source, child.attrib["link"])
    ET.SubElement(robot, "link", {"name": base_link})
    for link in links:
        robot.append(copy.deepcopy(link_elements[link]))
    first = copy.deepcopy(joint)
    parent = first.find("parent")
    assert parent is not None
    parent.attrib["link"] = base_link
    for origin in first.findall("origin"):
        first.remove(origin)
    ET.SubElement(first, "origin", {"xyz": "0 0 0", "rpy": "0 0 0"})
    robot.append(first)
    for other in joints:
        robot.append(copy.deepcopy(other))
    return _to_text(robot)


def matrix_to_xyz_rpy(transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) rigid transform -> (xyz (3,), rpy (3,)) in URDF's convention (R = Rz Ry Rx)."""
    rotation = np.asarray(transform, dtype=np.float64)[:3, :3]
    pitch = float(np.arcsin(-np.clip(rotation[2, 0], -1.0, 1.0)))
    if abs(rotation[2, 0]) < 1.0 - 1e-12:
        roll = float(np.arctan2(rotation[2, 1], rotation[2, 2]))
        yaw = float(np.arctan2(rotation[1, 0], rotation[0, 0]))
    else:  # gimbal lock: put the whole rotation about z into yaw
        roll = 0.0
        yaw = float(np.arctan2(-rotation[0, 1], rotation[1, 1]))
    # -pi and pi are one angle: write pi, so that a transform written, read and written again
    # gives the same text
    angles = np.array([np.pi if a <= -np.pi + 1e-9 else a for a in (roll, pitch, yaw)])
    return np.asarray(transform, dtype=np.float64)[:3, 3].copy(), angles


def format_origin(transform: np.ndarray) -> dict[str, str]:
    """URDF ``<origin>`` attributes of a (4, 4) transform, exact to 1e-12."""
    xyz, rpy = matrix_to_xyz_rpy(transform)
    return {"xyz": " ".join(f"{v:.12g}" for v in xyz), "rpy": " ".join(f"{v:.12g}" for v in rpy)}


def attach(parent_urdf: str, child_urdf: str, *, name: str, parent_link: str, child_root: str,
           mount: np.ndarray, joint_name: str) -> str:
    """One URDF: ``child_urdf``'s tree hung from ``parent_link`` of ``parent_urdf`` by a fixed
    joint whose origin is ``mount`` (the child root's frame in the parent link's)."""
    parent, child = _parse(parent_urdf), _parse(child_urdf)
    names = {e.attrib["name"] for e in parent if e.tag in ("link", "joint")}
    clashes = sorted(names & {e.attrib["name"] for e in child if e.tag in ("link", "joint")})
    if clashes:
        raise ValueError(f"the two URDFs share link or joint names: {clashes[:5]}")
    if parent.find(f"link[@name='{parent_link}']") is None:
        raise ValueError(f"link {parent_link!r} is not in the parent URDF")
    if child.find(f"link[@name='{child_root}']") is None:
        raise ValueError(f"link {child_root!r} is not in the child URDF")
    robot = ET.Element("robot", {"name": name})
    for element in parent:
        if element.tag in ("link", "joint", "material"):
            robot.append(copy.deepcopy(element))
    fixed = ET.SubElement(robot, "joint", {"name": joint_name, "type": "fixed"})
    ET.SubElement(fixed, "parent", {"link": parent_link})
    ET.SubElement(fixed, "child", {"link": child_root})
    ET.SubElement(fixed, "origin", format_origin(mount))
    for element in child:
        if element.tag in ("link", "joint"):
            robot.append(copy.deepcopy(element))
    return _to_text(robot)


def with_package_uris(urdf_text: str, package: str, prefix: str) -> str:
    """Mesh filenames relative to the URDF's folder rewritten as ``package://PACKAGE/PREFIX/...``."""
    root = _parse(urdf_text)
    for mesh in root.iter("mesh"):
        filename = mesh.attrib.get("filename", "")
        if "://" not in filename and not filename.startswith("/"):
            mesh.attrib["filename"] = f"package://{package}/{prefix.rstrip('/')}/{filename}"
    return _to_text(root)


def resolve_mesh_paths(urdf_text: str, package_map: Mapping[str, Path], urdf_dir: Path) -> str:
    """The URDF with every mesh filename an absolute path (for readers without a package map,
    such as PyBullet)."""
    root = _parse(urdf_text)
    for mesh in root.iter("mesh"):
        mesh.attrib["filename"] = str(resolve_mesh_uri(mesh.attrib["filename"], urdf_dir, package_map))
    return _to_text(root)


def rename(urdf_text: str, names: Mapping[str, str], *, prefix: str) -> str:
    """The URDF with every link and joint renamed: by ``names`` where it has the name, else
    ``PREFIX`` + the name (references from joints to links follow)."""
    root = _parse(urdf_text)

    def new(name: str) -> str:
        return names.get(name, prefix + name)

    for element in root:
        if element.tag in ("link", "joint"):
            element.attrib["name"] = new(element.attrib["name"])
        if element.tag == "joint":
            for end in ("parent", "child"):
                tag = element.find(end)
                if tag is not None:
                    tag.attrib["link"] = new(tag.attrib["link"])
    return _to_text(root)


def root_link(urdf_text: str) -> str:
    """The link that is no joint's child."""
    root = _parse(urdf_text)
    children = set()
    for joint in root.findall("joint"):
        child = joint.find("child")
        if child is not None:
            children.add(child.attrib["link"])
    roots = [link.attrib["name"] for link in root.findall("link") if link.attrib["name"] not in children]
    if len(roots) != 1:
        raise ValueError(f"the URDF has {len(roots)} root links: {roots[:5]}")
    return roots[0]


def write_resolved_urdf(preset: str, directory: str | Path) -> Path:
    """Write preset ``preset``'s URDF into ``directory`` with absolute mesh paths (for PyBullet,
    which reads no package map) and return its path."""
    from rndf.assets import resolve_preset

    found = resolve_preset(preset)
    text = resolve_mesh_paths(found.urdf_path.read_text(), found.package_map, found.urdf_path.parent)
    path = Path(directory) / f"{found.name}.urdf"
    path.write_text(text)
    return path
