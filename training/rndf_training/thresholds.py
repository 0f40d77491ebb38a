"""Distance thresholds shared by training, evaluation, the benchmark and the data reports."""

from __future__ import annotations

__all__ = ["CLOSE_M"]

# "close" points: |d| <= 100 mm, the paper's split of its Table I into close and far
# (training's close weight and oversampling, the evaluation's and the benchmark's close RMSE)
CLOSE_M = 0.1
