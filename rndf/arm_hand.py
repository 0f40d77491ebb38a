"""The iiwa + Allegro arm-hand system: its chains, its mount, and the URDFs built from them.

The right Allegro hand (``example-robot-data``) is cut into three chain models, whose URDFs are
generated here and shipped in ``rndf/robots/`` (``scripts/generate_robot_urdfs.py`` rewrites
them; a test checks that they are current):

- ``allegro-palm``: the palm link, no joints; its base frame is the hand's (``palm_link``);
- ``allegro-finger``: the index finger, ``joint_0.0`` to ``joint_3.0`` and links ``link_0.0``
  to ``link_3.0_tip``, in the frame of ``joint_0.0`` at zero. The middle and ring fingers are
  the same chain (meshes, joint origins, axes and limits are equal; only where the chain hangs
  from the palm differs), so the one finger model serves all three at their mounts;
- ``allegro-thumb``: ``joint_12.0`` to ``joint_15.0``, links ``link_12.0`` to
  ``link_15.0_tip``, in the frame of ``joint_12.0`` at zero.

``iiwa-allegro`` is the whole system as one URDF, the exact reference: the iiwa with the hand
hung from its last link by a fixed joint. The default mount puts the palm's base face on the
flange face: the flange face is 45 mm along link 7's z axis (the top of its mesh), the palm's
base face 95 mm below the hand frame's origin (the bottom of the palm mesh), so the hand frame
is at z = 0.045 + ADAPTER + 0.095 m in link 7's frame, axes parallel, with a spacer (adapter
plate) of ``DEFAULT_ADAPTER_M`` = 0 m. A thicker adapter is a different mount: the composite
description (``rndf.composite``) takes any mount transform; its geometry is not modelled.
In the system URDF the hand's collision geometry (boxes and spheres in the Allegro URDF) is
replaced by its visual meshes, so that the exact ground truth and PyBullet's contacts see the
shape the chain models learnt.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rndf.assembly import attach, extract_chain, joint_origin, with_package_uris

if TYPE_CHECKING:
    from rndf.composite import CompositeDescription

__all__ = [
    "ARM_MOUNT_LINK",
    "CHAIN_MODELS",
    "DEFAULT_ADAPTER_M",
    "HAND_CHAINS",
    "HandChain",
    "composite_description",
    "default_mount",
    "generated_urdfs",
    "hand_chain_mounts",
]

ARM_MOUNT_LINK = "lbr_iiwa_link_7"
FLANGE_FACE_Z_M = 0.045  # top of the iiwa's link 7 mesh, in link 7's frame
PALM_BASE_DEPTH_M = 0.095  # bottom of the Allegro palm mesh, below the hand frame's origin
DEFAULT_ADAPTER_M = 0.0


@dataclass(frozen=True)
class HandChain:
    """One chain of the hand as the composite uses it.

    name: the chain (``palm``, ``index``, ...); model: the chain model's robot preset;
    first_joint: the hand joint whose origin is the chain's mount (None: the palm, mounted at
    identity); joints, links: the hand's names for the chain's joints and links, in the chain
    model's order.
    """

    name: str
    model: str
    first_joint: str | None
    joints: tuple[str, ...]
    links: tuple[str, ...]


def _finger(name: str, first: int) -> HandChain:
    return HandChain(
        name=name,
        model="allegro-finger",
        first_joint=f"joint_{first}.0",
        joints=tuple(f"joint_{first + i}.0" for i in range(4)),
        links=(*(f"link_{first + i}.0" for i in range(4)), f"link_{first + 3}.0_tip"),
    )


# The hand's chains in the composite's order (the Allegro URDF's link order).
HAND_CHAINS: tuple[HandChain, ...] = (
    HandChain("palm", "allegro-palm", None, (), ("palm_link",)),
    _finger("index", 0),
    _finger("middle", 4),
    _finger("ring", 8),
    HandChain(
        "thumb", "allegro-thumb", "joint_12.0",
        tuple(f"joint_{12 + i}.0" for i in range(4)),
        (*(f"link_{12 + i}.0" for i in range(4)), "link_15.0_tip"),
    ),
)

# chain model preset -> (robot name, first joint, new root link) for extract_chain
CHAIN_MODELS: dict[str, tuple[str, str | None, str]] = {
    "allegro-palm": ("allegro_palm", None, "palm_base"),
    "allegro-finger": ("allegro_finger", "joint_0.0", "finger_base"),
    "allegro-thumb": ("allegro_thumb", "joint_12.0", "thumb_base"),
}


def default_mount(adapter_m: float = DEFAULT_ADAPTER_M) -> np.ndarray:
    """(4, 4): the hand frame (``palm_link``) in the arm's link 7 frame."""
    mount = np.eye(4)
    mount[2, 3] = FLANGE_FACE_Z_M + adapter_m + PALM_BASE_DEPTH_M
    return mount


def hand_chain_mounts(hand_urdf: str) -> dict[str, np.ndarray]:
    """chain name -> (4, 4) the chain's base frame in the hand frame."""
    return {
        chain.name: np.eye(4) if chain.first_joint is None else joint_origin(hand_urdf, chain.first_joint)
        for chain in HAND_CHAINS
    }


def _collision_from_visual(urdf_text: str, links: set[str]) -> str:
    """``links``' collision elements replaced by copies of their visual elements."""
    root = ET.fromstring(urdf_text)
    for link in root.findall("link"):
        if link.attrib["name"] not in links:
            continue
        for collision in link.findall("collision"):
            link.remove(collision)
        for visual in link.findall("visual"):
            collision = ET.SubElement(link, "collision")
            for child in visual:
                if child.tag in ("origin", "geometry"):
                    collision.append(child)
    ET.indent(root, space="  ")
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def generated_urdfs(iiwa_urdf: Path, allegro_urdf: Path) -> dict[str, str]:
    """file name in ``rndf/robots/`` -> URDF text, from the two presets' URDF files."""
    hand = allegro_urdf.read_text()
    files = {}
    for robot_name, first_joint, base_link in CHAIN_MODELS.values():
        files[f"{robot_name}.urdf"] = extract_chain(
            hand, name=robot_name, root_link="palm_link", first_joint=first_joint, base_link=base_link
        )
    # the iiwa's meshes are relative to its URDF (pybullet_data/kuka_iiwa/meshes/...)
    arm = with_package_uris(iiwa_urdf.read_text(), "pybullet_data", "kuka_iiwa")
    hand_links = {link for chain in HAND_CHAINS for link in chain.links}
    system = attach(
        arm, _collision_from_visual(hand, hand_links), name="iiwa_allegro",
        parent_link=ARM_MOUNT_LINK, child_root="palm_link", mount=default_mount(),
        joint_name="allegro_mount",
    )
    files["iiwa_allegro.urdf"] = system
    return files


def composite_description(
    *,
    arm_checkpoint: str = "iiwa-rndf-k64.safetensors",
    arm_urdf_sha256: str,
    chain_dir: str = "chains",
    model_id: str = "iiwa-allegro",
    model_version: str = "1.0.0",
    mount: np.ndarray | None = None,
) -> CompositeDescription:
    """The iiwa-allegro composite: the arm model ``arm_checkpoint`` (its robot's URDF hash
    ``arm_urdf_sha256``) with the hand's chain models from ``chain_dir`` (paths relative to the
    description's folder), the hand at ``mount`` (default: :func:`default_mount`) on link 7."""
    import hashlib

    from rndf.assets import ROBOTS_DIR, resolve_preset
    from rndf.composite import ChainSpec, CompositeDescription

    hand = resolve_preset("allegro").urdf_path.read_text()
    mounts = hand_chain_mounts(hand)
    chains = []
    for chain in HAND_CHAINS:
        robot_name = CHAIN_MODELS[chain.model][0]
        urdf = (ROBOTS_DIR / f"{robot_name}.urdf").read_text()
        reference = next(c for c in HAND_CHAINS if c.model == chain.model)  # the model's own names
        chains.append(ChainSpec(
            name=chain.name,
            checkpoint=f"{chain_dir}/{chain.model}.safetensors",
            robot=chain.model,
            urdf_sha256=hashlib.sha256(urdf.encode()).hexdigest(),
            mount=mounts[chain.name],
            model_joints=reference.joints,
            joints=chain.joints,
            model_links=reference.links,
            links=chain.links,
        ))
    return CompositeDescription(
        model_id=model_id,
        model_version=model_version,
        description="KUKA iiwa with the right Allegro hand on its flange: the arm model and the "
                    "hand's palm, finger (index, middle, ring) and thumb models",
        arm_checkpoint=arm_checkpoint,
        arm_robot="iiwa",
        arm_urdf_sha256=arm_urdf_sha256,
        mount_link=ARM_MOUNT_LINK,
        hand_mount=default_mount() if mount is None else np.asarray(mount, dtype=np.float64),
        chains=tuple(chains),
    )
