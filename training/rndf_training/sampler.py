"""Training and evaluation samples, drawn the way the RNDF paper describes.

Configurations are uniform within the joint limits widened by ``limit_expansion``
(5 % by default). For every configuration and every link, ``points_per_link``
points are drawn, mixed from four kinds (fractions configurable, recorded in the
dataset manifest):

- ``surface``: on the link surface, moved along the face normal by a uniform
  offset in [-surface_band, +surface_band] (both sides; d_s = 30 mm by default);
- ``inside``: uniform inside the link (rejection sampling in its bounding box);
- ``near``: uniform in the link's bounding box grown by ``near_margin`` (0.1 m);
- ``far``: uniform in the workspace box (the robot's reach, in the base frame).

With the default mix about half of all points lie inside the robot. Link-frame
points are moved into the base frame by forward kinematics.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh

from rndf.robot import RobotDescription
from rndf_training.ground_truth import LinkDistanceField

__all__ = ["KIND_CODES", "SampleBlock", "Sampler", "SamplerConfig", "default_workspace"]

# Stored per point in the dataset (uint8).
KIND_CODES = {"surface": 0, "inside": 1, "near": 2, "far": 3}


@dataclass(frozen=True)
class SamplerConfig:
    """How points and configurations are drawn. Saved into every dataset manifest."""

    points_per_link: int = 25  # per configuration and link: 25 x 8 = 200 points per iiwa config
    limit_expansion: float = 0.05  # q uniform within the limits widened by 5 % of each range
    surface_band: float = 0.03  # d_s (m): surface points lie within this of the surface
    near_margin: float = 0.1  # (m) "near" points: link bounding box grown by this
    # Mix of point kinds, per link and configuration (normalised to sum to 1).
    # Defaults give 11 / 5 / 5 / 4 of 25 points; about half of all points end up
    # inside the robot (surface points are inside ~60 % of the time, as links overlap).
    fraction_surface: float = 0.44
    fraction_inside: float = 0.20
    fraction_near: float = 0.20
    fraction_far: float = 0.16
    # Workspace box [x0, y0, z0, x1, y1, z1] (m, base frame) for far points;
    # empty means: the robot's swept bounding box grown by near_margin.
    workspace: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.points_per_link < 1:
            raise ValueError(f"points_per_link must be >= 1, got {self.points_per_link}")
        fractions = self.fractions()
        if any(f < 0 for f in fractions.values()) or sum(fractions.values()) <= 0:
            raise ValueError(f"point-kind fractions must be >= 0 and not all 0, got {fractions}")
        for name in ("limit_expansion", "surface_band", "near_margin"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        if self.workspace and (
            len(self.workspace) != 6
            or not all(lo < hi for lo, hi in zip(self.workspace[:3], self.workspace[3:]))
        ):
            raise ValueError(f"workspace must be [x0, y0, z0, x1, y1, z1] with x0 < x1 ..., "
                             f"got {list(self.workspace)}")

    def fractions(self) -> dict[str, float]:
        return {
            "surface": self.fraction_surface,
            "inside": self.fraction_inside,
            "near": self.fraction_near,
            "far": self.fraction_far,
        }

    def counts_per_link(self) -> dict[str, int]:
        """Points of each kind per link and configuration (largest-remainder rounding)."""
        fractions = self.fractions()
        total = sum(fractions.values())
        exact = {k: self.points_per_link * f / total for k, f in fractions.items()}
        counts = {k: int(np.floor(v)) for k, v in exact.items()}
        by_remainder = sorted(exact, key=lambda k: exact[k] - counts[k], reverse=True)
        for k in by_remainder[: self.points_per_link - sum(counts.values())]:
            counts[k] += 1
        return counts

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["workspace"] = list(self.workspace)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SamplerConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown sampler settings: {sorted(unknown)}")
        d = dict(d)
        if "workspace" in d:
            d["workspace"] = tuple(d["workspace"])
        return cls(**d)


def default_workspace(robot: RobotDescription, margin: float, n_configs: int = 2000) -> np.ndarray:
    """(2, 3): bounding box of every link mesh over random configurations, grown by margin."""
    rng = np.random.default_rng(12345)
    q = torch.from_numpy(robot.sample_q(n_configs, rng))
    T = robot.forward_kinematics(q).numpy()  # (C, L, 4, 4)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for index, mesh in enumerate(robot.meshes):
        world = np.einsum("cij,vj->cvi", T[:, index, :3, :3], mesh.vertices) + T[:, index, None, :3, 3]
        lo = np.minimum(lo, world.reshape(-1, 3).min(axis=0))
        hi = np.maximum(hi, world.reshape(-1, 3).max(axis=0))
    return np.stack([lo - margin, hi + margin])


@dataclass(frozen=True, eq=False)
class SampleBlock:
    """Samples for C configurations with P points each (float32, as stored).

    q: (C, m); points: (C, P, 3) base frame; kind: (C, P) uint8 (KIND_CODES);
    source_link: (C, P) uint8, the link a point was drawn for.
    """

    q: np.ndarray
    points: np.ndarray
    kind: np.ndarray
    source_link: np.ndarray


class Sampler:
    """Draws configurations and points for one robot; see the module docstring."""

    def __init__(
        self,
        robot: RobotDescription,
        config: SamplerConfig,
        fields: list[LinkDistanceField] | None = None,
    ) -> None:
        self.robot = robot
        self.config = config
        self.fields = fields or [LinkDistanceField(m) for m in robot.meshes]
        self._trimeshes = [m.to_trimesh() for m in robot.meshes]
        if config.workspace:
            self.workspace = np.asarray(config.workspace, dtype=np.float64).reshape(2, 3)
        else:
            self.workspace = default_workspace(robot, config.near_margin)
        self.counts = config.counts_per_link()

    @property
    def points_per_config(self) -> int:
        return self.config.points_per_link * self.robot.n_links

    def _surface(self, link: int, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) link-frame points within surface_band of link's surface, both sides."""
        mesh = self._trimeshes[link]
        points, faces = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
        offset = rng.uniform(-self.config.surface_band, self.config.surface_band, size=(n, 1))
        return points + offset * mesh.face_normals[faces]

    def _inside(self, link: int, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) link-frame points uniform inside the link (rejection in its box)."""
        lower, upper = self.robot.meshes[link].bounds
        kept: list[np.ndarray] = []
        have, batch = 0, max(4 * n, 1024)
        for _ in range(1000):
            candidates = rng.uniform(lower, upper, size=(batch, 3))
            inside = candidates[self.fields[link].inside(candidates)]
            kept.append(inside)
            have += len(inside)
            if have >= n:
                return np.concatenate(kept)[:n]
            batch = min(batch * 2, 1 << 20)
        raise RuntimeError(f"link {self.robot.link_names[link]}: could not sample inside points "
                           "(is the mesh closed?)")

    def _near(self, link: int, n: int, rng: np.random.Generator) -> np.ndarray:
        lower, upper = self.robot.meshes[link].bounds
        margin = self.config.near_margin
        return rng.uniform(lower - margin, upper + margin, size=(n, 3))

    def sample(self, n_configs: int, rng: np.random.Generator) -> SampleBlock:
        """Draw ``n_configs`` configurations and their points."""
        robot, P = self.robot, self.points_per_config
        q = robot.sample_q(n_configs, rng, limit_expansion=self.config.limit_expansion)
        q = q.astype(np.float32)
        T = robot.forward_kinematics(torch.from_numpy(q.astype(np.float64))).numpy()  # (C, L, 4, 4)
        points = np.empty((n_configs, P, 3), dtype=np.float64)
        kind = np.empty((n_configs, P), dtype=np.uint8)
        source = np.empty((n_configs, P), dtype=np.uint8)
        draw = {"surface": self._surface, "inside": self._inside, "near": self._near}
        column = 0
        for link in range(robot.n_links):
            for name, count in self.counts.items():
                if count == 0:
                    continue
                n = n_configs * count
                cols = slice(column, column + count)
                if name == "far":
                    points[:, cols] = rng.uniform(*self.workspace, size=(n_configs, count, 3))
                else:
                    local = draw[name](link, n, rng).reshape(n_configs, count, 3)
                    R, t = T[:, link, :3, :3], T[:, link, :3, 3]  # (C, 3, 3), (C, 3)
                    points[:, cols] = np.einsum("cij,cnj->cni", R, local) + t[:, None, :]
                kind[:, cols] = KIND_CODES[name]
                source[:, cols] = link
                column += count
        # Shuffle points within each configuration so no order carries meaning.
        order = np.argsort(rng.random((n_configs, P)), axis=1)
        take = np.take_along_axis
        return SampleBlock(
            q=q,
            points=take(points, order[..., None], axis=1).astype(np.float32),
            kind=take(kind, order, axis=1),
            source_link=take(source, order, axis=1),
        )
