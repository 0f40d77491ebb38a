"""ForwardKinematics: the served poses are pytorch-kinematics' of the model's own URDF, the
geometric Jacobians are the derivatives of those poses, bad requests name their field."""

from __future__ import annotations

import asyncio
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from rndf.checkpoint import load_checkpoint
from rndf.robot import RobotDescription, _build_chain
from rndf_client import AsyncDistanceClient, DistanceClient, InvalidArgument
from rndf_server.app import run_server
from rndf_server.config import ServerConfig
from rndf_server.kinematics import ModelKinematics

BUNDLED = Path(__file__).resolve().parents[2] / "rndf" / "models" / "iiwa-rndf-k64.safetensors"


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    directory = tmp_path_factory.mktemp("fk-models")
    shutil.copy(BUNDLED, directory / BUNDLED.name)
    config = ServerConfig(address="127.0.0.1:0", model_dir=directory, torch_threads=1)
    with run_server(config) as server:
        yield server, load_checkpoint(BUNDLED).robot


def _reference_poses(urdf_text: str, link_names, q: np.ndarray) -> np.ndarray:
    chain = _build_chain(urdf_text).to(dtype=torch.float64)
    frames = chain.forward_kinematics(torch.from_numpy(q.astype(np.float64)))
    return torch.stack([frames[n].get_matrix() for n in link_names], dim=1).numpy()


def _finite_difference_jacobian(poses_of, q: np.ndarray, step: float = 1e-6) -> np.ndarray:
    """(B, L, 6, m) from central differences of poses_of(q) (B, L, 4, 4), float64."""
    m = q.shape[1]
    base = poses_of(q)
    out = np.zeros(base.shape[:2] + (6, m))
    for j in range(m):
        dq = np.zeros_like(q)
        dq[:, j] = step
        plus, minus = poses_of(q + dq), poses_of(q - dq)
        out[..., :3, j] = (plus[..., :3, 3] - minus[..., :3, 3]) / (2 * step)
        dR = (plus[..., :3, :3] - minus[..., :3, :3]) / (2 * step)  # (B, L, 3, 3)
        omega = dR @ np.swapaxes(base[..., :3, :3], -1, -2)  # skew-symmetric [w]x
        out[..., 3:, j] = np.stack([omega[..., 2, 1], omega[..., 0, 2], omega[..., 1, 0]], -1)
    return out


def test_served_poses_and_jacobians_match_the_models_urdf(served):
    server, robot = served
    rng = np.random.default_rng(0)
    limits = np.array(robot.joint_limits)
    q = rng.uniform(limits[:, 0], limits[:, 1], (4, len(robot.joint_names))).astype(np.float32)
    with DistanceClient(server.address, timeout=30) as client:
        result = client.forward_kinematics(q, jacobian=True)
        single = client.forward_kinematics(q[0])
    L, m = len(robot.link_names), len(robot.joint_names)
    assert result.link_poses.shape == (4, L, 4, 4) and result.jacobian.shape == (4, L, 6, m)
    assert result.model_id == "iiwa-rndf-k64" and single.jacobian is None
    want = _reference_poses(robot.urdf_text, robot.link_names, q)
    np.testing.assert_allclose(result.link_poses, want, atol=2e-6, rtol=0)
    np.testing.assert_allclose(single.link_poses, want[0], atol=2e-6, rtol=0)
    fd = _finite_difference_jacobian(
        lambda x: _reference_poses(robot.urdf_text, robot.link_names, x), q.astype(np.float64)
    )
    np.testing.assert_allclose(result.jacobian, fd, atol=1e-5, rtol=0)
    # the base link does not move; link 7's last column is its own axis of rotation
    assert np.all(result.jacobian[:, 0] == 0)
    np.testing.assert_allclose(
        result.jacobian[:, 7, 3:, 6], result.link_poses[:, 7, :3, 2], atol=1e-6
    )


def test_async_client_and_bad_requests_name_the_field(served):
    server, robot = served
    m = len(robot.joint_names)

    async def run():
        async with AsyncDistanceClient(server.address, timeout=30) as client:
            return await client.forward_kinematics(np.zeros((2, m)), jacobian=True)

    answer = asyncio.run(run())
    assert answer.link_poses.shape == (2, len(robot.link_names), 4, 4)
    with DistanceClient(server.address, timeout=30) as client:
        wrong_width = r"^INVALID_ARGUMENT: q: expected shape \[B, 7\], got \[2, 23\].*lbr_iiwa_joint_1"
        with pytest.raises(InvalidArgument, match=wrong_width):
            client.forward_kinematics(np.zeros((2, 23)))
        with pytest.raises(ValueError, match="q: every value must be finite"):
            client.forward_kinematics(np.full(m, np.nan))
        empty = client.forward_kinematics(np.zeros((0, m)), jacobian=True)
        assert empty.link_poses.shape == (0, len(robot.link_names), 4, 4)


def test_tree_kinematics_of_the_arm_with_the_hand():
    """The composite robot: hand links move with the arm's joints through the mount."""
    robot = RobotDescription.load("iiwa-allegro")
    kinematics = ModelKinematics(robot.urdf_text, robot.joint_names, robot.link_names)
    rng = np.random.default_rng(1)
    q = rng.uniform(robot.joint_limits[:, 0], robot.joint_limits[:, 1], (2, robot.n_joints))
    poses = kinematics.poses(q)
    import torch

    from rndf.kinematics import KinematicTree  # the composite's walk of the same URDF, torch float64

    tree = KinematicTree.from_urdf(robot.urdf_text, robot.joint_names, robot.link_names)
    tree = tree.to(dtype=torch.float64, device="cpu")
    np.testing.assert_allclose(poses, tree.forward(torch.from_numpy(q)).poses.numpy(), atol=1e-12)
    # pytorch-kinematics keeps the URDF's origins in float32
    np.testing.assert_allclose(poses, robot.forward_kinematics(q).numpy(), atol=1e-6)
    jacobian = kinematics.jacobians(q)
    fd = _finite_difference_jacobian(kinematics.poses, q)
    np.testing.assert_allclose(jacobian, fd, atol=1e-6, rtol=0)
    index_tip = robot.link_names.index("link_3.0_tip")
    columns = np.flatnonzero(np.abs(jacobian[:, index_tip]).max(axis=(0, 1)) > 0)
    assert list(columns) == [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]  # the arm's 7 and the index finger's 4
