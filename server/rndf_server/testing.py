"""Helpers for tests of the server and of its clients: tiny random-weight checkpoints of a
fake serial robot, written in milliseconds, with no meshes or URDF assets needed.

    >>> path = make_checkpoint(tmp_path / "arm.safetensors", model_id="arm")
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import torch

from rndf.checkpoint import Checkpoint, RobotInfo, save_checkpoint
from rndf.domain import Domain
from rndf.networks import NetworkConfig, build_network

__all__ = ["fake_robot", "make_checkpoint"]

JOINT_LIMIT = 2.9  # rad, every joint of the fake robot: [-2.9, 2.9]


def _fake_urdf(name: str, n_joints: int, joint_type: str) -> str:
    links = "".join(f'  <link name="link_{i}"/>\n' for i in range(n_joints + 1))
    joints = "".join(
        f'  <joint name="joint_{i + 1}" type="{joint_type}">\n'
        f'    <parent link="link_{i}"/><child link="link_{i + 1}"/>\n'
        f'    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>\n'
        f'    <limit lower="{-JOINT_LIMIT}" upper="{JOINT_LIMIT}" effort="1" velocity="1"/>\n'
        "  </joint>\n"
        for i in range(n_joints)
    )
    return f'<?xml version="1.0"?>\n<robot name="{name}">\n{links}{joints}</robot>\n'


def fake_robot(
    n_joints: int = 7, n_links: int = 8, *, name: str = "fake-arm", joint_type: str = "revolute"
) -> RobotInfo:
    """A serial robot with joints joint_1..joint_m (limits +-2.9 rad) and links link_0..link_{L-1}."""
    urdf = _fake_urdf(name, max(n_joints, n_links - 1), joint_type)
    return RobotInfo(
        name=name,
        joint_names=tuple(f"joint_{i + 1}" for i in range(n_joints)),
        joint_limits=tuple((-JOINT_LIMIT, JOINT_LIMIT) for _ in range(n_joints)),
        link_names=tuple(f"link_{i}" for i in range(n_links)),
        urdf_sha256=hashlib.sha256(urdf.encode()).hexdigest(),
        urdf_text=urdf,
    )


def make_checkpoint(
    path: str | os.PathLike,
    *,
    model_id: str,
    version: str = "0.1.0",
    robot: RobotInfo | None = None,
    arch: str = "rndf",
    k: int = 32,
    seed: int = 0,
    evaluation: dict[str, Any] | None = None,
    weight_gain: float = 1.0,
    domain: Domain | None = None,
) -> Path:
    """Write a random-weight checkpoint of ``robot`` (default ``fake_robot()``) to ``path``.

    k=32 is the smallest RNDF for 7 joints (k must exceed 3 * (m + 3) = 30). A
    ``weight_gain`` above 1 scales every weight, so that distances vary more with q and p
    (a freshly initialised network is nearly constant) and the closest link changes.
    ``domain``: the trained box to record (rndf.domain); None records none.
    """
    robot = robot or fake_robot()
    config = NetworkConfig(arch=arch, n_joints=len(robot.joint_names), n_links=len(robot.link_names), k=k)
    torch.manual_seed(seed)
    network = build_network(config).eval()
    with torch.no_grad():
        for name, parameter in network.named_parameters():
            if name.endswith("weight"):
                parameter.mul_(weight_gain)
    checkpoint = Checkpoint(
        network=network,
        model_id=model_id,
        model_version=version,
        robot=robot,
        evaluation=dict(evaluation or {}),
        domain=domain,
    )
    return save_checkpoint(checkpoint, path)
