"""Obstacle primitives (rndf.v1 Sphere, Cuboid, Capsule) as points on their surfaces.

The network answers distances to points, so a scene stores a primitive as points on its
surface about ``spacing`` apart. The distance from a link to the solid is then within about
``spacing / 2`` of the distance to its nearest surface point for flat faces (less on the
curved ones), and a link deep inside a large solid is seen only by the surface points:
choose the spacing below the planner's safety margin.

    count = surface_point_count(primitive, spacing)    # cheap: checked against the limits first
    points = surface_points(primitive, spacing)        # (count, 3) float32
"""

from __future__ import annotations

import math

import numpy as np

from rndf_client._gen.rndf.v1 import scene_pb2

__all__ = ["PrimitiveError", "surface_point_count", "surface_points"]


class PrimitiveError(ValueError):
    """A primitive with a bad field; the message names it (relative to the primitive)."""


def _vector(v: scene_pb2.Vector3) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=np.float64)


def _positive(value: float, name: str) -> float:
    if not (math.isfinite(value) and value > 0):
        raise PrimitiveError(f"{name}: must be finite and > 0 metres, got {value}")
    return value


def _finite(v: np.ndarray, name: str) -> np.ndarray:
    if not np.isfinite(v).all():
        raise PrimitiveError(f"{name}: every coordinate must be finite, got {v.tolist()}")
    return v


def _rotation(box: scene_pb2.Cuboid) -> np.ndarray:
    """(3, 3) rotation of the box's axes from its quaternion (w, x, y, z); identity if all 0."""
    quat = np.array([box.qw, box.qx, box.qy, box.qz], dtype=np.float64)
    if not np.isfinite(quat).all():
        raise PrimitiveError(f"box.qw..qz: must be finite, got {quat.tolist()}")
    norm = float(np.linalg.norm(quat))
    if norm == 0.0:
        return np.eye(3)
    w, x, y, z = quat / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _divisions(length: float, spacing: float) -> int:
    return max(1, math.ceil(length / spacing))


def _sphere_count(radius: float, spacing: float) -> int:
    return max(8, math.ceil(4 * math.pi * radius * radius / (spacing * spacing)))


def _fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) nearly even unit vectors."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(np.maximum(0.0, 1 - z * z))
    phi = i * math.pi * (3 - math.sqrt(5))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _box_faces(half: np.ndarray, spacing: float) -> list[tuple[int, int, int, float]]:
    """Per face (normal axis, axis u, axis v, side): the six faces of a box."""
    return [(a, (a + 1) % 3, (a + 2) % 3, s) for a in range(3) for s in (-1.0, 1.0)]


def _grid(n_u: int, n_v: int) -> tuple[np.ndarray, np.ndarray]:
    """Cell corners of an n_u x n_v grid on [-1, 1]^2, corners included: (k,), (k,)."""
    u, v = np.meshgrid(np.linspace(-1, 1, n_u + 1), np.linspace(-1, 1, n_v + 1), indexing="ij")
    return u.ravel(), v.ravel()


def surface_point_count(primitive: scene_pb2.Primitive, spacing: float) -> int:
    """How many points ``surface_points`` gives, without making them. Raises PrimitiveError."""
    kind = primitive.WhichOneof("shape")
    if kind == "sphere":
        return _sphere_count(_positive(primitive.sphere.radius, "sphere.radius"), spacing)
    if kind == "box":
        half = _vector(primitive.box.half_extents)
        for axis, h in zip("xyz", half, strict=True):
            _positive(float(h), f"box.half_extents.{axis}")
        n = 0
        for _, u, v, _ in _box_faces(half, spacing):
            n += (_divisions(2 * half[u], spacing) + 1) * (_divisions(2 * half[v], spacing) + 1)
        return n
    if kind == "capsule":
        c = primitive.capsule
        radius = _positive(c.radius, "capsule.radius")
        length = float(np.linalg.norm(_vector(c.b) - _vector(c.a)))
        around = _divisions(2 * math.pi * radius, spacing)
        return around * (_divisions(length, spacing) + 1) + _sphere_count(radius, spacing)
    raise PrimitiveError("shape: exactly one of sphere, box or capsule must be set")


def surface_points(primitive: scene_pb2.Primitive, spacing: float) -> np.ndarray:
    """(n, 3) float32 points on the primitive's surface, about ``spacing`` apart (metres)."""
    kind = primitive.WhichOneof("shape")
    surface_point_count(primitive, spacing)  # validates the fields
    if kind == "sphere":
        s = primitive.sphere
        center = _finite(_vector(s.center), "sphere.center")
        points = center + s.radius * _fibonacci_sphere(_sphere_count(s.radius, spacing))
    elif kind == "box":
        b = primitive.box
        center, half = _finite(_vector(b.center), "box.center"), _vector(b.half_extents)
        rotation = _rotation(b)
        faces = []
        for a, u, v, side in _box_faces(half, spacing):
            gu, gv = _grid(_divisions(2 * half[u], spacing), _divisions(2 * half[v], spacing))
            local = np.zeros((gu.size, 3))
            local[:, a], local[:, u], local[:, v] = side * half[a], gu * half[u], gv * half[v]
            faces.append(local)
        points = center + np.concatenate(faces) @ rotation.T
    else:
        c = primitive.capsule
        a, b = _finite(_vector(c.a), "capsule.a"), _finite(_vector(c.b), "capsule.b")
        axis = b - a
        length = float(np.linalg.norm(axis))
        direction = axis / length if length > 0 else np.array([0.0, 0.0, 1.0])
        # two unit vectors perpendicular to the axis
        helper = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(direction, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(direction, e1)
        around = _divisions(2 * math.pi * c.radius, spacing)
        angles = 2 * math.pi * np.arange(around) / around
        ring = c.radius * (np.cos(angles)[:, None] * e1 + np.sin(angles)[:, None] * e2)  # (around, 3)
        t = np.linspace(0.0, 1.0, _divisions(length, spacing) + 1)
        side = (a + t[:, None, None] * axis + ring[None]).reshape(-1, 3)
        # the end caps: the sphere's points, each moved to the end on its side of the middle
        unit = _fibonacci_sphere(_sphere_count(c.radius, spacing))
        ends = np.where((unit @ direction)[:, None] >= 0, b, a)
        points = np.concatenate([side, ends + c.radius * unit])
    return np.ascontiguousarray(points, dtype=np.float32)
