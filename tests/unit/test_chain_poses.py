"""chain_poses (numpy FK for culling) against pytorch-kinematics on a chain of every joint kind."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rndf_server.chain_poses import ChainPoses

URDF = """<?xml version="1.0"?>
<robot name="mixed">
  <link name="base"/><link name="a"/><link name="b"/><link name="c"/><link name="d"/><link name="e"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0.1 0 0.2" rpy="0.3 -0.2 0.5"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="j2" type="prismatic"><parent link="a"/><child link="b"/>
    <origin xyz="0 0.1 0.05" rpy="0 0.4 0"/><axis xyz="1 1 0"/>
    <limit lower="-0.5" upper="0.5" effort="1" velocity="1"/></joint>
  <joint name="fixed" type="fixed"><parent link="b"/><child link="c"/>
    <origin xyz="0 0 0.3" rpy="1.0 0 0"/></joint>
  <joint name="j3" type="continuous"><parent link="c"/><child link="d"/>
    <origin xyz="0.2 0 0"/><axis xyz="0 1 0"/></joint>
  <joint name="j4" type="revolute"><parent link="a"/><child link="e"/>
    <origin xyz="-0.1 0 0" rpy="0 0 -1"/><axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
</robot>
"""


def test_matches_pytorch_kinematics_for_every_joint_kind():
    import pytorch_kinematics as pk

    chain = pk.build_chain_from_urdf(URDF).to(dtype=torch.float64)
    joints = tuple(chain.get_joint_parameter_names())
    links = ("a", "b", "c", "d", "e")
    q = np.random.default_rng(0).uniform(-1, 1, (16, len(joints)))
    frames = chain.forward_kinematics(torch.from_numpy(q))
    want = torch.stack([frames[name].get_matrix() for name in links], dim=1).numpy()
    # pytorch-kinematics keeps the URDF's origins in float32: 1e-7 apart
    np.testing.assert_allclose(ChainPoses(URDF, joints, links)(q), want, atol=1e-6, rtol=0)


def test_refuses_what_it_cannot_place():
    with pytest.raises(ValueError, match="not in the URDF"):
        ChainPoses(URDF, ("j1", "j2", "j3", "j4"), ("a", "ghost"))
    with pytest.raises(ValueError, match="j4"):
        ChainPoses(URDF, ("j1", "j2", "j3"), ("a",))
