"""Randomised scenes from a seed: an object from PyBullet's bundled data or a primitive,
scaled to the hand for the grasp type, on a table in front of the arm, with 1-3 obstacles
around it and near the arm's path.

    scenes = generate_scenes("power", 50, seed=0)   # the same 50 scenes for every backend

The scenes are built as scene dictionaries and read back through `scene_from_dict`, so a
generated scene saved as YAML (``Scene.to_dict``) is the same scene.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from rndf_grasp.meshes import load_obj
from rndf_grasp.scene import Scene, pose_matrix, scene_from_dict

__all__ = ["GRASP_TYPES", "PYBULLET_OBJECTS", "PYBULLET_RANDOM_OBJECTS", "generate_scene", "generate_scenes"]

GRASP_TYPES = ("pinch", "power", "wrap")

# OBJ files shipped in pybullet_data (mesh units vary: each is scaled to the size drawn below):
# the named objects, and the random objects it ships (drawn as one more kind, one of ten)
PYBULLET_OBJECTS = (
    "duck.obj",
    "bunny.obj",
    "soccerball.obj",
    "objects/mug.obj",
    "lego/lego.obj",
    "teddy2_VHACD_CHs.obj",
)
PYBULLET_RANDOM_OBJECTS = tuple(f"random_urdfs/{i:03d}/{i:03d}.obj" for i in range(10))
# longest extent of the object (m) by grasp type: fingertips, a fist, the hand and forearm
_SIZE_M = {"pinch": (0.035, 0.05), "power": (0.07, 0.09), "wrap": (0.16, 0.22)}
_TABLE = {"height": 0.0, "center": [0.65, 0.0], "size": [0.7, 1.0]}


def _mesh_entry(rng: np.random.Generator, size: float, position_xy: np.ndarray) -> dict:
    import pybullet_data

    kind = int(rng.integers(len(PYBULLET_OBJECTS) + 1))
    if kind < len(PYBULLET_OBJECTS):
        name = PYBULLET_OBJECTS[kind]
    else:
        name = PYBULLET_RANDOM_OBJECTS[rng.integers(len(PYBULLET_RANDOM_OBJECTS))]
    mesh = load_obj(Path(pybullet_data.getDataPath()) / name, "object.mesh")
    scale = size / float(np.ptp(mesh.vertices, axis=0).max())
    rpy = [0.0, 0.0, float(rng.uniform(-math.pi, math.pi))]
    posed = mesh.scaled(scale).transformed(pose_matrix(np.zeros(3), np.asarray(rpy)))
    low, high = posed.bounds
    offset = np.array([*(position_xy - 0.5 * (low[:2] + high[:2])), _TABLE["height"] - low[2] + 1e-3])
    return {
        "shape": "mesh",
        "mesh": f"pybullet:{name}",
        "scale": round(scale, 6),
        "position": offset.round(5).tolist(),
        "rpy": rpy,
        "mass": 0.1,
    }


def _primitive_entry(kind: str, rng: np.random.Generator, size: float, position_xy: np.ndarray) -> dict:
    z0 = _TABLE["height"] + 1e-3
    yaw = float(rng.uniform(-math.pi, math.pi))
    if kind == "sphere":
        r = 0.5 * size
        return {
            "shape": "sphere",
            "radius": round(r, 4),
            "position": [*position_xy.round(4).tolist(), z0 + r],
        }
    if kind == "box":
        dims = np.array([size, rng.uniform(0.5, 1.0) * size, rng.uniform(0.6, 1.0) * size]).round(4)
        return {
            "shape": "box",
            "size": dims.tolist(),
            "position": [*position_xy.round(4).tolist(), z0 + dims[2] / 2],
            "rpy": [0.0, 0.0, yaw],
        }
    r, h = round(rng.uniform(0.3, 0.45) * size, 4), round(size, 4)
    return {
        "shape": "cylinder",
        "radius": r,
        "height": h,
        "position": [*position_xy.round(4).tolist(), z0 + h / 2],
    }


def _obstacles(rng: np.random.Generator, object_xy: np.ndarray, object_size: float) -> list[dict]:
    """1-3 primitives: on the table around the object, or floating near the arm's path
    (between the arm's base and the object, above the table)."""
    out = []
    for _ in range(int(rng.integers(1, 4))):
        kind = ("sphere", "box", "cylinder")[rng.integers(3)]
        size = float(rng.uniform(0.04, 0.08))
        if rng.random() < 0.6:  # on the table, beside the object
            angle = rng.uniform(-math.pi, math.pi)
            gap = 0.5 * object_size + 0.5 * size + rng.uniform(0.10, 0.18)
            xy = object_xy + gap * np.array([math.cos(angle), math.sin(angle)])
            entry = _primitive_entry(kind, rng, size, xy)
        else:  # near the arm's path: part way from the base to the object, raised
            t = rng.uniform(0.35, 0.6)
            xy = t * object_xy + rng.normal(0, 0.06, 2) + np.array([0.0, rng.choice([-1, 1]) * 0.18])
            entry = _primitive_entry(kind, rng, size, xy)
            entry["position"][2] += float(rng.uniform(0.25, 0.4))
        entry["mass"] = 1.0
        out.append(entry)
    return out


def generate_scene(grasp_type: str, rng: np.random.Generator, name: str) -> Scene:
    if grasp_type not in GRASP_TYPES:
        raise ValueError(f"grasp type {grasp_type!r}: expected one of {', '.join(GRASP_TYPES)}")
    low, high = _SIZE_M[grasp_type]
    size = float(rng.uniform(low, high))
    xy = np.array([rng.uniform(0.5, 0.68), rng.uniform(-0.22, 0.22)])
    if grasp_type == "wrap":
        kind = ("sphere", "box", "cylinder")[rng.integers(3)]
        target = _primitive_entry(kind, rng, size, xy)
    elif rng.random() < 0.6:
        target = _mesh_entry(rng, size, xy)
    else:
        target = _primitive_entry(("sphere", "box", "cylinder")[rng.integers(3)], rng, size, xy)
    data = {
        "units": "m",
        "name": name,
        "object": target,
        "table": _TABLE,
        "obstacles": _obstacles(rng, xy, size),
    }
    return scene_from_dict(data, name=name)


def generate_scenes(grasp_type: str, n: int, seed: int) -> list[Scene]:
    """``n`` scenes for ``grasp_type``; the same seed gives the same scenes."""
    rng = np.random.default_rng([seed, GRASP_TYPES.index(grasp_type) if grasp_type in GRASP_TYPES else 99])
    return [generate_scene(grasp_type, rng, f"{grasp_type}-{seed}-{i:03d}") for i in range(n)]
