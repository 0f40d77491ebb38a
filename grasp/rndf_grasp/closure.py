"""Force closure of point contacts with Coulomb friction, and the epsilon (Q1) quality.

Each contact pushes along the inward normal of the object's surface; its friction cone
(coefficient mu) is approximated by ``n_edges`` edge forces. A contact's wrenches are
``[f, (p - c) x f / rho]`` with c the contacts' centroid and rho the largest |p - c| (torque
made unit-consistent with force). The grasp is in force closure when the origin lies strictly
inside the convex hull of all the edge wrenches (scipy's Qhull); Q1 is the distance from the
origin to the nearest facet of that hull (0 when not in closure). Q1 of a single unit force
balanced by nothing is 0; the largest possible is 1.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

__all__ = ["ClosureResult", "antipodal", "force_closure", "friction_cone_wrenches"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ClosureResult:
    closure: bool
    epsilon: float  # Q1, dimensionless (unit edge forces); 0 when not in closure
    n_contacts: int


def friction_cone_wrenches(
    points: np.ndarray, normals: np.ndarray, mu: float, n_edges: int = 8
) -> np.ndarray:
    """points, normals (K, 3) (outward normals of the object) -> (K * n_edges, 6) wrenches."""
    points = np.asarray(points, np.float64)
    inward = -np.asarray(normals, np.float64)
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    centre = points.mean(axis=0)
    rho = max(float(np.linalg.norm(points - centre, axis=1).max()), 1e-6)
    wrenches = []
    angles = 2 * np.pi * np.arange(n_edges) / n_edges
    for p, n in zip(points, inward):
        helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        t1 = np.cross(n, helper)
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n, t1)
        for a in angles:
            f = n + mu * (np.cos(a) * t1 + np.sin(a) * t2)
            f /= np.linalg.norm(f)
            wrenches.append(np.concatenate([f, np.cross(p - centre, f) / rho]))
    return np.asarray(wrenches).reshape(-1, 6)


def force_closure(
    points: np.ndarray, normals: np.ndarray, mu: float = 0.5, n_edges: int = 8
) -> ClosureResult:
    """Whether contacts at ``points`` (K, 3) with object normals ``normals`` (K, 3) hold the
    object against any wrench, and the Q1 quality."""
    from scipy.spatial import ConvexHull, QhullError

    k = len(points)
    if k < 2:
        return ClosureResult(False, 0.0, k)
    wrenches = friction_cone_wrenches(points, normals, mu, n_edges)
    try:
        hull = ConvexHull(wrenches)
    except (QhullError, ValueError):  # flat in some direction of wrench space: no closure
        return ClosureResult(False, 0.0, k)
    offsets = hull.equations[:, -1]  # n . x + offset <= 0 inside; the origin gives offset
    if np.all(offsets < -1e-9):
        return ClosureResult(True, float(np.min(-offsets)), k)
    return ClosureResult(False, 0.0, k)


def antipodal(points: np.ndarray, normals: np.ndarray, mu: float = 0.5) -> bool:
    """Whether two contacts at ``points`` (2, 3) with outward object normals ``normals``
    (2, 3) are antipodal: the line between them lies inside both friction cones (half
    angle atan(mu)), so that two fingers squeezing along it hold the object by friction.
    (Two point contacts are never in force closure: nothing resists a torque about that
    line; a soft finger's patch does.)"""
    points, normals = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    if len(points) != 2:
        return False
    line = points[1] - points[0]
    length = float(np.linalg.norm(line))
    if length < 1e-6:
        return False
    line /= length
    inward = -normals / np.linalg.norm(normals, axis=1, keepdims=True)
    cos_cone = 1.0 / np.sqrt(1.0 + mu**2)  # cos(atan(mu))
    return bool(inward[0] @ line >= cos_cone and inward[1] @ -line >= cos_cone)
