"""Robot descriptions: joints, limits, links, batched forward kinematics and link meshes.

    robot = RobotDescription.load("iiwa")          # a preset
    robot = RobotDescription.load("my.urdf", package_map={"my_pkg": "/opt/my_pkg"})
    T_base_link = robot.forward_kinematics(q)      # q (B, m) -> (B, L, 4, 4)

Links are the links that carry geometry, in the URDF's order; joints are the
movable joints in pytorch-kinematics' order (the order of ``q``'s columns).
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rndf.assets import PRESETS, RobotAssetError, resolve_preset
from rndf.meshes import LinkMesh, load_link_mesh

__all__ = ["RobotAssetError", "RobotDescription", "check_finite"]

logger = logging.getLogger(__name__)


def check_finite(name: str, x: torch.Tensor | np.ndarray) -> None:
    """Raise ValueError naming ``name`` when ``x`` holds NaN or infinity."""
    finite = torch.isfinite(x).all() if isinstance(x, torch.Tensor) else np.isfinite(x).all()
    if not bool(finite):
        raise ValueError(f"{name} contains NaN or infinite values")


def _parse_urdf(urdf_text: str) -> Any:
    # pytorch-kinematics bundles a copy of urdf_parser_py; it is the parser its chains use.
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    return URDF.from_xml_string(urdf_text)


@dataclass(frozen=True, eq=False)
class RobotDescription:
    """Everything the model core needs to know about one robot.

    Attributes:
        name: preset name or the URDF file's stem.
        urdf_text: the URDF as read (saved into checkpoints).
        joint_names: (m,) movable joints, the column order of ``q``.
        joint_limits: (m, 2) float64 [lower, upper] in radians (or metres for prismatic).
        link_names: (L,) links with geometry, the order of distance outputs.
        meshes: (L,) one mesh per link, in that link's frame.
        geometry: which URDF geometry the meshes come from ("collision" or "visual").
    """

    name: str
    urdf_path: Path | None
    urdf_text: str
    joint_names: tuple[str, ...]
    joint_limits: np.ndarray
    link_names: tuple[str, ...]
    meshes: tuple[LinkMesh, ...]
    geometry: str

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(
        cls,
        robot: str | os.PathLike[str],
        *,
        package_map: Mapping[str, str | os.PathLike[str]] | None = None,
        geometry: str | None = None,
        links: tuple[str, ...] | None = None,
    ) -> RobotDescription:
        """Load a preset (``"iiwa"``, ``"allegro"``) or a URDF file.

        Args:
            robot: preset name or path to a ``.urdf`` file.
            package_map: ``{package: directory}`` for ``package://`` mesh URIs (URDF files only).
            geometry: "collision" or "visual"; default: the preset's choice, else "collision".
            links: restrict to these links (in this order); default: every link with geometry.
        """
        robot_str = os.fspath(robot)
        if robot_str in PRESETS:
            preset = resolve_preset(robot_str)
            name, urdf_path = preset.name, preset.urdf_path
            pmap = {**preset.package_map, **{k: Path(v) for k, v in (package_map or {}).items()}}
            geometry = geometry or preset.geometry
        elif robot_str.lower().endswith((".urdf", ".xml")) or Path(robot_str).is_file():
            urdf_path = Path(robot_str)
            if not urdf_path.is_file():
                raise RobotAssetError(f"URDF file not found: {urdf_path}")
            name = urdf_path.stem
            pmap = {k: Path(v) for k, v in (package_map or {}).items()}
            geometry = geometry or "collision"
        else:
            resolve_preset(robot_str)  # raises, listing the presets
            raise AssertionError("unreachable")
        urdf_text = urdf_path.read_text()
        return cls.from_urdf_text(
            urdf_text,
            name=name,
            urdf_dir=urdf_path.parent,
            package_map=pmap,
            geometry=geometry,
            links=links,
            urdf_path=urdf_path,
        )

    @classmethod
    def from_urdf_text(
        cls,
        urdf_text: str,
        *,
        name: str,
        urdf_dir: Path,
        package_map: Mapping[str, Path] | None = None,
        geometry: str = "collision",
        links: tuple[str, ...] | None = None,
        urdf_path: Path | None = None,
    ) -> RobotDescription:
        try:
            model = _parse_urdf(urdf_text)
        except Exception as exc:  # the parser raises assorted errors on bad XML
            raise RobotAssetError(f"cannot parse the URDF of {name!r}: {exc}") from exc
        chain = _build_chain(urdf_text)
        joint_names = tuple(chain.get_joint_parameter_names())
        lower, upper = chain.get_joint_limits()
        joint_limits = np.stack([np.asarray(lower), np.asarray(upper)], axis=1).astype(np.float64)

        urdf_links = {link.name: link for link in model.links}
        chain_links = set(chain.get_link_names())
        meshes: list[LinkMesh] = []
        wanted = links if links is not None else [link.name for link in model.links]
        for link_name in wanted:
            if link_name not in urdf_links:
                raise RobotAssetError(f"link {link_name!r} is not in the URDF of {name!r}")
            mesh = load_link_mesh(urdf_links[link_name], geometry, urdf_dir, package_map or {})
            if mesh is None:
                if links is not None:
                    raise RobotAssetError(f"link {link_name!r} has no {geometry} geometry")
                continue
            if link_name not in chain_links:
                raise RobotAssetError(f"link {link_name!r} is not reachable in the kinematic tree")
            meshes.append(mesh)
        if not meshes:
            raise RobotAssetError(f"the URDF of {name!r} has no link with {geometry} geometry")
        description = cls(
            name=name,
            urdf_path=urdf_path,
            urdf_text=urdf_text,
            joint_names=joint_names,
            joint_limits=joint_limits,
            link_names=tuple(m.link for m in meshes),
            meshes=tuple(meshes),
            geometry=geometry,
        )
        _report_mesh_problems(description)
        return description

    # --------------------------------------------------------------- properties
    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_links(self) -> int:
        return len(self.link_names)

    @cached_property
    def urdf_sha256(self) -> str:
        return hashlib.sha256(self.urdf_text.encode()).hexdigest()

    def mesh_report(self) -> list[dict[str, Any]]:
        """One row per link: faces, vertices, watertight, bodies, sources."""
        return [
            {
                "link": m.link,
                "faces": len(m.faces),
                "vertices": len(m.vertices),
                "watertight": m.watertight,
                "bodies": m.n_bodies,
                "sources": list(m.sources),
            }
            for m in self.meshes
        ]

    # --------------------------------------------------------------- kinematics
    def chain(self, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> Any:
        """The pytorch-kinematics chain on ``device`` in ``dtype`` (cached per pair)."""
        key = (dtype, str(torch.device(device)))
        cache = self.__dict__.setdefault("_chains", {})
        if key not in cache:
            cache[key] = _build_chain(self.urdf_text).to(dtype=dtype, device=device)
        return cache[key]

    def check_q(self, q: torch.Tensor) -> None:
        """Raise ValueError unless ``q`` is a finite (B, m) tensor."""
        if q.ndim != 2 or q.shape[1] != self.n_joints:
            raise ValueError(
                f"q must have shape (B, {self.n_joints}) for {self.name}, got {tuple(q.shape)}"
            )
        check_finite("q", q)

    def forward_kinematics(self, q: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Poses of the geometry links in the robot base frame.

        q: (B, m) joint values -> T_base_link: (B, L, 4, 4), same dtype and device as q
        (numpy input gives a float64 CPU tensor).
        """
        if isinstance(q, np.ndarray):
            q = torch.from_numpy(np.asarray(q, dtype=np.float64))
        self.check_q(q)
        chain = self.chain(q.dtype, q.device)
        if q.shape[0] == 0:
            return torch.empty(0, self.n_links, 4, 4, dtype=q.dtype, device=q.device)
        frames = chain.forward_kinematics(q)
        # (L, B, 4, 4) -> (B, L, 4, 4)
        return torch.stack([frames[name].get_matrix() for name in self.link_names], dim=1)

    def sample_q(
        self, n: int, rng: np.random.Generator, *, limit_expansion: float = 0.0
    ) -> np.ndarray:
        """(n, m) float64 configurations uniform within the limits widened by
        ``limit_expansion`` (a fraction of each joint's range, split over both ends)."""
        lower, upper = self.joint_limits[:, 0], self.joint_limits[:, 1]
        pad = 0.5 * limit_expansion * (upper - lower)
        return rng.uniform(lower - pad, upper + pad, size=(n, self.n_joints))


def _build_chain(urdf_text: str) -> Any:
    import pytorch_kinematics as pk

    try:
        return pk.build_chain_from_urdf(urdf_text)
    except Exception as exc:  # pytorch-kinematics raises assorted errors on bad trees
        raise RobotAssetError(f"cannot build a kinematic chain from the URDF: {exc}") from exc


# (robot name, URDF sha256, geometry) of the robots whose mesh problems were reported in this
# process: a description loaded again (every train and eval command loads its robot a few times)
# says nothing more
_REPORTED_MESH_PROBLEMS: set[tuple[str, str, str]] = set()


def _report_mesh_problems(robot: RobotDescription) -> None:
    """One short WARNING per robot and process for meshes that are not watertight or have several
    bodies; the per-link details at DEBUG (``-v`` on the command lines)."""
    flawed = [m for m in robot.meshes if m.problems()]
    if not flawed:
        return
    key = (robot.name, robot.urdf_sha256, robot.geometry)
    details = "; ".join(f"{m.link}: {', '.join(m.problems())}" for m in flawed)
    if key not in _REPORTED_MESH_PROBLEMS:
        _REPORTED_MESH_PROBLEMS.add(key)
        n, leaky = len(robot.meshes), sum(not m.watertight for m in flawed)
        several = sum(m.n_bodies > 1 for m in flawed)
        parts = [f"{leaky} of {n} link meshes are not watertight (signs from a winding number)"]
        parts = parts if leaky else []
        parts += [f"{several} of {n} have several bodies"] if several else []
        logger.warning("%s: %s; details with -v (DEBUG)", robot.name, ", ".join(parts))
    logger.debug("%s link mesh problems: %s", robot.name, details)
