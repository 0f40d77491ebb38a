"""The shared (q, p) sample set drawn from a held-out dataset, and the accuracy of any method's
distances on it against the dataset's exact labels."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rndf_training.thresholds import CLOSE_M

__all__ = ["CLOSE_M", "accuracy", "load_samples"]


def load_samples(data: Path, n: int, seed: int) -> dict[str, Any]:
    """``n`` (q, p, sdf) samples drawn without replacement (with, if the set is smaller)."""
    from rndf_training.dataset import Dataset

    dataset = Dataset(data)
    arrays = dataset.load(("q", "points", "sdf"))
    q, points, sdf = arrays["q"], arrays["points"], arrays["sdf"]
    n_configs, n_points = points.shape[:2]
    total = n_configs * n_points
    rng = np.random.default_rng(seed)
    index = rng.choice(total, size=n, replace=total < n)
    return {
        "dataset": dataset,
        "q": np.ascontiguousarray(q[index // n_points], np.float32),  # (n, m)
        "p": np.ascontiguousarray(points.reshape(-1, 3)[index], np.float32),  # (n, 3)
        "sdf": np.ascontiguousarray(sdf.reshape(total, -1)[index], np.float64),  # (n, L)
        "index": index,
    }


def accuracy(pred: np.ndarray, truth: np.ndarray) -> dict[str, Any]:
    """Errors of predicted against exact signed distances, (n, L) each, metres."""
    err = np.asarray(pred, np.float64) - truth
    close = np.abs(truth) <= CLOSE_M
    sign_errors = int(((pred < 0) != (truth < 0)).sum())

    def rmse(mask: np.ndarray | None = None) -> float | None:
        e = err if mask is None else err[mask]
        return float(np.sqrt(np.mean(e**2))) if e.size else None

    return {
        "samples": int(err.shape[0]),
        "n": int(err.size),
        "rmse_m": rmse(),
        "rmse_close_m": rmse(close),
        "rmse_far_m": rmse(~close),
        "max_abs_error_m": float(np.abs(err).max()) if err.size else None,
        "sign_errors": sign_errors,
        "sign_error_rate": sign_errors / err.size if err.size else None,
    }
