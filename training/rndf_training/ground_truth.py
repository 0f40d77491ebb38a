"""Exact signed distances from points to every link of a robot.

For each link the distance is the exact distance to the closest triangle of the
link mesh (libigl's AABB tree); the sign comes from the generalised winding
number (libigl's fast winding number, Barnes-Hut on a cached BVH), which is
robust to the small holes of the iiwa meshes: a point is inside when its
winding number exceeds 0.5. Points outside a link's bounding box are outside
that link, so their winding number is never computed.

Units: metres. Sign: negative inside, positive outside.
"""

from __future__ import annotations

import numpy as np
import torch

from rndf.meshes import LinkMesh
from rndf.robot import RobotDescription, check_finite

__all__ = ["LinkDistanceField", "RobotDistanceField"]


class LinkDistanceField:
    """Exact signed distance to one link mesh, for points in that link's frame."""

    def __init__(self, mesh: LinkMesh) -> None:
        import igl

        self.mesh = mesh
        self._V = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
        self._F = np.ascontiguousarray(mesh.faces, dtype=np.int64)
        self._tree = igl.AABB()
        self._tree.init(self._V, self._F)
        self._winding = igl.FastWindingNumberBVH()
        self._winding.init(self._V, self._F)
        self._lower, self._upper = mesh.bounds

    def winding_number(self, points: np.ndarray) -> np.ndarray:
        """points (N, 3) in the link frame -> (N,) generalised winding numbers."""
        return np.asarray(self._winding.winding_number(np.ascontiguousarray(points, np.float64)))

    def inside(self, points: np.ndarray) -> np.ndarray:
        """points (N, 3) in the link frame -> (N,) bool, True where inside the link."""
        points = np.ascontiguousarray(points, dtype=np.float64)
        in_box = np.all((points >= self._lower) & (points <= self._upper), axis=1)
        result = np.zeros(len(points), dtype=bool)
        if in_box.any():
            result[in_box] = self.winding_number(points[in_box]) > 0.5
        return result

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """points (N, 3) in the link frame -> (N,) float64 signed distance (m)."""
        points = np.ascontiguousarray(points, dtype=np.float64)
        if len(points) == 0:
            return np.empty(0, dtype=np.float64)
        squared, _, _ = self._tree.squared_distance(self._V, self._F, points)
        distance = np.sqrt(np.asarray(squared))
        return np.where(self.inside(points), -distance, distance)

    def closest_points(self, points: np.ndarray) -> np.ndarray:
        """points (N, 3) in the link frame -> (N, 3) closest points on the mesh."""
        points = np.ascontiguousarray(points, dtype=np.float64)
        _, _, closest = self._tree.squared_distance(self._V, self._F, points)
        return np.asarray(closest)


class RobotDistanceField:
    """Exact signed distance from points to each link of a posed robot."""

    def __init__(self, robot: RobotDescription) -> None:
        self.robot = robot
        self.links = [LinkDistanceField(m) for m in robot.meshes]

    def link_frame_points(self, q: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Points in every link's frame.

        q: (C, m); points: (C, P, 3) in the base frame -> (L, C, P, 3) float64.
        """
        T_base_link = self.robot.forward_kinematics(
            torch.from_numpy(np.asarray(q, np.float64))
        ).numpy()  # (C, L, 4, 4)
        R = T_base_link[..., :3, :3]  # (C, L, 3, 3)
        t = T_base_link[..., :3, 3]  # (C, L, 3)
        # p_link = R^T (p - t), for every (config c, link l, point n)
        offset = points[:, None, :, :] - t[:, :, None, :]  # (C, L, P, 3)
        p_link = np.einsum("clji,clnj->clni", R, offset)  # (C, L, P, 3)
        return np.ascontiguousarray(p_link.transpose(1, 0, 2, 3))

    def signed_distances(self, q: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Signed distance from each point to each link, per configuration.

        q: (C, m) joint values; points: (C, P, 3) base-frame points, P per configuration
        (P = 1 for paired queries) -> (C, P, L) float64 metres, negative inside.
        """
        q = np.asarray(q, dtype=np.float64)
        points = np.asarray(points, dtype=np.float64)
        m, n_links = self.robot.n_joints, self.robot.n_links
        if q.ndim != 2 or q.shape[1] != m:
            raise ValueError(f"q must have shape (C, {m}), got {q.shape}")
        if points.ndim != 3 or points.shape[0] != q.shape[0] or points.shape[2] != 3:
            raise ValueError(f"points must have shape ({q.shape[0]}, P, 3), got {points.shape}")
        check_finite("q", q)
        check_finite("points", points)
        C, P = points.shape[:2]
        out = np.empty((C, P, n_links), dtype=np.float64)
        if C == 0 or P == 0:
            return out
        p_link = self.link_frame_points(q, points)  # (L, C, P, 3)
        for index, field in enumerate(self.links):
            out[:, :, index] = field.signed_distance(p_link[index].reshape(-1, 3)).reshape(C, P)
        return out
