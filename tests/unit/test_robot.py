"""Robot descriptions: presets, URDF loading, mesh checks, forward kinematics."""

from __future__ import annotations

import logging
import textwrap

import numpy as np
import pytest
import torch
import trimesh

import rndf.robot as robot_module
from rndf.assets import RobotAssetError
from rndf.robot import RobotDescription
from rndf_training.reference_checks import check_fk

IIWA_LIMITS = [2.967, 2.094, 2.967, 2.094, 2.967, 2.094, 3.054]


def test_iiwa_preset(iiwa):
    assert iiwa.n_joints == 7
    assert iiwa.link_names == tuple(f"lbr_iiwa_link_{i}" for i in range(8))
    np.testing.assert_allclose(iiwa.joint_limits[:, 1], IIWA_LIMITS, atol=1e-3)
    np.testing.assert_allclose(iiwa.joint_limits[:, 0], -np.array(IIWA_LIMITS), atol=1e-3)
    assert all(len(m.faces) > 1000 for m in iiwa.meshes)


def test_allegro_preset(allegro):
    assert allegro.n_joints == 16
    assert "palm_link" in allegro.link_names
    assert allegro.geometry == "visual"  # its collision geometry is boxes and spheres
    assert all(m.watertight for m in allegro.meshes)


def test_mesh_problems_are_reported_once_and_briefly(iiwa, caplog, monkeypatch):
    link7 = iiwa.meshes[7]
    assert not link7.watertight and link7.n_bodies == 3
    assert "3 separate bodies" in " ".join(link7.problems())
    monkeypatch.setattr(robot_module, "_REPORTED_MESH_PROBLEMS", set())  # as in a new process
    with caplog.at_level(logging.DEBUG, logger="rndf.robot"):
        RobotDescription.load("iiwa")
        RobotDescription.load("iiwa")  # loaded again: no second warning
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warnings == ["iiwa: 8 of 8 link meshes are not watertight (signs from a winding number), "
                        "1 of 8 have several bodies; details with -v (DEBUG)"]
    details = [r.getMessage() for r in caplog.records
               if r.levelno == logging.DEBUG and "problems" in r.getMessage()]
    assert len(details) == 2 and "lbr_iiwa_link_7: not watertight" in details[0]
    assert "3 separate bodies" in details[0]
    report = {row["link"]: row for row in iiwa.mesh_report()}
    assert report["lbr_iiwa_link_7"]["bodies"] == 3


def test_unknown_preset_lists_presets():
    with pytest.raises(RobotAssetError, match=r"unknown robot preset 'ur5'.*allegro, allegro-finger, .*iiwa"):
        RobotDescription.load("ur5")


def _write_urdf(tmp_path, mesh_filename: str) -> str:
    urdf = textwrap.dedent(f"""\
        <robot name="two_link">
          <link name="base"><collision><geometry><box size="0.2 0.2 0.1"/></geometry></collision></link>
          <link name="arm">
            <collision>
              <origin xyz="0 0 0.25" rpy="0 0 0"/>
              <geometry><mesh filename="{mesh_filename}" scale="1 1 2"/></geometry>
            </collision>
          </link>
          <joint name="j1" type="revolute">
            <parent link="base"/><child link="arm"/><origin xyz="0 0 0.05"/>
            <axis xyz="0 0 1"/><limit lower="-1.5" upper="1.5" effort="1" velocity="1"/>
          </joint>
        </robot>""")
    path = tmp_path / "robot.urdf"
    path.write_text(urdf)
    return str(path)


def test_urdf_with_primitives_scale_and_origin(tmp_path):
    trimesh.creation.box(extents=(0.1, 0.1, 0.2)).export(tmp_path / "arm.stl")
    robot = RobotDescription.load(_write_urdf(tmp_path, "arm.stl"))
    assert robot.joint_names == ("j1",) and robot.link_names == ("base", "arm")
    np.testing.assert_allclose(robot.joint_limits, [[-1.5, 1.5]])
    lower, upper = robot.meshes[1].bounds
    np.testing.assert_allclose(lower, [-0.05, -0.05, 0.05], atol=1e-9)  # scaled z by 2, moved up
    np.testing.assert_allclose(upper, [0.05, 0.05, 0.45], atol=1e-9)


def test_package_uri_is_mapped(tmp_path):
    (tmp_path / "pkg" / "my_robot" / "meshes").mkdir(parents=True)
    trimesh.creation.box(extents=(0.1, 0.1, 0.2)).export(tmp_path / "pkg/my_robot/meshes/arm.stl")
    urdf = _write_urdf(tmp_path, "package://my_robot/meshes/arm.stl")
    with pytest.raises(RobotAssetError, match=r"package 'my_robot'.*package map"):
        RobotDescription.load(urdf)
    robot = RobotDescription.load(urdf, package_map={"my_robot": tmp_path / "pkg"})
    assert robot.n_links == 2


def test_missing_mesh_names_the_file(tmp_path):
    with pytest.raises(RobotAssetError, match=r"mesh file not found: .*nothing_here\.stl"):
        RobotDescription.load(_write_urdf(tmp_path, "nothing_here.stl"))


def test_missing_urdf_and_bad_xml(tmp_path):
    with pytest.raises(RobotAssetError, match="URDF file not found"):
        RobotDescription.load(tmp_path / "absent.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'>")
    with pytest.raises(RobotAssetError, match="cannot parse"):
        RobotDescription.load(bad)


def test_fk_shapes_dtypes_and_bad_input(iiwa):
    q = torch.zeros(5, 7, dtype=torch.float32)
    T = iiwa.forward_kinematics(q)
    assert T.shape == (5, 8, 4, 4) and T.dtype == torch.float32
    assert iiwa.forward_kinematics(torch.zeros(0, 7, dtype=torch.float64)).shape == (0, 8, 4, 4)
    T64 = iiwa.forward_kinematics(np.random.default_rng(0).uniform(-1, 1, (4, 7)))
    assert T64.dtype == torch.float64
    with pytest.raises(ValueError, match=r"q must have shape \(B, 7\)"):
        iiwa.forward_kinematics(torch.zeros(3, 6))
    bad = torch.zeros(2, 7)
    bad[1, 3] = float("nan")
    with pytest.raises(ValueError, match="q contains NaN or infinite"):
        iiwa.forward_kinematics(bad)


def test_fk_float32_matches_float64(iiwa):
    q = torch.from_numpy(iiwa.sample_q(200, np.random.default_rng(1)))
    T64 = iiwa.forward_kinematics(q)
    T32 = iiwa.forward_kinematics(q.float())
    assert (T32.double() - T64).abs().max() < 1e-5


def test_fk_matches_pybullet(iiwa):
    result = check_fk(iiwa, 1000, np.random.default_rng(2))
    assert result["max_position_error_m"] < 1e-6, result
    assert result["max_rotation_entry_error"] < 1e-6, result


def test_fk_matches_pybullet_allegro(allegro):
    result = check_fk(allegro, 200, np.random.default_rng(3))
    assert result["passed"], result


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_fk_on_cuda(iiwa):
    q = torch.from_numpy(iiwa.sample_q(64, np.random.default_rng(4)))
    T_cpu = iiwa.forward_kinematics(q)
    T_gpu = iiwa.forward_kinematics(q.cuda())
    assert T_gpu.is_cuda and (T_gpu.cpu() - T_cpu).abs().max() < 1e-9


def test_sample_q_expands_limits(iiwa):
    q = iiwa.sample_q(20000, np.random.default_rng(5), limit_expansion=0.05)
    lower, upper = iiwa.joint_limits.T
    pad = 0.025 * (upper - lower)
    assert (q >= lower - pad).all() and (q <= upper + pad).all()
    assert (q < lower).any() and (q > upper).any()
