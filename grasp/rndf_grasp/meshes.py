"""Triangle meshes of the scene's shapes and points sampled on their surfaces.

Meshes are (vertices (V, 3) float64, faces (F, 3) int64) in the shape's own frame, metres.
OBJ files are read here (``v`` and ``f`` lines; polygons become triangle fans), so the
planner needs no mesh library. Primitives: a sphere (UV sphere), a box, a cylinder (axis z,
centred at the origin).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rndf_grasp.errors import SceneError

__all__ = [
    "TriangleMesh",
    "box_mesh",
    "cylinder_mesh",
    "farthest_points",
    "interior_points",
    "load_obj",
    "sample_surface",
    "sphere_mesh",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TriangleMesh:
    vertices: np.ndarray  # (V, 3) float64, metres
    faces: np.ndarray  # (F, 3) int64

    def transformed(self, pose: np.ndarray) -> TriangleMesh:
        """This mesh moved by the 4x4 ``pose``."""
        return TriangleMesh(self.vertices @ pose[:3, :3].T + pose[:3, 3], self.faces)

    def scaled(self, scale: float) -> TriangleMesh:
        return TriangleMesh(self.vertices * scale, self.faces)

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3): [min, max] corner of the vertices."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def face_areas_normals(self) -> tuple[np.ndarray, np.ndarray]:
        """(F,) areas and (F, 3) unit normals (right-hand order of each face's vertices)."""
        a, b, c = (self.vertices[self.faces[:, i]] for i in range(3))
        cross = np.cross(b - a, c - a)
        double_area = np.linalg.norm(cross, axis=1)
        normals = cross / np.maximum(double_area, 1e-20)[:, None]
        return 0.5 * double_area, normals


def load_obj(path: Path, item: str) -> TriangleMesh:
    """Read an OBJ file's vertices and faces. Raises SceneError naming ``item``."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise SceneError(f"{item}: mesh file {str(path)!r} does not exist") from None
    except OSError as exc:
        raise SceneError(f"{item}: cannot read mesh file {str(path)!r} ({exc.strerror})") from None
    vertices: list[list[float]] = []
    faces: list[list[int]] = []
    try:
        for line in text.splitlines():
            if line.startswith("v "):
                vertices.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                corners = [int(token.split("/")[0]) for token in line.split()[1:]]
                corners = [c - 1 if c > 0 else len(vertices) + c for c in corners]  # 1-based or negative
                faces.extend([corners[0], corners[i], corners[i + 1]] for i in range(1, len(corners) - 1))
    except ValueError as exc:
        raise SceneError(f"{item}: {str(path)!r} is not a readable OBJ mesh ({exc})") from None
    if not vertices or not faces:
        raise SceneError(
            f"{item}: {str(path)!r} holds no triangles (an OBJ file with v and f lines is needed)"
        )
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if f.min() < 0 or f.max() >= len(v) or v.shape[1] != 3 or not np.isfinite(v).all():
        raise SceneError(f"{item}: {str(path)!r} has faces that name missing vertices or non-finite vertices")
    return TriangleMesh(v, f)


def sphere_mesh(radius: float, n_lat: int = 16, n_lon: int = 32) -> TriangleMesh:
    theta = np.linspace(0, np.pi, n_lat + 1)[1:-1]  # without the poles
    phi = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    vertices = np.vstack([[0, 0, 1], ring, [0, 0, -1]]) * radius
    faces = []
    top, bottom = 0, len(vertices) - 1
    index = lambda i, j: 1 + i * n_lon + (j % n_lon)  # noqa: E731
    for j in range(n_lon):
        faces.append([top, index(0, j), index(0, j + 1)])
        faces.append([bottom, index(n_lat - 2, j + 1), index(n_lat - 2, j)])
        for i in range(n_lat - 2):
            a, b, c, d = index(i, j), index(i + 1, j), index(i + 1, j + 1), index(i, j + 1)
            faces += [[a, b, c], [a, c, d]]
    return TriangleMesh(vertices, np.asarray(faces, dtype=np.int64))


def box_mesh(size: np.ndarray) -> TriangleMesh:
    half = 0.5 * np.asarray(size, dtype=np.float64)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    faces = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],  # x = -1, x = +1
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],  # y = -1, y = +1
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],  # z = -1, z = +1
        ],
        dtype=np.int64,
    )
    return TriangleMesh(corners * half, faces)


def cylinder_mesh(radius: float, height: float, n: int = 32) -> TriangleMesh:
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(phi), radius * np.sin(phi)], -1)
    h = 0.5 * height
    vertices = np.vstack([np.c_[ring, np.full(n, -h)], np.c_[ring, np.full(n, h)], [[0, 0, -h], [0, 0, h]]])
    faces = []
    for j in range(n):
        k = (j + 1) % n
        faces += [[j, k, n + k], [j, n + k, n + j], [2 * n, k, j], [2 * n + 1, n + j, n + k]]
    return TriangleMesh(vertices, np.asarray(faces, dtype=np.int64))


def sample_surface(
    mesh: TriangleMesh, n_points: int, rng: np.random.Generator, *, oversample: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """``n_points`` points spread over the surface, and the unit normals there: (N, 3) each.

    Area-weighted random samples (``oversample`` x N), thinned by farthest-point selection so
    that the gaps are even (a planner's contact distance is off by up to half a gap).
    """
    areas, normals = mesh.face_areas_normals()
    total = areas.sum()
    if not total > 0:
        raise ValueError("the mesh has no area")
    n_candidates = max(n_points * oversample, n_points)
    face = rng.choice(len(areas), size=n_candidates, p=areas / total)
    u, v = rng.random((2, n_candidates))
    flip = u + v > 1
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    a, b, c = (mesh.vertices[mesh.faces[face, i]] for i in range(3))
    points = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    chosen = farthest_points(points, n_points, rng)
    return points[chosen], normals[face[chosen]]


def farthest_points(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``n`` of ``points`` (M, 3), each the farthest from those chosen before."""
    if n >= len(points):
        return np.arange(len(points))
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = rng.integers(len(points))
    gap = np.linalg.norm(points - points[chosen[0]], axis=1)
    for i in range(1, n):
        chosen[i] = int(np.argmax(gap))
        gap = np.minimum(gap, np.linalg.norm(points - points[chosen[i]], axis=1))
    return chosen


def interior_points(
    points: np.ndarray, normals: np.ndarray, depths: tuple[float, ...] = (0.005, 0.01, 0.015, 0.02, 0.03)
) -> np.ndarray:
    """Points inside the solid: surface points moved inwards by each depth, kept where they
    are still inside (their nearest surface point's outward normal faces away from them)
    and at least 70 % of the depth from every surface point (not through a thin wall).

    A link sunk into the object is far from every surface point but contains interior ones,
    so these give the planner a negative distance there.
    """
    candidates = np.concatenate([points - d * normals for d in depths])  # (D*N, 3)
    depth = np.repeat(np.asarray(depths), len(points))
    gap = np.linalg.norm(candidates[:, None, :] - points[None, :, :], axis=-1)  # (D*N, N)
    nearest = np.argmin(gap, axis=1)
    inside = np.einsum("ij,ij->i", candidates - points[nearest], normals[nearest]) < 0
    deep = gap[np.arange(len(candidates)), nearest] >= 0.7 * depth
    return candidates[inside & deep]
