"""Judging a planned grasp by exact geometry, not by the model.

For every link of the robot at q (its mesh from the ``iiwa-allegro`` description, posed by
exact kinematics) the signed distance to each solid of the scene is the smaller of two
exact mesh queries (the ground-truth generator's: libigl distance, winding-number sign):
the solid's signed distance at the link's vertices, and the link's signed distance at
points sampled densely on the solid's surface (which catches a solid's corner inside a link
face). Negative is penetration. The table is its top plane over its rectangle: the height
of the link's lowest vertex above it. Force closure takes the object's nearest surface
points to the contact links within the contact tolerance, with the normals of the object's
faces there; for a two-link pinch, whether the two contacts are antipodal (the line between
them inside both friction cones), which two point contacts need to hold by friction.

Imports torch (through rndf); it is the evaluation's reference, not the planner's path.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from rndf_grasp.closure import ClosureResult, antipodal, force_closure
from rndf_grasp.exact import ExactBackend
from rndf_grasp.hand import contact_links
from rndf_grasp.meshes import TriangleMesh, sample_surface
from rndf_grasp.scene import Scene

__all__ = ["ExactJudge", "Verdict"]

logger = logging.getLogger(__name__)

CONTACT_TOLERANCE_M = 0.005
PENETRATION_LIMIT_M = 0.005


@dataclass(frozen=True)
class Verdict:
    collision_free: bool  # obstacles, table, and free links against the object
    obstacle_distance: float  # min over links, m (inf without obstacles)
    table_distance: float  # min over links, m (inf without a table)
    free_distance: float  # min over free links to the object, m
    contact_distance: np.ndarray  # (C,) m, signed
    contacts_within: float  # share of contact links within the tolerance of the surface
    all_contacts: bool
    penetration: float  # deepest of any link into the object, m (>= 0)
    closure: ClosureResult
    antipodal: bool = False  # two contact links (pinch), both within the tolerance, antipodal

    @property
    def geometric_success(self) -> bool:
        return (
            self.collision_free
            and self.all_contacts
            and self.penetration <= PENETRATION_LIMIT_M
            and self.closure.closure
        )

    def summary(self) -> dict:
        return {
            "collision_free": self.collision_free,
            "obstacle_distance_mm": 1e3 * self.obstacle_distance,
            "table_distance_mm": 1e3 * self.table_distance,
            "free_distance_mm": 1e3 * self.free_distance,
            "contacts_within_5mm": self.contacts_within,
            "all_contacts": self.all_contacts,
            "penetration_mm": 1e3 * self.penetration,
            "force_closure": self.closure.closure,
            "epsilon": self.closure.epsilon,
            "antipodal": self.antipodal,
            "geometric_success": self.geometric_success,
        }


class _Solid:
    """Exact signed distance to one closed triangle mesh in the base frame."""

    def __init__(self, mesh: TriangleMesh, rng: np.random.Generator, n_samples: int = 3000) -> None:
        import igl

        from rndf.meshes import LinkMesh
        from rndf_training.ground_truth import LinkDistanceField

        self.mesh = mesh
        link_mesh = LinkMesh("solid", mesh.vertices, mesh.faces, (), True, 1)
        self.field = LinkDistanceField(link_mesh)
        self._tree = igl.AABB()
        self._tree.init(np.ascontiguousarray(mesh.vertices), np.ascontiguousarray(mesh.faces))
        self.samples, _ = sample_surface(mesh, n_samples, rng, oversample=2)
        _, self.normals = mesh.face_areas_normals()

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The surface's nearest points (N, 3) to ``points`` and the face normals there."""
        _, faces, closest = self._tree.squared_distance(
            np.ascontiguousarray(self.mesh.vertices),
            np.ascontiguousarray(self.mesh.faces),
            np.ascontiguousarray(points, np.float64),
        )
        return np.asarray(closest), self.normals[np.asarray(faces, dtype=np.int64)]


class ExactJudge:
    """Judges results on the exact robot (an `ExactBackend`'s meshes and kinematics)."""

    def __init__(self, exact: ExactBackend | None = None, *, mu: float = 0.5) -> None:
        self.exact = exact or ExactBackend()
        self.mu = mu
        self.vertices = [mesh.vertices for mesh in self.exact.robot.meshes]

    def _link_vertices(self, q: np.ndarray) -> list[np.ndarray]:
        poses = self.exact.poses(np.asarray(q, np.float64)[None])[0]
        return [v @ T[:3, :3].T + T[:3, 3] for v, T in zip(self.vertices, poses)]

    def link_distances(self, q: np.ndarray, solid: _Solid) -> tuple[np.ndarray, np.ndarray]:
        """(L,) signed distances of each link to the solid, and (L, 3) each link's vertex
        deepest in (or nearest to) the solid."""
        vertices = self._link_vertices(q)
        from_vertices, nearest_vertex = [], []
        for v in vertices:
            d = solid.field.signed_distance(v)
            from_vertices.append(d.min())
            nearest_vertex.append(v[int(np.argmin(d))])
        poses = self.exact.poses(np.asarray(q, np.float64)[None])[0]
        from_samples = self.exact.link_distances(poses, solid.samples).min(axis=0)  # (L,)
        return np.minimum(np.array(from_vertices), from_samples), np.array(nearest_vertex)

    def judge(self, scene: Scene, grasp_type: str, q: np.ndarray, *, seed: int = 0) -> Verdict:
        rng = np.random.default_rng(seed)
        names = list(self.exact.link_names)
        contact = np.array([names.index(n) for n in contact_links(grasp_type)])
        free = np.array([i for i in range(len(names)) if i not in set(contact)])
        target = _Solid(scene.object.mesh(), rng)
        d_object, nearest_vertex = self.link_distances(q, target)

        obstacle = np.full(len(names), np.inf)
        for shape in scene.obstacles:
            obstacle = np.minimum(obstacle, self.link_distances(q, _Solid(shape.mesh(), rng))[0])
        if len(scene.obstacle_points):
            poses = self.exact.poses(np.asarray(q, np.float64)[None])[0]
            obstacle = np.minimum(
                obstacle, self.exact.link_distances(poses, scene.obstacle_points).min(axis=0)
            )
        table = np.full(len(names), np.inf)
        if scene.table is not None:
            t = scene.table
            for i, v in enumerate(self._link_vertices(q)):
                over = np.all(np.abs(v[:, :2] - t.center) <= 0.5 * t.size, axis=1)
                if over.any():
                    table[i] = float((v[over, 2] - t.height).min())

        contact_d = d_object[contact]
        within = contact_d <= CONTACT_TOLERANCE_M
        points, normals = target.nearest(nearest_vertex[contact][within])
        closure = force_closure(points, normals, self.mu)
        pair = len(contact) == 2 and bool(within.all()) and antipodal(points, normals, self.mu)
        free_d = float(d_object[free].min()) if len(free) else np.inf
        collision_free = bool(np.all(obstacle >= 0) and np.all(table >= 0) and free_d >= 0)
        return Verdict(
            collision_free=collision_free,
            obstacle_distance=float(obstacle.min()),
            table_distance=float(table.min()),
            free_distance=free_d,
            contact_distance=contact_d,
            contacts_within=float(within.mean()),
            all_contacts=bool(within.all()),
            penetration=max(0.0, -float(d_object.min())),
            closure=closure,
            antipodal=pair,
        )
