"""Numbers for reports: JSON-safe floats, RMSE in mm, NaN-aware means, percentile summaries."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["json_float", "nanmean", "percentile_summary", "rmse_in_mm"]


def json_float(x: Any) -> float | None:
    """A float for JSON: None for NaN / infinity / None."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def rmse_in_mm(sq_sum: np.ndarray | float, n: np.ndarray | float) -> np.ndarray:
    """sqrt(sq_sum / n) in mm, NaN where n == 0."""
    sq_sum, n = np.asarray(sq_sum, np.float64), np.asarray(n, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(n > 0, np.sqrt(sq_sum / np.maximum(n, 1)) * 1e3, np.nan)


def nanmean(x: Sequence[float] | np.ndarray) -> float:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def percentile_summary(x: np.ndarray) -> dict[str, float | int | None]:
    """median / mean / p10 / p90 of a 1-D array (None when empty)."""
    x = np.asarray(x, np.float64)
    if x.size == 0:
        return {"n": 0, "median": None, "mean": None, "p10": None, "p90": None}
    return {"n": int(x.size), "median": json_float(np.median(x)), "mean": json_float(x.mean()),
            "p10": json_float(np.percentile(x, 10)), "p90": json_float(np.percentile(x, 90))}
