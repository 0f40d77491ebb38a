"""Per-link triangle meshes, expressed in each link's own frame.

A URDF link may carry several collision or visual elements (meshes and
primitives), each with its own origin and scale; :func:`load_link_mesh` joins
them into one triangle mesh in the link frame and records what is wrong with
it (not watertight, several bodies) so that callers can decide. The ground
truth takes its sign from a winding number, which tolerates small holes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import trimesh

from rndf.assets import RobotAssetError, resolve_mesh_uri

__all__ = ["LinkMesh", "load_link_mesh", "origin_matrix"]

@dataclass(frozen=True, eq=False)
class LinkMesh:
    """One link's surface in the link frame (metres).

    vertices: (V, 3) float64; faces: (F, 3) int64.
    """

    link: str
    vertices: np.ndarray
    faces: np.ndarray
    sources: tuple[str, ...]
    watertight: bool
    n_bodies: int

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3): the axis-aligned box [min, max] of the vertices in the link frame."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def to_trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def problems(self) -> list[str]:
        """Human-readable list of what is wrong with this mesh (empty when nothing)."""
        out = []
        if not self.watertight:
            out.append("not watertight (sign taken from a winding number)")
        if self.n_bodies > 1:
            out.append(f"{self.n_bodies} separate bodies")
        return out


def origin_matrix(xyz: Sequence[float] | None, rpy: Sequence[float] | None) -> np.ndarray:
    """(4, 4) homogeneous transform of a URDF ``<origin xyz rpy>`` (fixed-axis roll-pitch-yaw)."""
    T = np.eye(4)
    if rpy is not None:
        roll, pitch, yaw = rpy
        T[:3, :3] = trimesh.transformations.euler_matrix(  # type: ignore[no-untyped-call]
            roll, pitch, yaw, axes="sxyz"
        )[:3, :3]
    if xyz is not None:
        T[:3, 3] = xyz
    return T


def _element_mesh(
    element: Any, urdf_dir: Path, package_map: Mapping[str, Path]
) -> tuple[trimesh.Trimesh, str]:
    """One URDF visual/collision element as a mesh in the link frame, and its source."""
    geometry = element.geometry
    kind = type(geometry).__name__
    if kind == "Mesh":
        path = resolve_mesh_uri(geometry.filename, urdf_dir, package_map)
        try:
            mesh = trimesh.load(path, force="mesh", process=True)
        except Exception as exc:  # trimesh raises many types for bad files
            raise RobotAssetError(f"cannot read mesh file {path}: {exc}") from exc
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise RobotAssetError(f"mesh file {path} holds no triangles")
        mesh = mesh.copy()
        if geometry.scale is not None:
            mesh.apply_scale(np.asarray(geometry.scale, dtype=np.float64))  # type: ignore[no-untyped-call]
        source = str(path)
    elif kind == "Box":
        mesh, source = trimesh.creation.box(extents=geometry.size), f"box{list(geometry.size)}"
    elif kind == "Sphere":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=geometry.radius)
        source = f"sphere(r={geometry.radius})"
    elif kind == "Cylinder":
        mesh = trimesh.creation.cylinder(radius=geometry.radius, height=geometry.length, sections=64)
        source = f"cylinder(r={geometry.radius}, l={geometry.length})"
    else:
        raise RobotAssetError(f"unsupported URDF geometry {kind!r}")
    origin = element.origin
    T_link_element = origin_matrix(
        origin.xyz if origin is not None else None, origin.rpy if origin is not None else None
    )
    mesh.apply_transform(T_link_element)
    return mesh, source


def load_link_mesh(
    link: Any, geometry: str, urdf_dir: Path, package_map: Mapping[str, Path]
) -> LinkMesh | None:
    """The mesh of a ``urdf_parser_py`` link from its ``geometry`` ("collision" or "visual").

    Returns None for a link without any such geometry.
    """
    if geometry not in ("collision", "visual"):
        raise ValueError(f"geometry must be 'collision' or 'visual', got {geometry!r}")
    elements = link.collisions if geometry == "collision" else link.visuals
    elements = [e for e in elements if e.geometry is not None]
    if not elements:
        return None
    parts = [_element_mesh(e, urdf_dir, package_map) for e in elements]
    # several triangle meshes concatenate into one (trimesh types the result as any Geometry)
    mesh = parts[0][0]
    if len(parts) > 1:
        mesh = cast(trimesh.Trimesh, trimesh.util.concatenate([m for m, _ in parts]))
    bodies = len(mesh.split(only_watertight=False))
    result = LinkMesh(
        link=link.name,
        vertices=np.ascontiguousarray(mesh.vertices, dtype=np.float64),
        faces=np.ascontiguousarray(mesh.faces, dtype=np.int64),
        sources=tuple(s for _, s in parts),
        watertight=bool(mesh.is_watertight),
        n_bodies=bodies,
    )
    return result
