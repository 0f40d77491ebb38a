"""Scenes: the object to grasp, the obstacles, the table, read from YAML or JSON.

    units: m                         # metres and radians; nothing else is accepted
    object:
      shape: mesh                    # mesh | sphere | box | cylinder
      mesh: pybullet:duck.obj        # a path (relative to the scene file) or pybullet:<file>
      scale: 0.05                    # mesh units -> metres
      position: [0.6, 0.0, 0.05]     # the shape's frame in the arm's base frame, metres
      rpy: [0, 0, 0]                 # radians
      mass: 0.1                      # kg (physics check)
    table: {height: 0.0, center: [0.65, 0.0], size: [0.7, 1.0]}   # top face, metres
    obstacles:
      - {shape: box, size: [0.05, 0.05, 0.2], position: [0.6, 0.2, 0.1]}
      - {shape: points, points: [[0.5, -0.2, 0.3]]}

Primitives: sphere ``radius``; box ``size`` [x, y, z] (full edges); cylinder ``radius`` and
``height`` (axis z). Every error is a `SceneError` naming the item (``obstacles[1].size``).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rndf_grasp.errors import SceneError
from rndf_grasp.meshes import TriangleMesh, box_mesh, cylinder_mesh, load_obj, sphere_mesh

__all__ = ["Scene", "Shape", "Table", "load_scene", "pose_matrix", "scene_from_dict"]

logger = logging.getLogger(__name__)

SHAPES = ("mesh", "sphere", "box", "cylinder")
_MAX_POSITION_M = 3.0  # a scene for an arm of about 1.2 m reach; beyond this it is a unit mistake
_MAX_SIZE_M = 2.0
_SHAPE_KEYS = {
    "mesh": {"shape", "mesh", "scale", "position", "rpy", "mass"},
    "sphere": {"shape", "radius", "position", "rpy", "mass"},
    "box": {"shape", "size", "position", "rpy", "mass"},
    "cylinder": {"shape", "radius", "height", "position", "rpy", "mass"},
    "points": {"shape", "points"},
}


def pose_matrix(position: np.ndarray, rpy: np.ndarray) -> np.ndarray:
    """4x4 transform from a position and roll-pitch-yaw (URDF convention, R = Rz Ry Rx)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    T = np.eye(4)
    T[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    T[:3, 3] = position
    return T


@dataclass(frozen=True)
class Shape:
    """One solid: its kind, its parameters, its pose, and (for a mesh) its file."""

    shape: str
    pose: np.ndarray  # (4, 4) shape frame -> base frame
    radius: float = 0.0
    height: float = 0.0
    size: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mesh_path: Path | None = None
    mesh_ref: str = ""  # as written in the scene (for reports and physics)
    scale: float = 1.0
    mass: float = 0.1
    local_mesh: TriangleMesh | None = field(default=None, repr=False)  # in the shape frame

    def mesh(self) -> TriangleMesh:
        """The surface in the base frame."""
        assert self.local_mesh is not None
        return self.local_mesh.transformed(self.pose)

    @property
    def centre(self) -> np.ndarray:
        """(3,) the centre of the surface's bounding box, base frame."""
        return self.mesh().bounds.mean(axis=0)

    def describe(self) -> str:
        if self.shape == "mesh":
            return f"mesh {self.mesh_ref} x{self.scale:g}"
        if self.shape == "sphere":
            return f"sphere r={self.radius:g}"
        if self.shape == "box":
            return "box " + "x".join(f"{s:g}" for s in self.size)
        return f"cylinder r={self.radius:g} h={self.height:g}"

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"shape": self.shape}
        if self.shape == "mesh":
            out.update(mesh=self.mesh_ref, scale=self.scale)
        elif self.shape == "sphere":
            out["radius"] = self.radius
        elif self.shape == "box":
            out["size"] = [float(s) for s in self.size]
        else:
            out.update(radius=self.radius, height=self.height)
        out["position"] = [float(x) for x in self.pose[:3, 3]]
        out["rpy"] = [float(x) for x in _rpy_of(self.pose[:3, :3])]
        out["mass"] = self.mass
        return out


@dataclass(frozen=True)
class Table:
    """The table's top face: a rectangle at z = height; the robot must not touch it."""

    height: float = 0.0
    center: np.ndarray = field(default_factory=lambda: np.array([0.65, 0.0]))
    size: np.ndarray = field(default_factory=lambda: np.array([0.7, 1.0]))

    def to_dict(self) -> dict[str, Any]:
        return {
            "height": self.height,
            "center": [float(x) for x in self.center],
            "size": [float(x) for x in self.size],
        }


@dataclass(frozen=True)
class Scene:
    object: Shape
    obstacles: tuple[Shape, ...] = ()
    obstacle_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3) given as points
    table: Table | None = field(default_factory=Table)
    name: str = "scene"

    def to_dict(self) -> dict[str, Any]:
        obstacles = [s.to_dict() for s in self.obstacles]
        if len(self.obstacle_points):
            obstacles.append({"shape": "points", "points": self.obstacle_points.tolist()})
        out: dict[str, Any] = {"units": "m", "object": self.object.to_dict(), "obstacles": obstacles}
        out["table"] = None if self.table is None else self.table.to_dict()
        return out


def _rpy_of(R: np.ndarray) -> np.ndarray:
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    return np.array([math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])])


# --------------------------------------------------------------------------------- parsing


def _vector(value: Any, item: str, n: int, *, limit: float, positive: bool = False) -> np.ndarray:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and n == 1:
        value = [value]
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise SceneError(f"{item}: expected {n} numbers, got {value!r}")
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
        raise SceneError(f"{item}: expected {n} numbers, got {value!r}")
    array = np.asarray(value, dtype=np.float64)
    if not np.isfinite(array).all():
        raise SceneError(f"{item}: every value must be finite, got {value!r}")
    if positive and (array <= 0).any():
        raise SceneError(f"{item}: must be > 0, got {value!r}")
    if (np.abs(array) > limit).any():
        raise SceneError(
            f"{item}: {value!r} is beyond {limit:g} m; lengths are metres (did you give millimetres?)"
        )
    return array


def _number(value: Any, item: str, *, limit: float, positive: bool = True) -> float:
    if value is None:
        raise SceneError(f"{item}: required")
    return float(_vector(value, item, 1, limit=limit, positive=positive)[0])


def _check_keys(entry: Any, allowed: set[str], item: str) -> dict[str, Any]:
    if not isinstance(entry, dict):
        raise SceneError(f"{item}: expected a mapping, got {type(entry).__name__}")
    unknown = sorted(set(entry) - allowed)
    if unknown:
        raise SceneError(f"{item}.{unknown[0]}: unknown key; expected one of {', '.join(sorted(allowed))}")
    return entry


def _resolve_mesh(reference: str, base_dir: Path, item: str) -> Path:
    if reference.startswith("pybullet:"):
        import pybullet_data

        return Path(pybullet_data.getDataPath()) / reference.split(":", 1)[1]
    path = Path(reference)
    return path if path.is_absolute() else base_dir / path


def _shape(entry: Any, item: str, base_dir: Path) -> Shape:
    if not isinstance(entry, dict) or "shape" not in entry:
        raise SceneError(f"{item}.shape: required; one of {', '.join(SHAPES)}")
    kind = entry["shape"]
    if kind not in SHAPES:
        raise SceneError(f"{item}.shape: unknown shape {kind!r}; expected one of {', '.join(SHAPES)}")
    _check_keys(entry, _SHAPE_KEYS[kind], item)
    if "position" not in entry:
        raise SceneError(f"{item}.position: required ([x, y, z] metres in the arm's base frame)")
    position = _vector(entry["position"], f"{item}.position", 3, limit=_MAX_POSITION_M)
    rpy = _vector(entry.get("rpy", [0, 0, 0]), f"{item}.rpy", 3, limit=4 * math.pi)
    mass = _number(entry.get("mass", 0.1), f"{item}.mass", limit=100.0)
    pose = pose_matrix(position, rpy)
    if kind == "sphere":
        radius = _number(entry.get("radius"), f"{item}.radius", limit=_MAX_SIZE_M)
        return Shape(kind, pose, radius=radius, mass=mass, local_mesh=sphere_mesh(radius))
    if kind == "box":
        size = _vector(entry.get("size"), f"{item}.size", 3, limit=_MAX_SIZE_M, positive=True)
        return Shape(kind, pose, size=size, mass=mass, local_mesh=box_mesh(size))
    if kind == "cylinder":
        radius = _number(entry.get("radius"), f"{item}.radius", limit=_MAX_SIZE_M)
        height = _number(entry.get("height"), f"{item}.height", limit=_MAX_SIZE_M)
        return Shape(
            kind, pose, radius=radius, height=height, mass=mass, local_mesh=cylinder_mesh(radius, height)
        )
    reference = entry.get("mesh")
    if not isinstance(reference, str) or not reference:
        raise SceneError(f"{item}.mesh: required (a path to an OBJ file, or pybullet:<file>)")
    scale = _number(entry.get("scale", 1.0), f"{item}.scale", limit=1e3)
    path = _resolve_mesh(reference, base_dir, f"{item}.mesh")
    mesh = load_obj(path, f"{item}.mesh").scaled(scale)
    extent = float(np.ptp(mesh.vertices, axis=0).max())
    if extent > _MAX_SIZE_M:
        raise SceneError(
            f"{item}.scale: the mesh is {extent:.3g} m across at scale {scale:g}; lengths are metres "
            "(set scale to turn the file's units into metres)"
        )
    return Shape(kind, pose, mesh_path=path, mesh_ref=reference, scale=scale, mass=mass, local_mesh=mesh)


def _points(entry: dict[str, Any], item: str) -> np.ndarray:
    _check_keys(entry, _SHAPE_KEYS["points"], item)
    raw = entry.get("points")
    if not isinstance(raw, list) or not raw:
        raise SceneError(f"{item}.points: expected a list of [x, y, z] (metres)")
    return np.stack([_vector(p, f"{item}.points[{i}]", 3, limit=_MAX_POSITION_M) for i, p in enumerate(raw)])


def scene_from_dict(data: Any, *, base_dir: Path = Path("."), name: str = "scene") -> Scene:
    """A Scene from parsed YAML/JSON. Raises SceneError naming the item."""
    _check_keys(data, {"units", "object", "obstacles", "table", "name"}, "scene")
    units = data.get("units", "m")
    if units != "m":
        raise SceneError(f"units: {units!r} is not supported; scenes are in metres and radians (units: m)")
    if "object" not in data:
        raise SceneError("object: required (the shape to grasp)")
    target = _shape(data["object"], "object", base_dir)
    obstacles: list[Shape] = []
    clouds: list[np.ndarray] = []
    raw = data.get("obstacles") or []
    if not isinstance(raw, list):
        raise SceneError("obstacles: expected a list")
    for i, entry in enumerate(raw):
        if isinstance(entry, dict) and entry.get("shape") == "points":
            clouds.append(_points(entry, f"obstacles[{i}]"))
        else:
            obstacles.append(_shape(entry, f"obstacles[{i}]", base_dir))
    table: Table | None = Table()
    if "table" in data:
        if data["table"] is None:
            table = None
        else:
            entry = _check_keys(data["table"], {"height", "center", "size"}, "table")
            table = Table(
                height=_number(
                    entry.get("height", 0.0), "table.height", limit=_MAX_POSITION_M, positive=False
                ),
                center=_vector(entry.get("center", [0.65, 0.0]), "table.center", 2, limit=_MAX_POSITION_M),
                size=_vector(
                    entry.get("size", [0.7, 1.0]), "table.size", 2, limit=2 * _MAX_POSITION_M, positive=True
                ),
            )
    points = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    return Scene(target, tuple(obstacles), points, table, str(data.get("name", name)))


def load_scene(path: str | Path) -> Scene:
    """Read a scene file (``.yaml``/``.yml`` or ``.json``). Raises SceneError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SceneError(f"scene: file {str(path)!r} does not exist") from None
    except OSError as exc:
        raise SceneError(f"scene: cannot read {str(path)!r} ({exc.strerror})") from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:  # yaml and json raise their own error types
        raise SceneError(f"scene: {str(path)!r} does not parse ({exc})") from None
    return scene_from_dict(data, base_dir=path.parent, name=path.stem)
