"""Link poses from joint values in numpy, for culling: the URDF's joint tree walked once per
call with batched 4x4 products (tens of microseconds for one configuration, where the
pytorch-kinematics chain takes about a millisecond).

    poses = ChainPoses(urdf_text, joint_names, link_names)
    T = poses(q)        # q (B, m) -> T_base_link (B, L, 4, 4) float64

Supports fixed, revolute, continuous and prismatic joints (what the served models have);
``rndf.robot.RobotDescription.forward_kinematics`` is the reference in the tests.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["ChainPoses"]


def _origin(origin: object) -> np.ndarray:
    """The 4x4 transform of a URDF origin (xyz, rpy: fixed-axis roll, pitch, yaw)."""
    xyz = np.zeros(3) if origin is None or origin.xyz is None else np.asarray(origin.xyz, float)
    rpy = np.zeros(3) if origin is None or origin.rpy is None else np.asarray(origin.rpy, float)
    (cr, cp, cy), (sr, sp, sy) = np.cos(rpy), np.sin(rpy)
    transform = np.eye(4)
    transform[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    transform[:3, 3] = xyz
    return transform


class ChainPoses:
    """Poses of ``link_names`` in the root link's frame for q whose columns are ``joint_names``."""

    def __init__(self, urdf_text: str, joint_names: Sequence[str], link_names: Sequence[str]) -> None:
        from pytorch_kinematics.urdf_parser_py.urdf import URDF

        urdf = URDF.from_xml_string(urdf_text)
        children = {j.child for j in urdf.joints}
        roots = [link.name for link in urdf.links if link.name not in children]
        if len(roots) != 1:
            raise ValueError(f"the URDF must have one root link, found {roots}")
        column = {name: i for i, name in enumerate(joint_names)}
        by_parent: dict[str, list] = {}
        for joint in urdf.joints:
            by_parent.setdefault(joint.parent, []).append(joint)
        # (parent slot, origin 4x4, kind, axis (3,), q column) in an order where parents come first
        self._steps: list[tuple[int, np.ndarray, str, np.ndarray, int]] = []
        slot = {roots[0]: 0}
        stack = [roots[0]]
        while stack:
            parent = stack.pop()
            for joint in by_parent.get(parent, []):
                kind = joint.type if joint.type in ("revolute", "continuous", "prismatic") else "fixed"
                axis = np.asarray(joint.axis if joint.axis is not None else (1.0, 0.0, 0.0), float)
                if kind != "fixed":
                    axis = axis / np.linalg.norm(axis)
                    if joint.name not in column:
                        raise ValueError(f"joint {joint.name!r} moves but is not among the model's joints")
                step = (slot[parent], _origin(joint.origin), kind, axis, column.get(joint.name, -1))
                self._steps.append(step)
                slot[joint.child] = len(slot)
                stack.append(joint.child)
        missing = [name for name in link_names if name not in slot]
        if missing:
            raise ValueError(f"links {missing} are not in the URDF's tree")
        self._link_slots = np.array([slot[name] for name in link_names])
        self.n_slots = len(slot)

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """q (B, m) -> T_base_link (B, L, 4, 4) float64."""
        q = np.asarray(q, dtype=np.float64)
        n = q.shape[0]
        frames = np.empty((self.n_slots, n, 4, 4))
        frames[0] = np.eye(4)
        for i, (parent, origin, kind, axis, col) in enumerate(self._steps, start=1):
            pose = frames[parent] @ origin  # (B, 4, 4)
            if kind in ("revolute", "continuous"):
                theta = q[:, col]
                k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
                s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
                motion = np.eye(3) + s * k + (1 - c) * (k @ k)  # Rodrigues, (B, 3, 3)
                pose[:, :3, :3] = pose[:, :3, :3] @ motion
            elif kind == "prismatic":
                pose[:, :3, 3] += (pose[:, :3, :3] @ axis) * q[:, col, None]
            frames[i] = pose
        return frames[self._link_slots].transpose(1, 0, 2, 3)
