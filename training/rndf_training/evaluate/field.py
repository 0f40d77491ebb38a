"""What the Jacobian and isosurface checks need of the exact field."""

from __future__ import annotations

from typing import Protocol

import numpy as np

__all__ = ["GroundTruth"]


class GroundTruth(Protocol):
    """What the Jacobian and isosurface checks need of the exact field
    (:class:`rndf_training.ground_truth.RobotDistanceField` or a test stub)."""

    def signed_distances(self, q: np.ndarray, points: np.ndarray) -> np.ndarray:
        """q (C, m), points (C, P, 3) -> (C, P, L) float64 metres."""
        ...
