"""Composite models for tests: the iiwa-allegro composite description over random-weight
checkpoints of the real robots (the iiwa and the Allegro chain presets), written in a second."""

from __future__ import annotations

import functools
from pathlib import Path

import torch

from rndf.arm_hand import composite_description
from rndf.bounds import LinkBounds, bounds_from_robot
from rndf.checkpoint import Checkpoint, RobotInfo, save_checkpoint
from rndf.domain import Domain
from rndf.networks import NetworkConfig, build_network
from rndf.robot import RobotDescription

ARM_BOX = Domain((-1.0, -1.0, -0.5), (1.0, 1.0, 1.5))
HAND_BOX = Domain((-0.15, -0.15, -0.15), (0.2, 0.2, 0.25))
CHAIN_PRESETS = ("allegro-palm", "allegro-finger", "allegro-thumb")


@functools.lru_cache(maxsize=8)
def _robot(preset: str) -> RobotDescription:
    return RobotDescription.load(preset)


def robot_info(preset: str) -> RobotInfo:
    return RobotInfo.from_description(_robot(preset))


@functools.lru_cache(maxsize=8)
def link_bounds(preset: str) -> LinkBounds:
    """The preset's links' bounding spheres, fitted to its meshes (what ``rndf-train fit`` records)."""
    return bounds_from_robot(_robot(preset), slack_m=0.06)


def write_checkpoint(path: Path, robot: RobotInfo, *, model_id: str, domain: Domain, seed: int,
                     bounds: LinkBounds | None = None) -> Path:
    torch.manual_seed(seed)
    network = build_network(NetworkConfig(arch="rndf", n_joints=len(robot.joint_names),
                                          n_links=len(robot.link_names), k=32))
    return save_checkpoint(Checkpoint(network=network, model_id=model_id, model_version="0.0.1", robot=robot,
                                      dataset={"sampler": {"limit_expansion": 0.05}}, domain=domain,
                                      link_bounds=bounds), path)


def write_composite(directory: Path, *, model_id: str = "iiwa-allegro", arm_file: str = "arm.safetensors",
                    arm_id: str = "arm", with_link_bounds: bool = True) -> Path:
    """directory/<arm_file> (served on its own too), directory/chains/allegro-*.safetensors and
    directory/<model_id>.composite.json; returns the description's path. ``with_link_bounds``:
    the checkpoints record their links' spheres (the far field beyond their boxes), else not
    (the box bound there)."""
    arm = robot_info("iiwa")
    write_checkpoint(directory / arm_file, arm, model_id=arm_id, domain=ARM_BOX, seed=0,
                     bounds=link_bounds("iiwa") if with_link_bounds else None)
    (directory / "chains").mkdir(exist_ok=True)
    for seed, preset in enumerate(CHAIN_PRESETS, start=1):
        write_checkpoint(directory / "chains" / f"{preset}.safetensors", robot_info(preset),
                         model_id=preset, domain=HAND_BOX, seed=seed,
                         bounds=link_bounds(preset) if with_link_bounds else None)
    description = composite_description(arm_checkpoint=arm_file, arm_urdf_sha256=arm.urdf_sha256,
                                        model_id=model_id)
    path = directory / f"{model_id}.composite.json"
    description.write(path)
    return path


def finite_differences(model, q: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Central differences of a model's distances (anything with ``distance(q, p)``): by q
    (B, L, m) and by p (B, L, 3)."""
    eps = 1e-6
    distance = model.distance
    fd_q = torch.stack([(distance(q + eps * e, p) - distance(q - eps * e, p)) / (2 * eps)
                        for e in torch.eye(q.shape[1], dtype=q.dtype)], dim=-1)
    fd_p = torch.stack([(distance(q, p + eps * e) - distance(q, p - eps * e)) / (2 * eps)
                        for e in torch.eye(3, dtype=q.dtype)], dim=-1)
    return fd_q, fd_p
