"""The paper's Table I metrics of predicted against exact signed distances: per-link RMSE of close
and far points, bias, max error, collision accuracy, the min over links, the worst / first link
ratio and the RMSE by bands of true distance; and the paper's own figures for comparison."""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise
from typing import Any

import numpy as np

from rndf_training.evaluate.stats import json_float, nanmean, rmse_in_mm
from rndf_training.thresholds import CLOSE_M

__all__ = ["BAND_EDGES_MM", "CLOSE_M", "COLLIDE_M", "PAPER_TABLE_I", "RATIO_TARGET", "DistanceAccumulator",
           "distance_metrics"]

COLLIDE_M = 0.03  # "collided": d < 30 mm (the paper's accuracy)
RATIO_TARGET = 1.5  # project target: worst-link close RMSE <= 1.5 x the first link's
# edges (mm) of the bands of true distance that the error is also broken down by: deep inside,
# inside, at the surface from either side, near, close, and far split in three (100-300 mm,
# 300-800 mm, beyond 800 mm), since far points are ~80 % of the pairs and the error of the
# distal links grows with distance (band i: edges[i-1] < d <= edges[i])
BAND_EDGES_MM = (-30.0, -10.0, 0.0, 10.0, 30.0, 100.0, 300.0, 800.0)
# The paper's Table I (KUKA iiwa, 8 links), keyed by (arch, K or None).
# Its test set is not ours: a like-for-like reference, not a pass mark.
PAPER_TABLE_I: dict[tuple[str, int | None], dict[str, float]] = {
    ("njsdf", None): {"parameters": 199658, "rmse_close_mm": 8.4, "rmse_far_mm": 11.2,
                      "link_1_close_mm": 6.4, "link_8_close_mm": 11.7, "accuracy": 0.93},
    ("multihead", None): {"parameters": 166122, "rmse_close_mm": 4.6, "rmse_far_mm": 7.4,
                          "link_1_close_mm": 3.1, "link_8_close_mm": 6.2, "accuracy": 0.96},
    ("rndf", 64): {"parameters": 95098, "rmse_close_mm": 1.7, "rmse_far_mm": 2.0,
                   "link_1_close_mm": 1.3, "link_8_close_mm": 1.7, "accuracy": 0.98},
    ("rndf", 128): {"parameters": 243466, "rmse_close_mm": 1.5, "rmse_far_mm": 1.5,
                    "link_1_close_mm": 1.3, "link_8_close_mm": 1.5, "accuracy": 0.99},
}


class DistanceAccumulator:
    """Streams (pred, true) batches into the distance metrics; see :func:`distance_metrics`.

    Sums are float64, so the result does not depend on how the samples were batched
    (up to float64 rounding).
    """

    def __init__(self, n_links: int, *, close_m: float = CLOSE_M, collide_m: float = COLLIDE_M):
        self.n_links, self.close_m, self.collide_m = n_links, close_m, collide_m
        z = lambda: np.zeros(n_links, np.float64)  # noqa: E731
        self.n = 0
        self.sq_close, self.n_close, self.sq_far, self.n_far = z(), z(), z(), z()
        self.err_sum = z()
        self.abs_err_sum = z()
        self.max_abs, self.max_abs_close = z(), z()
        self.true_collided, self.false_free, self.false_collided = z(), z(), z()
        # min over links
        self.min_n_close, self.min_sq_close = 0, 0.0
        self.min_true_collided, self.min_false_free, self.min_false_collided = 0, 0, 0
        # squared errors and counts per (band of true distance, link): (len(BAND_EDGES_MM) + 1, L)
        self.band_edges_m = np.asarray(BAND_EDGES_MM, np.float64) / 1e3
        self.sq_band = np.zeros((len(BAND_EDGES_MM) + 1, n_links), np.float64)
        self.n_band = np.zeros((len(BAND_EDGES_MM) + 1, n_links), np.int64)

    def update(self, pred: np.ndarray, true: np.ndarray) -> None:
        """pred, true: (N, L) signed distances in metres for the same N samples."""
        pred = np.asarray(pred, np.float64)
        true = np.asarray(true, np.float64)
        if pred.shape != true.shape or pred.ndim != 2 or pred.shape[1] != self.n_links:
            raise ValueError(f"pred and true must both have shape (N, {self.n_links}), "
                             f"got {pred.shape} and {true.shape}")
        if pred.shape[0] == 0:
            return
        err = pred - true
        sq = err**2
        close = np.abs(true) <= self.close_m
        self.n += pred.shape[0]
        self.sq_close += np.where(close, sq, 0.0).sum(0)
        self.sq_far += np.where(close, 0.0, sq).sum(0)
        self.n_close += close.sum(0)
        self.n_far += (~close).sum(0)
        self.err_sum += err.sum(0)
        # each (sample, link) pair's cell of the (band, link) table, flattened: band * L + link
        band = np.digitize(true, self.band_edges_m, right=True)  # (N, L)
        cell = (band * self.n_links + np.arange(self.n_links)).ravel()
        shape, size = self.sq_band.shape, self.sq_band.size
        self.sq_band += np.bincount(cell, weights=sq.ravel(), minlength=size).reshape(shape)
        self.n_band += np.bincount(cell, minlength=size).reshape(shape)
        abs_err = np.abs(err)
        self.abs_err_sum += abs_err.sum(0)
        self.max_abs = np.fmax(self.max_abs, abs_err.max(0))
        self.max_abs_close = np.fmax(self.max_abs_close, np.where(close, abs_err, 0.0).max(0))
        t_col, p_col = true < self.collide_m, pred < self.collide_m
        self.true_collided += t_col.sum(0)
        self.false_free += (t_col & ~p_col).sum(0)
        self.false_collided += (~t_col & p_col).sum(0)

        t_min, p_min = true.min(1), pred.min(1)
        min_close = np.abs(t_min) <= self.close_m
        self.min_n_close += int(min_close.sum())
        self.min_sq_close += float(((p_min - t_min)[min_close] ** 2).sum())
        t_col, p_col = t_min < self.collide_m, p_min < self.collide_m
        self.min_true_collided += int(t_col.sum())
        self.min_false_free += int((t_col & ~p_col).sum())
        self.min_false_collided += int((~t_col & p_col).sum())

    def result(self, link_names: Sequence[str] | None = None) -> dict[str, Any]:
        """The metrics dict (JSON-safe; NaN becomes None). Keys:

        per_link: one dict per link: n, n_close, n_far, rmse_mm, rmse_close_mm, rmse_far_mm,
            mae_mm, bias_mm, max_abs_error_mm, max_abs_error_close_mm, accuracy, collided_true,
            false_free (collided but predicted free), false_collided;
        mean_of_links: the mean over links of the per-link figures (links without points
            of a class are skipped);
        pooled: RMSE over every (sample, link) pair of the class, and MAE and accuracy over all
            pairs;
        max_abs_error_mm: the largest over links;
        min_over_links: the same for min_l d (the robot's distance): n, n_close,
            rmse_close_mm, accuracy, collided_true, false_free, false_collided;
        close_rmse_ratio: worst-link close RMSE / first-link close RMSE, with the target;
        by_band: the RMSE in bands of true distance (edges_mm, BAND_EDGES_MM; band i holds
            edges[i-1] < d <= edges[i], the first and last open): labels, per_link (n and
            rmse_mm per band) and pooled over links.
        """
        L = self.n_links
        names = list(link_names) if link_names is not None else [f"link_{i}" for i in range(L)]
        if len(names) != L:
            raise ValueError(f"{len(names)} link names for {L} links")
        n = self.n
        rmse_close = rmse_in_mm(self.sq_close, self.n_close)
        rmse_far = rmse_in_mm(self.sq_far, self.n_far)
        rmse_all = rmse_in_mm(self.sq_close + self.sq_far, np.full(L, n))
        wrong = self.false_free + self.false_collided
        accuracy = np.where(n > 0, 1.0 - wrong / max(n, 1), np.nan)
        max_abs = np.where(n > 0, self.max_abs * 1e3, np.nan)
        per_link = []
        for i, name in enumerate(names):
            per_link.append({
                "link": name,
                "n": int(n),
                "n_close": int(self.n_close[i]),
                "n_far": int(self.n_far[i]),
                "rmse_mm": json_float(rmse_all[i]),
                "rmse_close_mm": json_float(rmse_close[i]),
                "rmse_far_mm": json_float(rmse_far[i]),
                "mae_mm": json_float(self.abs_err_sum[i] / n * 1e3) if n else None,
                "bias_mm": json_float(self.err_sum[i] / n * 1e3) if n else None,
                "max_abs_error_mm": json_float(max_abs[i]),
                "max_abs_error_close_mm": (json_float(self.max_abs_close[i] * 1e3) if self.n_close[i]
                                           else None),
                "accuracy": json_float(accuracy[i]),
                "collided_true": int(self.true_collided[i]),
                "false_free": int(self.false_free[i]),
                "false_collided": int(self.false_collided[i]),
            })
        pairs = n * L
        pooled = {
            "n_close": int(self.n_close.sum()),
            "n_far": int(self.n_far.sum()),
            "rmse_mm": json_float(rmse_in_mm((self.sq_close + self.sq_far).sum(), pairs)),
            "rmse_close_mm": json_float(rmse_in_mm(self.sq_close.sum(), self.n_close.sum())),
            "rmse_far_mm": json_float(rmse_in_mm(self.sq_far.sum(), self.n_far.sum())),
            "mae_mm": json_float(self.abs_err_sum.sum() / pairs * 1e3) if pairs else None,
            "accuracy": json_float(1.0 - wrong.sum() / pairs) if pairs else None,
        }
        mean_of_links = {
            "rmse_mm": json_float(nanmean(rmse_all)),
            "rmse_close_mm": json_float(nanmean(rmse_close)),
            "rmse_far_mm": json_float(nanmean(rmse_far)),
            "accuracy": json_float(nanmean(accuracy)),
        }
        min_wrong = self.min_false_free + self.min_false_collided
        min_over_links = {
            "n": int(n),
            "n_close": int(self.min_n_close),
            "rmse_close_mm": json_float(rmse_in_mm(self.min_sq_close, self.min_n_close)),
            "accuracy": json_float(1.0 - min_wrong / n) if n else None,
            "collided_true": int(self.min_true_collided),
            "false_free": int(self.min_false_free),
            "false_collided": int(self.min_false_collided),
        }
        ratio: dict[str, Any] = {"value": None, "worst_link": None, "first_link": names[0],
                                 "target": RATIO_TARGET, "met": None}
        if np.isfinite(rmse_close).any() and np.isfinite(rmse_close[0]) and rmse_close[0] > 0:
            worst = int(np.nanargmax(rmse_close))
            value = float(rmse_close[worst] / rmse_close[0])
            ratio.update(value=value, worst_link=names[worst], met=bool(value <= RATIO_TARGET))
        return {
            "close_threshold_mm": self.close_m * 1e3,
            "collision_threshold_mm": self.collide_m * 1e3,
            "n_samples": int(n),
            "per_link": per_link,
            "mean_of_links": mean_of_links,
            "pooled": pooled,
            "max_abs_error_mm": json_float(np.nanmax(max_abs)) if n and np.isfinite(max_abs).any() else None,
            "min_over_links": min_over_links,
            "close_rmse_ratio": ratio,
            "by_band": self._band_result(names),
        }

    def _band_result(self, names: Sequence[str]) -> dict[str, Any]:
        edges = [float(e) for e in BAND_EDGES_MM]
        labels = ([f"<= {edges[0]:g}"] + [f"({lo:g}, {hi:g}]" for lo, hi in pairwise(edges)]
                  + [f"> {edges[-1]:g}"])
        rmse = rmse_in_mm(self.sq_band, self.n_band)  # (bands, L)
        pooled = rmse_in_mm(self.sq_band.sum(1), self.n_band.sum(1))
        return {
            "edges_mm": edges,
            "labels": labels,
            "per_link": [{"link": name, "n": [int(c) for c in self.n_band[:, i]],
                          "rmse_mm": [json_float(r) for r in rmse[:, i]]} for i, name in enumerate(names)],
            "pooled": {"n": [int(c) for c in self.n_band.sum(1)], "rmse_mm": [json_float(r) for r in pooled]},
        }


def distance_metrics(pred: np.ndarray, true: np.ndarray, link_names: Sequence[str] | None = None,
                     *, close_m: float = CLOSE_M, collide_m: float = COLLIDE_M) -> dict[str, Any]:
    """Distance metrics of predictions against exact labels.

    pred, true: (N, L) signed distances in metres (negative inside) -> the dict of
    :meth:`DistanceAccumulator.result` (RMSEs and errors in mm).
    """
    pred = np.asarray(pred)
    if pred.ndim != 2:
        raise ValueError(f"pred must have shape (N, L), got {pred.shape}")
    acc = DistanceAccumulator(pred.shape[1], close_m=close_m, collide_m=collide_m)
    acc.update(pred, true)
    return acc.result(link_names)
