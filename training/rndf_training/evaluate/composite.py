"""Evaluating a composite model (``rndf.composite``, ``<id>.composite.json``) like a checkpoint:
against exact ground truth of the whole system (a dataset of its robot preset, e.g.
``rndf-train data --robot iiwa-allegro``).

A composite records no URDF hash of the system: it is checked against the dataset's robot by
its names (joints and links in the same order) and by its kinematics (its link poses against
the preset's forward kinematics at seeded configurations, within 1e-5 m and rad); once they
agree it takes that robot's description for the ground truth. Its figures are recorded in the
description's ``evaluation`` (``--record``), which the server reports.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from rndf.checkpoint import CheckpointError, RobotInfo
from rndf.composite import COMPOSITE_SUFFIX, CompositeModel, load_composite
from rndf.networks import DistanceJacobian
from rndf.robot import RobotDescription
from rndf_training.dataset import Dataset, DatasetError

__all__ = ["CompositeCheckpoint", "CompositeNetwork", "is_composite", "load_composite_for_eval",
           "record_composite_evaluation"]

KINEMATICS_TOLERANCE = 1e-5  # m (and rotation matrix entries)


def is_composite(path: str | os.PathLike[str]) -> bool:
    return os.fspath(path).endswith(COMPOSITE_SUFFIX)


class CompositeNetwork(nn.Module):
    """The composite as the evaluation's network: ``network(q, p) -> d`` (no autograd: the
    Jacobian comes from ``distance_and_jacobian``)."""

    def __init__(self, composite: CompositeModel) -> None:
        super().__init__()
        self.composite = composite
        self.n_links = composite.n_links
        # the evaluation reads the compute dtype from the first parameter
        self._dtype = nn.Parameter(torch.zeros(0, dtype=composite.dtype, device=composite.device),
                                   requires_grad=False)

    def forward(self, q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        return self.composite.distance(q, p)

    def distance_and_jacobian(self, q: torch.Tensor, p: torch.Tensor, *, wrt_q: bool = True,
                              wrt_p: bool = False) -> DistanceJacobian:
        return self.composite.distance_and_jacobian(q, p, wrt_q=wrt_q, wrt_p=wrt_p)

    def parameter_count(self) -> int:
        """Weights of the distinct networks (one finger model serving three fingers counts once)."""
        seen: dict[int, int] = {}
        for part in self.composite.parts:
            network = part.checkpoint.network
            seen[id(network)] = sum(t.numel() for t in network.parameters())
        return sum(seen.values())


@dataclass(frozen=True)
class _CompositeConfig:
    parts: tuple[tuple[str, dict[str, Any]], ...]

    arch = "composite"
    k = None

    def to_dict(self) -> dict[str, Any]:
        return {"arch": "composite", "parts": {name: config for name, config in self.parts}}


@dataclass(eq=False)
class CompositeCheckpoint:
    """What the evaluation reads of a checkpoint, for a composite."""

    composite: CompositeModel
    network: CompositeNetwork
    robot: RobotInfo
    model_id: str
    model_version: str
    path: Path
    dataset: dict[str, Any] = field(default_factory=dict)

    @property
    def config(self) -> _CompositeConfig:
        return _CompositeConfig(tuple((part.name, part.checkpoint.config.to_dict())
                                      for part in self.composite.parts))


def load_composite_for_eval(path: str | os.PathLike[str], dataset: Dataset,
                            device: torch.device) -> CompositeCheckpoint:
    """Load the composite and check it against the dataset's robot (names, then kinematics)."""
    composite = load_composite(path, device=device, dtype=torch.float32)
    robot = dataset.manifest.get("robot", {})
    names = (("joint_names", composite.robot.joint_names), ("link_names", composite.robot.link_names))
    for what, mine in names:
        if list(robot.get(what, [])) != list(mine):
            label = what.replace("_", " ")
            raise DatasetError(f"{dataset.root}: the dataset's {label} {robot.get(what)} differ from the "
                               f"composite's {list(mine)}")
    spec = robot.get("spec")
    if not spec:
        raise DatasetError(f"{dataset.root}: the manifest names no robot to load for the ground truth")
    description = RobotDescription.load(spec, geometry=robot.get("geometry"))
    if description.urdf_sha256 != robot.get("urdf_sha256"):
        raise DatasetError(f"{dataset.root} was made from another version of {spec!r} (URDF sha256 "
                           f"{str(robot.get('urdf_sha256'))[:12]}, here {description.urdf_sha256[:12]})")
    rng = np.random.default_rng(0)
    limits = description.joint_limits
    q = torch.as_tensor(rng.uniform(limits[:, 0], limits[:, 1], size=(64, description.n_joints)))
    theirs = description.forward_kinematics(q)
    mine = load_composite(path, dtype=torch.float64).link_poses(q)
    worst = float((mine - theirs).abs().max())
    if worst > KINEMATICS_TOLERANCE:
        raise CheckpointError(f"the composite's link poses differ from {spec!r}'s by up to {worst:.3g} "
                              "(m, or rotation entries): it is not the robot the dataset was made for "
                              "(another mount?)")
    info = RobotInfo(name=description.name, joint_names=composite.robot.joint_names,
                     joint_limits=composite.robot.joint_limits, link_names=composite.robot.link_names,
                     urdf_sha256=description.urdf_sha256, urdf_text=description.urdf_text,
                     geometry=description.geometry)
    return CompositeCheckpoint(composite, CompositeNetwork(composite).eval(), info, composite.model_id,
                               composite.model_version, Path(path))


def record_composite_evaluation(path: str | os.PathLike[str], evaluation: dict[str, Any]) -> None:
    """Replace the ``evaluation`` record of a composite description (atomically)."""
    path = Path(path)
    data = json.loads(path.read_text())
    data["evaluation"] = evaluation
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(temporary, path)
