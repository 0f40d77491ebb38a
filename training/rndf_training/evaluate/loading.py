"""A checkpoint's robot and dataset, checked against each other before any figure is computed."""

from __future__ import annotations

import os

from rndf.checkpoint import Checkpoint, CheckpointError
from rndf.robot import RobotDescription
from rndf_training.dataset import Dataset, DatasetError

__all__ = ["check_dataset_matches", "load_robot_for"]


def check_dataset_matches(checkpoint: Checkpoint, dataset: Dataset) -> None:
    """Raise DatasetError unless the dataset was made for the checkpoint's robot
    (same URDF sha256, joint names and link names)."""
    info, robot = checkpoint.robot, dataset.manifest.get("robot", {})
    if robot.get("urdf_sha256") != info.urdf_sha256:
        raise DatasetError(
            f"{dataset.root} was made for robot {robot.get('name')!r} (URDF sha256 "
            f"{str(robot.get('urdf_sha256'))[:12]}) but the model {checkpoint.model_id!r} is for "
            f"{info.name!r} (URDF sha256 {info.urdf_sha256[:12]}); evaluate on a dataset of the "
            "model's robot")
    if list(robot.get("link_names", [])) != list(info.link_names):
        raise DatasetError(f"{dataset.root}: the dataset's links {robot.get('link_names')} differ "
                           f"from the model's {list(info.link_names)}")
    if list(robot.get("joint_names", [])) != list(info.joint_names):
        raise DatasetError(f"{dataset.root}: the dataset's joints {robot.get('joint_names')} differ "
                           f"from the model's {list(info.joint_names)}")


def load_robot_for(checkpoint: Checkpoint, dataset: Dataset | None = None,
                   robot: str | os.PathLike | None = None) -> RobotDescription:
    """The robot description (meshes, FK) of the checkpoint's robot.

    Loads ``robot`` if given, else the checkpoint's robot name as a preset, else the
    dataset's robot spec; raises CheckpointError unless its URDF sha256 and link names
    are the checkpoint's.
    """
    from rndf.assets import PRESETS

    info = checkpoint.robot
    if robot is not None:
        spec = os.fspath(robot)
    elif info.name in PRESETS:
        spec = info.name
    elif dataset is not None and dataset.manifest.get("robot", {}).get("spec"):
        spec = dataset.manifest["robot"]["spec"]
    else:
        raise CheckpointError(f"the model's robot {info.name!r} is not a preset; pass --robot "
                              "with the URDF it was trained on")
    description = RobotDescription.load(spec, geometry=info.geometry)
    if description.urdf_sha256 != info.urdf_sha256:
        raise CheckpointError(
            f"the robot {spec!r} loaded here has URDF sha256 {description.urdf_sha256[:12]}, but "
            f"the model {checkpoint.model_id!r} was trained on {info.urdf_sha256[:12]}; pass "
            "--robot with the model's URDF")
    if tuple(description.link_names) != tuple(info.link_names):
        raise CheckpointError(f"the robot {spec!r} has links {list(description.link_names)}, the "
                              f"model has {list(info.link_names)}")
    return description
