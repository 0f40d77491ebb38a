"""The Allegro hand cut into chains and the iiwa carrying it (rndf.arm_hand, rndf.assembly):
every chain at its mount reproduces the whole hand's kinematics and meshes, the system URDF
puts the hand on the flange, and the shipped URDFs are what the generator writes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rndf.arm_hand import ARM_MOUNT_LINK, HAND_CHAINS, default_mount, generated_urdfs, hand_chain_mounts
from rndf.assembly import format_origin, matrix_to_xyz_rpy
from rndf.assets import ROBOTS_DIR, resolve_preset
from rndf.meshes import origin_matrix
from rndf.robot import RobotDescription


@pytest.fixture(scope="module")
def chain_models():
    return {name: RobotDescription.load(name) for name in ("allegro-palm", "allegro-finger", "allegro-thumb")}


def test_the_shipped_urdfs_are_what_the_generator_writes():
    files = generated_urdfs(resolve_preset("iiwa").urdf_path, resolve_preset("allegro").urdf_path)
    assert sorted(files) == sorted(p.name for p in ROBOTS_DIR.glob("*.urdf"))
    for name, text in files.items():
        assert (ROBOTS_DIR / name).read_text() == text, f"run python scripts/generate_robot_urdfs.py ({name})"


def test_every_chain_at_its_mount_is_the_hands_kinematics_and_meshes(allegro, chain_models):
    mounts = hand_chain_mounts(resolve_preset("allegro").urdf_path.read_text())
    rng = np.random.default_rng(0)
    q = rng.uniform(allegro.joint_limits[:, 0], allegro.joint_limits[:, 1], size=(5, allegro.n_joints))
    hand_poses = allegro.forward_kinematics(q)  # (B, 21, 4, 4) in the hand frame
    for chain in HAND_CHAINS:
        model = chain_models[chain.model]
        assert model.n_joints == len(chain.joints) and model.n_links == len(chain.links)
        columns = [allegro.joint_names.index(j) for j in chain.joints]
        poses = torch.as_tensor(mounts[chain.name]) @ model.forward_kinematics(q[:, columns])
        for i, link in enumerate(chain.links):
            want = hand_poses[:, allegro.link_names.index(link)]
            assert float((poses[:, i] - want).abs().max()) < 1e-7, (chain.name, link)  # float32 origins
            mine, theirs = model.meshes[i], allegro.meshes[allegro.link_names.index(link)]
            assert np.array_equal(mine.vertices, theirs.vertices) and np.array_equal(mine.faces, theirs.faces)


def test_index_middle_and_ring_are_one_chain_at_three_mounts():
    fingers = [c for c in HAND_CHAINS if c.model == "allegro-finger"]
    assert [c.name for c in fingers] == ["index", "middle", "ring"]
    mounts = hand_chain_mounts(resolve_preset("allegro").urdf_path.read_text())
    assert len({tuple(np.round(mounts[c.name][:3, 3], 6)) for c in fingers}) == 3  # three places


def test_the_system_urdf_hangs_the_hand_from_the_flange(iiwa, allegro):
    system = RobotDescription.load("iiwa-allegro")
    assert system.joint_names == iiwa.joint_names + allegro.joint_names
    assert system.link_names == iiwa.link_names + allegro.link_names
    assert system.geometry == "collision"  # the hand's collision geometry there is its visual meshes
    for name in allegro.link_names:
        mine = system.meshes[system.link_names.index(name)]
        assert np.array_equal(mine.vertices, allegro.meshes[allegro.link_names.index(name)].vertices)
    rng = np.random.default_rng(1)
    q = rng.uniform(system.joint_limits[:, 0], system.joint_limits[:, 1], size=(4, system.n_joints))
    poses = system.forward_kinematics(q)
    flange = iiwa.forward_kinematics(q[:, :7])[:, iiwa.link_names.index(ARM_MOUNT_LINK)]
    hand = allegro.forward_kinematics(q[:, 7:])
    want = flange[:, None] @ torch.as_tensor(default_mount()) @ hand
    assert float((poses[:, 8:] - want).abs().max()) < 1e-6
    # the palm's base face on the flange face: the palm mesh's lowest point is 45 mm above link 7
    palm = system.meshes[8]
    assert palm.vertices[:, 2].min() + default_mount()[2, 3] == pytest.approx(0.045, abs=1e-4)


@pytest.mark.parametrize("rpy", [(0.3, -1.2, 2.0), (np.pi, 0.1, -0.2), (0.0, -1.65806278845, -1.5707963259),
                                 (0.2, np.pi / 2, 0.4), (-np.pi, 0.0, 0.0)])
def test_origins_round_trip(rpy):
    matrix = origin_matrix([0.1, -0.2, 0.3], list(rpy))
    xyz, angles = matrix_to_xyz_rpy(matrix)
    assert np.allclose(origin_matrix(xyz, angles), matrix, atol=1e-12)
    attributes = format_origin(matrix)
    again = origin_matrix(*[[float(v) for v in attributes[key].split()] for key in ("xyz", "rpy")])
    assert np.allclose(again, matrix, atol=1e-10)
    assert format_origin(again) == attributes  # written, read and written again: the same text


def test_pybullet_loads_the_system_urdf_with_the_same_kinematics():
    from rndf_training.reference_checks import pybullet_link_poses

    system = RobotDescription.load("iiwa-allegro")
    rng = np.random.default_rng(2)
    q = rng.uniform(system.joint_limits[:, 0], system.joint_limits[:, 1], size=(3, system.n_joints))
    theirs = pybullet_link_poses(system, q)  # from a copy with absolute mesh paths
    assert np.abs(theirs - system.forward_kinematics(q).numpy()).max() < 1e-5
