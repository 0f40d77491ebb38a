"""Per-link bounding volumes: a few spheres per link, in the link's frame, that contain the
link's mesh (its solid, not only its vertices), recorded in checkpoints for culling.

For a point p outside every sphere of link l, the distance to the union of the spheres,
min_s (|p - c_s| - r_s), is an exact lower bound of p's distance to the link: the link lies
inside the union. The server uses it to skip points that are certainly farther from every
link than a query needs (``rndf_server.culling``).

Fitting (``fit_spheres``): the mesh's convex hull (which contains the solid) is cut along
its principal axis into k slabs of equal width; each slab's piece of the hull is a convex
polytope whose corners are the hull's vertices inside the slab and the points where hull
edges cross the slab's two planes, so a sphere holding those corners holds the piece. The
sphere's centre is the middle of the corners' box in the principal frame, its radius the
farthest corner (plus 1e-6 m for rounding). k = 1 .. ``max_spheres`` is chosen by the
least total sphere volume.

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


def _slab_spheres(
    hull_v: np.ndarray, edges: np.ndarray, axes: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """k spheres holding the hull cut into k slabs along axes[0]: centers (k, 3), radii (k,)."""
    local = hull_v @ axes.T  # (H, 3) in the principal frame
    t = local[:, 0]
    planes = np.linspace(t.min(), t.max(), k + 1)
    ta, tb = t[edges[:, 0]], t[edges[:, 1]]
    crossings = []  # per plane: the points where hull edges cross it, principal frame
    for plane in planes:
        crosses = (np.minimum(ta, tb) < plane) & (np.maximum(ta, tb) > plane)
        a, b = local[edges[crosses, 0]], local[edges[crosses, 1]]
        w = ((plane - ta[crosses]) / (tb[crosses] - ta[crosses]))[:, None]
        crossings.append(a + w * (b - a))
    centers, radii = [], []
    for i in range(k):
        inside = local[(t >= planes[i]) & (t <= planes[i + 1])]
        corners = np.concatenate([inside, crossings[i], crossings[i + 1]])
        middle = 0.5 * (corners.min(axis=0) + corners.max(axis=0))
        radii.append(float(np.linalg.norm(corners - middle, axis=1).max()) + _ROUNDING_M)
        centers.append(middle @ axes)  # back to the link frame
    return np.array(centers), np.array(radii)


def fit_spheres(vertices: np.ndarray, max_spheres: int = 6) -> LinkSpheres:
    """Spheres (at most ``max_spheres``) whose union holds the convex hull of ``vertices``
    (V, 3), metres: the fewest-volume choice of k slabs."""
    vertices = np.asarray(vertices, dtype=np.float64)
    try:
        hull_v, edges = _hull(vertices)
    except Exception:  # a flat or degenerate mesh (Qhull refuses it): one sphere holds its vertices
        middle = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
        radius = float(np.linalg.norm(vertices - middle, axis=1).max()) + _ROUNDING_M
        return LinkSpheres(middle[None], np.array([radius]))
    centered = hull_v - hull_v.mean(axis=0)
    _, _, axes = np.linalg.svd(centered, full_matrices=False)  # rows: principal axes
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    for k in range(1, max_spheres + 1):
        centers, radii = _slab_spheres(hull_v, edges, axes, k)
        volume = float((radii**3).sum())
        if best is None or volume < best[0]:
            best = (volume, centers, radii)
    assert best is not None
    return LinkSpheres(best[1], best[2])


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
