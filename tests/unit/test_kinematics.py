"""rndf.kinematics against pytorch-kinematics (rndf.robot) and finite differences."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from rndf.kinematics import KinematicTree
from rndf.robot import RobotDescription

PRESETS = ("iiwa", "allegro-thumb", "allegro-palm", "iiwa-allegro")  # the finger is the thumb's kind


@functools.lru_cache(maxsize=8)
def _robot(preset: str) -> RobotDescription:
    return RobotDescription.load(preset)


def _random_q(robot: RobotDescription, rows: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    lower, upper = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    return torch.as_tensor(rng.uniform(lower, upper, size=(rows, robot.n_joints)))


@pytest.mark.parametrize("preset", PRESETS)
def test_every_link_pose_matches_pytorch_kinematics(preset):
    """The whole tree (the iiwa-allegro has five branches under the flange; axes along -x, y, z)."""
    robot = _robot(preset)
    tree = KinematicTree.from_urdf(robot.urdf_text, robot.joint_names, robot.link_names)
    tree = tree.to(dtype=torch.float64, device="cpu")
    q = _random_q(robot, 5)
    got = tree.forward(q).poses
    want = robot.forward_kinematics(q)  # (B, L, 4, 4)
    assert got.shape == want.shape
    assert float((got - want).abs().max()) < 1e-6  # pytorch-kinematics rounds in float32


@pytest.mark.parametrize("preset", ["iiwa", "iiwa-allegro"])
def test_point_and_geometric_jacobians_match_finite_differences(preset):
    robot = _robot(preset)
    tree = KinematicTree.from_urdf(robot.urdf_text, robot.joint_names, robot.link_names).to(
        dtype=torch.float64, device="cpu")
    q = _random_q(robot, 4, seed=1)
    fk = tree.forward(q)
    link = torch.arange(4) % len(robot.link_names) + len(robot.link_names) - 4  # a link per row
    rows = torch.arange(4)
    pose = fk.poses[rows, link]  # (4, 4, 4)
    local = torch.tensor([0.01, -0.02, 0.03, 1.0], dtype=q.dtype)
    point = (pose @ local)[:, :3]
    jacobian = tree.point_jacobian(fk, point, link)  # (4, 3, m)
    eps = 1e-6
    for j in range(robot.n_joints):
        step = torch.zeros_like(q)
        step[:, j] = eps
        moved = [(tree.forward(q + sign * step).poses[rows, link] @ local)[:, :3] for sign in (1, -1)]
        assert torch.allclose(jacobian[:, :, j], (moved[0] - moved[1]) / (2 * eps), atol=1e-8)
    last = len(robot.link_names) - 1
    full = tree.geometric_jacobian(fk, fk.poses[:, last, :3, 3], last)  # (4, 6, m)
    for j in range(robot.n_joints):
        step = torch.zeros_like(q)
        step[:, j] = eps
        plus, minus = (tree.forward(q + sign * step).poses[:, last, :3, :3] for sign in (1, -1))
        spin = (plus - minus) / (2 * eps) @ fk.poses[:, last, :3, :3].transpose(1, 2)  # [w]x
        angular = torch.stack([spin[:, 2, 1], spin[:, 0, 2], spin[:, 1, 0]], dim=1)
        assert torch.allclose(full[:, 3:, j], angular, atol=1e-8)


def test_a_joint_that_moves_no_requested_link_has_zero_columns():
    robot = _robot("iiwa")
    tree = KinematicTree.from_urdf(robot.urdf_text, robot.joint_names, ["lbr_iiwa_link_3"])
    assert tree.ancestors.tolist() == [[True, True, True, False, False, False, False]]
    with pytest.raises(ValueError, match=r"q is torch\.float32 on cpu, the kinematics torch\.float64"):
        tree.forward(_random_q(robot, 2).float())
    fk = tree.to(dtype=torch.float32, device="cpu").forward(_random_q(robot, 2).float())
    tree = tree.to(dtype=torch.float32, device="cpu")
    jacobian = tree.point_jacobian(fk, fk.poses[:, 0, :3, 3] + 0.1, 0)
    assert float(jacobian[:, :, 3:].abs().max()) == 0.0


def test_bad_trees_are_refused_naming_the_fault():
    robot = _robot("iiwa")
    with pytest.raises(ValueError, match="'nowhere' is not a link"):
        KinematicTree.from_urdf(robot.urdf_text, robot.joint_names, ["nowhere"])
    with pytest.raises(ValueError, match=r"moves link .* but is not one of q.s columns"):
        KinematicTree.from_urdf(robot.urdf_text, robot.joint_names[:3], ["lbr_iiwa_link_7"])
    tree = KinematicTree.from_urdf(robot.urdf_text)
    assert tree.joint_names == robot.joint_names and tree.link_names == robot.link_names
    with pytest.raises(ValueError, match=r"q must be \(k, 7\)"):
        tree.forward(torch.zeros(2, 6, dtype=torch.float64))
