"""The exact backend: the planner's questions answered from the robot's meshes, not the model.

Distances are the ground-truth generator's (``rndf_training.ground_truth``: exact distance to
each link mesh by libigl's AABB tree, sign by winding number) for the ``iiwa-allegro``
robot description (rndf/robots/iiwa_allegro.urdf, the hand's visual meshes); kinematics are
the server's own (``rndf_server.kinematics``, pytorch-kinematics on the same URDF).
Gradients dd/dq are forward finite differences (step 1e-4 rad) of each link's distance to
each point asked. This module imports torch (through rndf); the service path never
imports it.
"""

from __future__ import annotations

import logging

import numpy as np

from rndf_grasp.backend import MODEL_ID, Closest, closest_points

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

    def distances(self, q: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(N, L) exact signed distances of every point to every link at q."""
        self.calls += 1
        poses = self.poses(np.asarray(q, np.float64)[None])[0]
        return self.link_distances(poses, np.asarray(points, np.float64))

    def distances_batch(self, qs: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(B, N, L) for B configurations qs (B, m)."""
        self.calls += 1
        poses = self.poses(np.asarray(qs, np.float64).reshape(-1, len(self.joint_names)))
        return np.stack([self.link_distances(P, np.asarray(points, np.float64)) for P in poses])

    def point_jacobians(self, q: np.ndarray, points: np.ndarray, links: np.ndarray) -> np.ndarray:
        """(K, m) forward differences of link ``links[k]``'s distance to ``points[k]``."""
        self.calls += 1
        q = np.asarray(q, np.float64)
        points, links = np.asarray(points, np.float64), np.asarray(links)
        m = len(q)
        poses = self.poses(np.concatenate([q[None], q[None] + FD_STEP * np.eye(m)]))  # (1 + m, L, 4, 4)
        out = np.zeros((len(points), m))
        for link in np.unique(links):
            rows = np.flatnonzero(links == link)
            R, t = poses[:, link, :3, :3], poses[:, link, :3, 3]  # (1 + m, 3, 3), (1 + m, 3)
            local = np.einsum("jba,jkb->jka", R, points[rows][None] - t[:, None])  # (1 + m, K_l, 3)
            d = self.fields[link].signed_distance(local.reshape(-1, 3)).reshape(m + 1, len(rows))
            out[rows] = ((d[1:] - d[0]) / FD_STEP).T  # (K_l, m)
        return out

    def closest(self, q: np.ndarray, clouds: list[np.ndarray]) -> list[Closest]:
        return closest_points(self, q, clouds)
