"""The exact backend: the planner's questions answered from the robot's meshes, not the model.

Distances are the ground-truth generator's (``rndf_training.ground_truth``: exact distance to
each link mesh by libigl's AABB tree, sign by winding number) for the ``iiwa-allegro``
robot description (rndf/robots/iiwa_allegro.urdf, the hand's visual meshes); kinematics are
the server's own (``rndf_server.kinematics``, pytorch-kinematics on the same URDF).
Gradients dd/dq are forward finite differences (step 1e-4 rad) of each link's distance to
its closest point. This module imports torch (through rndf); the service path never imports
it.
"""

from __future__ import annotations

import logging

import numpy as np

from rndf_grasp.backend import MODEL_ID, Closest, split_closest

__all__ = ["ExactBackend"]

logger = logging.getLogger(__name__)

FD_STEP = 1e-4  # rad


class ExactBackend:
    """Exact link distances of the ``iiwa-allegro`` robot, finite-difference gradients."""

    name = "exact"

    def __init__(self, robot: str = MODEL_ID) -> None:
        from rndf.robot import RobotDescription
        from rndf_server.kinematics import ModelKinematics
        from rndf_training.ground_truth import LinkDistanceField

        self.robot = RobotDescription.load(robot)
        self.joint_names = self.robot.joint_names
        self.link_names = self.robot.link_names
        self.lower, self.upper = self.robot.joint_limits[:, 0], self.robot.joint_limits[:, 1]
        self._kinematics = ModelKinematics(self.robot.urdf_text, self.joint_names, self.link_names)
        self.fields = [LinkDistanceField(mesh) for mesh in self.robot.meshes]
        self.calls = 0

    def close(self) -> None:
        pass

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        poses, jac = self.kinematics_batch(np.asarray(q)[None])
        return poses[0], jac[0]

    def kinematics_batch(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = np.asarray(q, np.float64)
        return self._kinematics.poses(q), self._kinematics.jacobians(q)

    def poses(self, q: np.ndarray) -> np.ndarray:
        """q (B, m) -> link poses (B, L, 4, 4)."""
        return self._kinematics.poses(np.asarray(q, np.float64))

    def link_distances(self, poses: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Link poses (L, 4, 4) and points (N, 3) base frame -> signed distances (N, L)."""
        out = np.empty((len(points), len(self.fields)))
        for link, field in enumerate(self.fields):
            R, t = poses[link, :3, :3], poses[link, :3, 3]
            out[:, link] = field.signed_distance((points - t) @ R)  # R^T (p - t), row-wise
        return out

    def closest(self, q: np.ndarray, clouds: list[np.ndarray]) -> list[Closest]:
        q = np.asarray(q, np.float64)
        m, n_links = len(q), len(self.fields)
        sizes = [len(c) for c in clouds]
        points = np.concatenate([np.asarray(c, np.float64).reshape(-1, 3) for c in clouds])
        self.calls += 1
        poses = self.poses(q[None])[0]
        offsets = np.cumsum([0, *sizes[:-1]])
        d = self.link_distances(poses, points) if len(points) else np.zeros((0, n_links))  # (N, L)
        per_cloud = split_closest(d, sizes)
        # forward differences: each link's distance to its closest point of every cloud at
        # q + h e_j, one query per link for all clouds
        shifted = self.poses(q[None] + FD_STEP * np.eye(m))  # (m, L, 4, 4)
        filled = [k for k in range(len(clouds)) if sizes[k]]
        targets = np.stack([points[offsets[k] + per_cloud[k][1]] for k in filled], axis=1)  # (L, K, 3)
        values = np.stack([per_cloud[k][0] for k in filled], axis=1)  # (L, K)
        jac = np.zeros((n_links, len(filled), m))
        for link, field in enumerate(self.fields):
            R, t = shifted[:, link, :3, :3], shifted[:, link, :3, 3]  # (m, 3, 3), (m, 3)
            local = np.einsum("jba,jkb->jka", R, targets[link][None] - t[:, None])  # (m, K, 3) link frame
            moved = field.signed_distance(local.reshape(-1, 3)).reshape(m, len(filled))
            jac[link] = ((moved - values[link]) / FD_STEP).T  # (K, m)
        out = []
        for k, (value, index) in enumerate(per_cloud):
            block = jac[:, filled.index(k)] if sizes[k] else np.zeros((n_links, m))
            out.append(Closest(value, index, block))
        return out
