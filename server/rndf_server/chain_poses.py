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

from rndf.scene_cull import ChainProgram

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
        self.n_joints = len(joint_names)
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
        # the moving joints, (J,) in step order, for the batched motions of __call__
        moving = [step for step in self._steps if step[2] != "fixed"]
        self._moving_index = {}
        for i, step in enumerate(self._steps):
            if step[2] != "fixed":
                self._moving_index[i] = len(self._moving_index)
        self._columns = np.array([step[4] for step in moving], dtype=np.int64)
        self._axes = np.array([step[3] for step in moving]).reshape(-1, 3)
        self._revolute = np.array([step[2] != "prismatic" for step in moving], dtype=bool)
        self._k = np.array([[[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]] for a in self._axes])
        self._k = self._k.reshape(-1, 3, 3)
        self._k2 = self._k @ self._k
        self._origins_moving = np.array([step[1] for step in moving]).reshape(-1, 4, 4)

    def program(self) -> ChainProgram:
        """This walk as plain arrays, for the compiled culling (``rndf.scene_cull``)."""
        steps = self._steps
        return ChainProgram(
            n_joints=self.n_joints,
            parent=np.array([step[0] for step in steps], dtype=np.int64),
            origin=np.array([step[1] for step in steps]).reshape(-1, 4, 4),
            kind=tuple(step[2] for step in steps),
            axis=np.array([step[3] for step in steps]).reshape(-1, 3),
            column=np.array([step[4] for step in steps], dtype=np.int64),
            link_slot=self._link_slots.copy(),
        )

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """q (B, m) -> T_base_link (B, L, 4, 4) float64."""
        q = np.asarray(q, dtype=np.float64)
        n = q.shape[0]
        # every moving joint's motion at once: Rodrigues' rotations, (B, J, 3, 3)
        theta = q[:, self._columns]  # (B, J)
        s, c = np.sin(theta)[..., None, None], np.cos(theta)[..., None, None]
        rotation = np.eye(3) + s * self._k + (1 - c) * self._k2
        rotation = np.where(self._revolute[:, None, None], rotation, np.eye(3))
        local = np.zeros((n, len(self._columns), 4, 4))
        local[..., :3, :3] = rotation
        local[..., :3, 3] = self._axes * (theta * ~self._revolute)[..., None]  # prismatic travel
        local[..., 3, 3] = 1.0
        local = self._origins_moving @ local  # (B, J, 4, 4): origin, then the joint's motion
        frames = np.empty((self.n_slots, n, 4, 4))
        frames[0] = np.eye(4)
        for i, (parent, origin, kind, _, _) in enumerate(self._steps, start=1):
            if kind == "fixed":
                frames[i] = frames[parent] @ origin
            else:
                frames[i] = frames[parent] @ local[:, self._moving_index[i - 1]]
        return frames[self._link_slots].transpose(1, 0, 2, 3)
