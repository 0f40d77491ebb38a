"""The settings of one evaluation."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from rndf_training.evaluate.metrics import CLOSE_M, COLLIDE_M

__all__ = ["EvalConfig"]


@dataclass(frozen=True)
class EvalConfig:
    """Settings of one evaluation (saved into report.json)."""

    chunk_size: int = 16384  # (q, p) samples per forward pass
    close_m: float = CLOSE_M  # close / far split on |d_true| (m)
    collide_m: float = COLLIDE_M  # collided when d < this (m)
    jacobian_samples: int = 500  # samples for the Jacobian check (0: skip it)
    jacobian_h: float = 1e-4  # central-difference step (rad)
    jacobian_min_m: float = 0.002  # Jacobian pairs need jacobian_min_m < |d_true| ...
    jacobian_max_m: float = CLOSE_M  # ... <= jacobian_max_m (the close points)
    iso_configs: int = 3  # configurations in isosurface.png (0: no figure)
    iso_resolution: int = 80  # grid points per axis for marching cubes
    iso_margin_m: float = 0.05  # grid box: posed robot's bounding box grown by this (m)
    iso_max_triangles: int = 40000  # per panel; more are decimated (a random subset) when drawn
    seed: int = 0  # draws the Jacobian samples and the isosurface configurations

    def __post_init__(self) -> None:
        if self.chunk_size < 1:
            raise ValueError(f"chunk size must be >= 1, got {self.chunk_size}")
        if self.jacobian_samples < 0:
            raise ValueError(f"--jacobian-samples must be >= 0, got {self.jacobian_samples}")
        if self.iso_configs < 0:
            raise ValueError(f"--iso-configs must be >= 0, got {self.iso_configs}")
        if self.iso_resolution < 4:
            raise ValueError(f"--iso-resolution must be >= 4, got {self.iso_resolution}")
        if not 0 < self.jacobian_h < 0.1:
            raise ValueError(f"the finite-difference step must be in (0, 0.1) rad, got {self.jacobian_h}")
        if not 0 <= self.jacobian_min_m < self.jacobian_max_m:
            raise ValueError("the Jacobian band needs 0 <= jacobian_min_m < jacobian_max_m")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
