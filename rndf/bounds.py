"""Per-link bounding volumes: a few spheres per link, in the link's frame, that contain the
link's mesh (its solid, not only its vertices), recorded in checkpoints for culling.

For a point p outside every sphere of link l, the distance to the union of the spheres,
min_s (|p - c_s| - r_s), is an exact lower bound of p's distance to the link: the link lies
inside the union. The server uses it to skip points that are certainly farther from every
link than a query needs (``rndf_server.culling``).

Fitting (``fit_spheres``): the mesh's convex hull (which contains the solid) is cut by a grid
of n0 x n1 x n2 equal cells along its principal axes (n0 along the longest; n0 n1 n2 <=
``max_spheres``: slabs for a long link, a grid in the plane of a flat one such as a palm); each
cell's piece of the hull is a convex polytope, the intersection of two, whose corners are
among the hull's vertices inside the cell, the points where hull edges cross the cell's faces,
the points where the cell's edges cross the hull's facets and the cell's corners inside the
hull, so a sphere holding those points holds the piece. The sphere's centre is the middle of
the points' box in the principal frame, its radius the farthest point (plus 1e-6 m for
rounding); a cell the hull misses gets none. The grid is chosen by the least total sphere
volume.

Checkpoint record (metadata key ``link_bounds``)::

    {"kind": "spheres", "frame": "link", "slack_m": 0.085,
     "links": {"<link name>": {"centers": [[x, y, z], ...], "radii": [r, ...]}, ...}}

``slack_m`` is the model error the server allows for when culling: a point is skipped only
where its bound exceeds the query's threshold plus the slack, the larger of ``slack_m`` and
``default_slack`` of the checkpoint's evaluation record as served (1.5 times its largest
absolute error, at least 2 cm; 6 cm while none is recorded).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from rndf.robot import RobotDescription

__all__ = ["LinkBounds", "LinkSpheres", "bounds_from_robot", "default_slack", "fit_spheres"]

_ROUNDING_M = 1e-6
MIN_SLACK_M = 0.02


@dataclass(frozen=True)
class LinkSpheres:
    """One link's spheres: centers (S, 3) and radii (S,), metres, link frame."""

    centers: np.ndarray
    radii: np.ndarray

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) distance from points (N, 3), link frame, to the union of the spheres
        (negative inside one)."""
        gaps = np.linalg.norm(points[:, None, :] - self.centers[None], axis=2) - self.radii[None]
        nearest: np.ndarray = gaps.min(axis=1)
        return nearest


@dataclass(frozen=True)
class LinkBounds:
    """Every link's spheres, by link name, and the culling slack (metres)."""

    links: Mapping[str, LinkSpheres]
    slack_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.slack_m) and self.slack_m >= 0):
            raise ValueError(f"link_bounds slack_m must be finite and >= 0, got {self.slack_m}")
        for name, spheres in self.links.items():
            c, r = spheres.centers, spheres.radii
            if c.ndim != 2 or c.shape[1] != 3 or r.shape != (c.shape[0],) or c.shape[0] == 0:
                raise ValueError(f"link_bounds {name!r}: centers must be (S, 3) and radii (S,), S >= 1")
            if not (np.isfinite(c).all() and np.isfinite(r).all() and (r > 0).all()):
                raise ValueError(f"link_bounds {name!r}: centers must be finite and radii > 0")

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "spheres",
            "frame": "link",
            "slack_m": float(self.slack_m),
            "links": {name: {"centers": s.centers.tolist(), "radii": s.radii.tolist()}
                      for name, s in self.links.items()},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LinkBounds:
        if d.get("kind") != "spheres" or d.get("frame") != "link":
            raise ValueError(f"link_bounds: expected kind 'spheres' in frame 'link', got "
                             f"{d.get('kind')!r} in {d.get('frame')!r}")
        links = {
            str(name): LinkSpheres(np.asarray(v["centers"], dtype=np.float64).reshape(-1, 3),
                                   np.asarray(v["radii"], dtype=np.float64).reshape(-1))
            for name, v in dict(d["links"]).items()
        }
        return cls(links, float(d["slack_m"]))


def _hull(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The convex hull's vertices (H, 3) and edges (E, 2) as indices into them."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(vertices)
    keep = hull.vertices
    remap = -np.ones(vertices.shape[0], dtype=np.int64)
    remap[keep] = np.arange(keep.size)
    tri = remap[hull.simplices]  # (F, 3)
    edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    return vertices[keep], edges


_TOLERANCE_M = 1e-9


def _segment_plane_points(a: np.ndarray, b: np.ndarray, normal: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Where segments a -> b (E, 3) cross planes normal . x + offset = 0 (normal (F, 3),
    offset (F,)): the (E x F) crossings within the segments, as points (N, 3)."""
    fa = a @ normal.T + offset  # (E, F)
    fb = b @ normal.T + offset
    crosses = (fa * fb) < 0
    e, f = np.nonzero(crosses)
    w = (fa[e, f] / (fa[e, f] - fb[e, f]))[:, None]
    crossings: np.ndarray = a[e] + w * (b[e] - a[e])
    return crossings


def _cell_piece(local: np.ndarray, edges: np.ndarray, normal: np.ndarray, offset: np.ndarray,
                lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The corners of the hull's piece in the box cell ``lower``-``upper`` (principal frame),
    or a superset of them: (N, 3), empty where the hull misses the cell."""
    def in_cell(points: np.ndarray) -> np.ndarray:
        keep = ((points >= lower - _TOLERANCE_M) & (points <= upper + _TOLERANCE_M)).all(axis=1)
        kept: np.ndarray = points[keep]
        return kept

    def in_hull(points: np.ndarray) -> np.ndarray:
        kept: np.ndarray = points[(points @ normal.T + offset <= _TOLERANCE_M).all(axis=1)]
        return kept

    parts = [in_cell(local)]
    faces_n, faces_o = [], []
    for axis in range(3):
        for bound, sign in ((lower[axis], -1.0), (upper[axis], 1.0)):
            n = np.zeros(3)
            n[axis] = sign
            faces_n.append(n)
            faces_o.append(-sign * bound)
    # hull edges through the cell's faces
    parts.append(in_cell(_segment_plane_points(local[edges[:, 0]], local[edges[:, 1]],
                                               np.array(faces_n), np.array(faces_o))))
    corners = np.array(np.meshgrid(*zip(lower, upper, strict=True), indexing="ij")).reshape(3, -1).T  # (8, 3)
    parts.append(in_hull(corners))
    # the cell's edges through the hull's facets
    starts, ends = [], []
    for i, c in enumerate(corners):
        for j in range(i + 1, 8):
            if np.count_nonzero(c != corners[j]) == 1:  # one axis apart: an edge of the cell
                starts.append(c)
                ends.append(corners[j])
    parts.append(in_hull(_segment_plane_points(np.array(starts), np.array(ends), normal, offset)))
    return np.concatenate(parts)


def _grid_spheres(local: np.ndarray, edges: np.ndarray, normal: np.ndarray, offset: np.ndarray,
                  counts: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """One sphere per cell of a counts grid over the hull's box that the hull meets, in the
    principal frame: centers (k, 3), radii (k,)."""
    low, high = local.min(axis=0), local.max(axis=0)
    planes = [np.linspace(low[a], high[a], counts[a] + 1) for a in range(3)]
    centers, radii = [], []
    for i in range(counts[0]):
        for j in range(counts[1]):
            for k in range(counts[2]):
                lower = np.array([planes[0][i], planes[1][j], planes[2][k]])
                upper = np.array([planes[0][i + 1], planes[1][j + 1], planes[2][k + 1]])
                piece = _cell_piece(local, edges, normal, offset, lower, upper)
                if piece.shape[0] == 0:
                    continue
                middle = 0.5 * (piece.min(axis=0) + piece.max(axis=0))
                radii.append(float(np.linalg.norm(piece - middle, axis=1).max()) + _ROUNDING_M)
                centers.append(middle)
    return np.array(centers), np.array(radii)


def _grids(max_spheres: int) -> list[tuple[int, int, int]]:
    """Every n0 >= n1 >= n2 >= 1 with n0 n1 n2 <= max_spheres (n0 along the longest axis)."""
    return [(a, b, c) for a in range(1, max_spheres + 1) for b in range(1, a + 1) for c in range(1, b + 1)
            if a * b * c <= max_spheres]


def fit_spheres(vertices: np.ndarray, max_spheres: int = 6) -> LinkSpheres:
    """Spheres (at most ``max_spheres``) whose union holds the convex hull of ``vertices``
    (V, 3), metres: the fewest-volume choice of grid."""
    from scipy.spatial import ConvexHull

    vertices = np.asarray(vertices, dtype=np.float64)
    try:
        hull_v, edges = _hull(vertices)
    except Exception:  # a flat or degenerate mesh (Qhull refuses it): one sphere holds its vertices
        middle = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
        radius = float(np.linalg.norm(vertices - middle, axis=1).max()) + _ROUNDING_M
        return LinkSpheres(middle[None], np.array([radius]))
    mean = hull_v.mean(axis=0)
    _, _, axes = np.linalg.svd(hull_v - mean, full_matrices=False)  # rows: principal axes, longest first
    local = (hull_v - mean) @ axes.T  # (H, 3) in the principal frame
    equations = ConvexHull(local).equations  # (F, 4): n . x + b <= 0 inside
    normal, offset = equations[:, :3], equations[:, 3]
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    for counts in _grids(max_spheres):
        centers, radii = _grid_spheres(local, edges, normal, offset, counts)
        volume = float((radii**3).sum())
        if best is None or volume < best[0]:
            best = (volume, centers, radii)
    assert best is not None
    return LinkSpheres(best[1] @ axes + mean, best[2])  # back to the link frame


def default_slack(evaluation: Mapping[str, Any]) -> float:
    """The culling slack for a checkpoint's evaluation record: 1.5 x max_abs_error_m, at
    least MIN_SLACK_M (and MIN_SLACK_M x 3 when no error is recorded)."""
    error = evaluation.get("max_abs_error_m", evaluation.get("max_abs_error"))
    if not isinstance(error, (int, float)) or isinstance(error, bool) or not math.isfinite(error):
        return 3 * MIN_SLACK_M
    return max(MIN_SLACK_M, 1.5 * float(error))


def bounds_from_robot(robot: RobotDescription, slack_m: float, max_spheres: int = 6) -> LinkBounds:
    """Fit every link's spheres to its mesh (link frame)."""
    links = {}
    for name, mesh in zip(robot.link_names, robot.meshes, strict=True):
        links[name] = fit_spheres(mesh.vertices, max_spheres)
    return LinkBounds(links, slack_m)
