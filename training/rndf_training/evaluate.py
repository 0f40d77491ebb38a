"""Model evaluation: the paper's Table I metrics for any checkpoint on a held-out dataset.

    rndf-train eval --model runs/iiwa-rndf-k64/best.safetensors --data data/iiwa-test

What is computed (all distances in metres inside, reported in mm):

1. **Distance error** per link, over every (q, p) sample of the test set: RMSE for
   *close* points (|d_true| <= 100 mm for that link) and *far* points (|d_true| > 100 mm),
   bias, max absolute error, and the accuracy of classifying "collided" (d < 30 mm,
   predicted vs true). Averages over links come two ways, both reported:
   ``mean_of_links`` (the mean of the per-link RMSEs, what the paper's "avg" column is
   taken to be) and ``pooled`` (one RMSE over every (sample, link) pair of the class).
   The *min over links* (the robot's distance, what a planner checks) gets its own
   accuracy and close RMSE. The ratio worst-link / first-link close RMSE is the
   project's uniformity target (<= 1.5). The RMSE is also broken down by bands of true
   distance (``BAND_EDGES_MM``: deep inside, inside, at the surface, near, close, and three
   far bands), to show where a model errs (the surface, a link's interior, or far away).
2. **Jacobian agreement** dd/dq on a seeded subset of samples: the model's Jacobian
   (:func:`rndf.networks.distance_and_jacobian`) against central finite differences of
   the exact signed distance (float64), per (sample, link) pair with
   2 mm < |d_true| <= 100 mm: cosine similarity and relative error. The exact SDF is not
   differentiable on medial axes, so medians and the 10th percentile are reported as
   well as means. Pairs whose exact Jacobian vanishes (the base link does not move with
   q) are left out and counted.
3. **Isosurfaces**: for a few test configurations, the model's zero level of the
   min-over-links distance by marching cubes on a grid over the posed robot's bounding
   box, with the voxel IoU of the model's and the exact inside sets on that grid.

The functions here compute; :mod:`rndf_training.plots` draws and :func:`write_outputs`
writes ``report.md``, ``report.json`` and the two figures. The metric functions take
predictions directly (:func:`distance_metrics`), so any model, or none, can be scored.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np
import torch
from torch import nn

from rndf.checkpoint import Checkpoint, CheckpointError, load_checkpoint
from rndf.networks import count_parameters, distance_and_jacobian
from rndf.robot import RobotDescription
from rndf_training.dataset import Dataset, DatasetError

__all__ = [
    "BAND_EDGES_MM",
    "PAPER_TABLE_I",
    "DistanceAccumulator",
    "EvalConfig",
    "Evaluation",
    "check_dataset_matches",
    "default_out_dir",
    "distance_metrics",
    "evaluate_checkpoint",
    "evaluate_distances",
    "finite_difference_jacobian",
    "isosurface_panel",
    "jacobian_agreement",
    "load_robot_for",
    "model_jacobian",
    "posed_triangles",
    "predict",
    "report_markdown",
    "select_jacobian_samples",
    "write_outputs",
]

logger = logging.getLogger(__name__)

CLOSE_M = 0.1  # "close": |d_true| <= 100 mm (the paper's split)
COLLIDE_M = 0.03  # "collided": d < 30 mm (the paper's accuracy)
RATIO_TARGET = 1.5  # project target: worst-link close RMSE <= 1.5 x the first link's
STATIC_JACOBIAN = 1e-6  # m/rad: an exact Jacobian below this norm means the link does not move
# edges (mm) of the bands of true distance that the error is also broken down by: deep inside,
# inside, at the surface from either side, near, close, and far split in three (100-300 mm,
# 300-800 mm, beyond 800 mm), since far points are ~80 % of the pairs and the error of the
# distal links grows with distance (band i: edges[i-1] < d <= edges[i])
BAND_EDGES_MM = (-30.0, -10.0, 0.0, 10.0, 30.0, 100.0, 300.0, 800.0)

# The paper's Table I (KUKA iiwa, 8 links; FACTS.md section 1), keyed by (arch, K or None).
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


class GroundTruth(Protocol):
    """What the Jacobian and isosurface checks need of the exact field
    (:class:`rndf_training.ground_truth.RobotDistanceField` or a test stub)."""

    def signed_distances(self, q: np.ndarray, points: np.ndarray) -> np.ndarray:
        """q (C, m), points (C, P, 3) -> (C, P, L) float64 metres."""
        ...


@dataclass(frozen=True)
class EvalConfig:
    """Settings of one evaluation (saved into report.json)."""

    chunk_size: int = 16384  # (q, p) samples per forward pass
    close_m: float = CLOSE_M  # close / far split on |d_true| (m)
    collide_m: float = COLLIDE_M  # collided when d < this (m)
    jacobian_samples: int = 500  # samples for the Jacobian check (0: skip it)
    jacobian_h: float = 1e-4  # central-difference step (rad)
    jacobian_min_m: float = 0.002  # Jacobian pairs need jacobian_min_m < |d_true| ...
    jacobian_max_m: float = 0.1  # ... <= jacobian_max_m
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


# --------------------------------------------------------------------------- numbers
def _f(x: Any) -> float | None:
    """A float for JSON: None for NaN / infinity / None."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _rmse_mm(sq_sum: np.ndarray | float, n: np.ndarray | float) -> np.ndarray:
    """sqrt(sq_sum / n) in mm, NaN where n == 0."""
    sq_sum, n = np.asarray(sq_sum, np.float64), np.asarray(n, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(n > 0, np.sqrt(sq_sum / np.maximum(n, 1)) * 1e3, np.nan)


def _nanmean(x: Sequence[float] | np.ndarray) -> float:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def _summary(x: np.ndarray) -> dict[str, float | int | None]:
    """median / mean / p10 / p90 of a 1-D array (None when empty)."""
    x = np.asarray(x, np.float64)
    if x.size == 0:
        return {"n": 0, "median": None, "mean": None, "p10": None, "p90": None}
    return {"n": int(x.size), "median": _f(np.median(x)), "mean": _f(x.mean()),
            "p10": _f(np.percentile(x, 10)), "p90": _f(np.percentile(x, 90))}


# ------------------------------------------------------------------ distance metrics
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
        rmse_close = _rmse_mm(self.sq_close, self.n_close)
        rmse_far = _rmse_mm(self.sq_far, self.n_far)
        rmse_all = _rmse_mm(self.sq_close + self.sq_far, np.full(L, n))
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
                "rmse_mm": _f(rmse_all[i]),
                "rmse_close_mm": _f(rmse_close[i]),
                "rmse_far_mm": _f(rmse_far[i]),
                "mae_mm": _f(self.abs_err_sum[i] / n * 1e3) if n else None,
                "bias_mm": _f(self.err_sum[i] / n * 1e3) if n else None,
                "max_abs_error_mm": _f(max_abs[i]),
                "max_abs_error_close_mm": _f(self.max_abs_close[i] * 1e3) if self.n_close[i] else None,
                "accuracy": _f(accuracy[i]),
                "collided_true": int(self.true_collided[i]),
                "false_free": int(self.false_free[i]),
                "false_collided": int(self.false_collided[i]),
            })
        pairs = n * L
        pooled = {
            "n_close": int(self.n_close.sum()),
            "n_far": int(self.n_far.sum()),
            "rmse_mm": _f(_rmse_mm((self.sq_close + self.sq_far).sum(), pairs)),
            "rmse_close_mm": _f(_rmse_mm(self.sq_close.sum(), self.n_close.sum())),
            "rmse_far_mm": _f(_rmse_mm(self.sq_far.sum(), self.n_far.sum())),
            "mae_mm": _f(self.abs_err_sum.sum() / pairs * 1e3) if pairs else None,
            "accuracy": _f(1.0 - wrong.sum() / pairs) if pairs else None,
        }
        mean_of_links = {
            "rmse_mm": _f(_nanmean(rmse_all)),
            "rmse_close_mm": _f(_nanmean(rmse_close)),
            "rmse_far_mm": _f(_nanmean(rmse_far)),
            "accuracy": _f(_nanmean(accuracy)),
        }
        min_wrong = self.min_false_free + self.min_false_collided
        min_over_links = {
            "n": int(n),
            "n_close": int(self.min_n_close),
            "rmse_close_mm": _f(_rmse_mm(self.min_sq_close, self.min_n_close)),
            "accuracy": _f(1.0 - min_wrong / n) if n else None,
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
            "max_abs_error_mm": _f(np.nanmax(max_abs)) if n and np.isfinite(max_abs).any() else None,
            "min_over_links": min_over_links,
            "close_rmse_ratio": ratio,
            "by_band": self._band_result(names),
        }

    def _band_result(self, names: Sequence[str]) -> dict[str, Any]:
        edges = [float(e) for e in BAND_EDGES_MM]
        labels = ([f"<= {edges[0]:g}"] + [f"({lo:g}, {hi:g}]" for lo, hi in pairwise(edges)]
                  + [f"> {edges[-1]:g}"])
        rmse = _rmse_mm(self.sq_band, self.n_band)  # (bands, L)
        pooled = _rmse_mm(self.sq_band.sum(1), self.n_band.sum(1))
        return {
            "edges_mm": edges,
            "labels": labels,
            "per_link": [{"link": name, "n": [int(c) for c in self.n_band[:, i]],
                          "rmse_mm": [_f(r) for r in rmse[:, i]]} for i, name in enumerate(names)],
            "pooled": {"n": [int(c) for c in self.n_band.sum(1)], "rmse_mm": [_f(r) for r in pooled]},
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


# ------------------------------------------------------------------------- inference
def _param_dtype(network: nn.Module) -> torch.dtype:
    for t in network.parameters():
        return t.dtype
    return torch.float32


def _tensor(x: np.ndarray, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """A chunk as a tensor; copied, since memory-mapped shards and broadcast views are
    read-only (torch warns on those)."""
    return torch.from_numpy(np.array(x, dtype=np.float32, copy=True)).to(device=device, dtype=dtype)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@torch.no_grad()
def predict(network: nn.Module, q: np.ndarray, p: np.ndarray, *, device: torch.device | str = "cpu",
            chunk_size: int = 16384) -> np.ndarray:
    """Batched inference in chunks.

    q: (N, m) rad, p: (N, 3) m (any float dtype; cast to the network's) -> (N, L) float32 m.
    The network must already be on ``device`` and in eval mode.
    """
    device = torch.device(device)
    dtype = _param_dtype(network)
    q, p = np.asarray(q), np.asarray(p)
    if q.ndim != 2 or p.shape != (q.shape[0], 3):
        raise ValueError(f"q must be (N, m) and p (N, 3), got {q.shape} and {p.shape}")
    out: list[np.ndarray] = []
    for start in range(0, q.shape[0], chunk_size):
        qt = _tensor(q[start:start + chunk_size], device, dtype)
        pt = _tensor(p[start:start + chunk_size], device, dtype)
        out.append(network(qt, pt).float().cpu().numpy())
    if not out:
        n_links = getattr(network, "n_links", 0)
        return np.empty((0, n_links), np.float32)
    return np.concatenate(out)


def _flat_shards(dataset: Dataset) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per shard: q (C*P, m), p (C*P, 3), sdf (C*P, L), samples in dataset order."""
    for arrays in dataset.shards():
        C, P = arrays["points"].shape[:2]
        yield (np.repeat(np.asarray(arrays["q"]), P, axis=0),
               np.asarray(arrays["points"]).reshape(C * P, 3),
               np.asarray(arrays["sdf"]).reshape(C * P, -1))


def evaluate_distances(network: nn.Module, dataset: Dataset, *, device: torch.device | str = "cpu",
                       config: EvalConfig | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Distance metrics of ``network`` on every sample of ``dataset``, streamed by shard.

    Returns (metrics as :func:`distance_metrics`, timing: samples, inference_seconds,
    samples_per_s, us_per_sample). Timing counts the forward passes and the host/device
    copies, after one untimed warm-up chunk.
    """
    config = config or EvalConfig()
    device = torch.device(device)
    acc = DistanceAccumulator(len(dataset.link_names), close_m=config.close_m,
                              collide_m=config.collide_m)
    seconds, warmed = 0.0, False
    for q, p, sdf in _flat_shards(dataset):
        if sdf.shape[1] != acc.n_links:
            raise DatasetError(f"{dataset.root}: labels have {sdf.shape[1]} links, "
                               f"the manifest names {acc.n_links}")
        if not warmed and len(q):
            predict(network, q[:config.chunk_size], p[:config.chunk_size], device=device,
                    chunk_size=config.chunk_size)
            warmed = True
        _sync(device)
        t0 = time.perf_counter()
        pred = predict(network, q, p, device=device, chunk_size=config.chunk_size)
        _sync(device)
        seconds += time.perf_counter() - t0
        acc.update(pred, sdf)
    metrics = acc.result(dataset.link_names)
    n = acc.n
    timing = {
        "samples": n,
        "inference_seconds": seconds,
        "samples_per_s": n / seconds if seconds > 0 else None,
        "us_per_sample": 1e6 * seconds / n if n else None,
    }
    logger.info("distance metrics: %d samples in %.3f s", n, seconds)
    return metrics, timing


# -------------------------------------------------------------------------- Jacobian
def select_jacobian_samples(dataset: Dataset, n: int, *, seed: int = 0, min_m: float = 0.002,
                            max_m: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Draw ``n`` samples (without replacement, seeded) among those with at least one link
    at min_m < |d_true| <= max_m.

    Returns q (n', m), p (n', 3), sdf (n', L) float32, n' = min(n, eligible samples),
    in dataset order.
    """
    eligible, offset = [], 0
    for arrays in dataset.shards():
        C, P = arrays["points"].shape[:2]
        a = np.abs(np.asarray(arrays["sdf"]).reshape(C * P, -1))
        eligible.append(offset + np.flatnonzero(((a > min_m) & (a <= max_m)).any(axis=1)))
        offset += C * P
    pool = np.concatenate(eligible) if eligible else np.empty(0, np.int64)
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(pool, size=min(n, len(pool)), replace=False)) if len(pool) else pool
    qs, ps, ds, offset = [], [], [], 0
    for q, p, sdf in _flat_shards(dataset):
        local = chosen[(chosen >= offset) & (chosen < offset + len(q))] - offset
        qs.append(q[local])
        ps.append(p[local])
        ds.append(sdf[local])
        offset += len(q)
    return np.concatenate(qs), np.concatenate(ps), np.concatenate(ds)


def finite_difference_jacobian(ground_truth: GroundTruth, q: np.ndarray, p: np.ndarray,
                               h: float = 1e-4, chunk_size: int = 8192) -> np.ndarray:
    """Central differences of the exact signed distance with respect to q, in float64.

    q: (N, m) rad, p: (N, 3) m -> dd/dq (N, L, m) in m/rad, from
    (d(q + h e_j, p) - d(q - h e_j, p)) / 2h.
    """
    q = np.asarray(q, np.float64)
    p = np.asarray(p, np.float64)
    N, m = q.shape
    step = h * np.eye(m)
    # (N, 2, m, m): [+h, -h] x joint j x q
    shifted = q[:, None, None, :] + np.stack([step, -step])[None]
    flat_q = shifted.reshape(-1, m)
    flat_p = np.repeat(p, 2 * m, axis=0)[:, None, :]  # (N * 2m, 1, 3)
    parts = [ground_truth.signed_distances(flat_q[s:s + chunk_size], flat_p[s:s + chunk_size])
             for s in range(0, len(flat_q), chunk_size)]
    d = np.concatenate(parts)[:, 0, :].reshape(N, 2, m, -1)  # (N, 2, m, L)
    jac = (d[:, 0] - d[:, 1]) / (2 * h)  # (N, m, L)
    return np.ascontiguousarray(jac.transpose(0, 2, 1))  # (N, L, m)


def model_jacobian(network: nn.Module, q: np.ndarray, p: np.ndarray, *,
                   device: torch.device | str = "cpu", chunk_size: int = 4096) -> np.ndarray:
    """The network's dd/dq: q (N, m), p (N, 3) -> (N, L, m) float64 (computed in the
    network's dtype)."""
    device = torch.device(device)
    dtype = _param_dtype(network)
    out = []
    with torch.no_grad():
        for s in range(0, len(q), chunk_size):
            qt = _tensor(q[s:s + chunk_size], device, dtype)
            pt = _tensor(p[s:s + chunk_size], device, dtype)
            out.append(distance_and_jacobian(network, qt, pt).dd_dq.double().cpu().numpy())
    if not out:
        return np.empty((0, getattr(network, "n_links", 0), q.shape[1]), np.float64)
    return np.concatenate(out)


def jacobian_agreement(network: nn.Module, ground_truth: GroundTruth, q: np.ndarray, p: np.ndarray,
                       sdf: np.ndarray, link_names: Sequence[str] | None = None, *,
                       h: float = 1e-4, min_m: float = 0.002, max_m: float = 0.1,
                       device: torch.device | str = "cpu") -> dict[str, Any]:
    """Compare the model's dd/dq with finite differences of the exact field.

    q: (N, m), p: (N, 3), sdf: (N, L) exact labels (select the pairs: a (sample, link)
    pair counts when min_m < |sdf| <= max_m and the exact Jacobian is not ~0).
    Returns per_link and overall summaries (n, median, mean, p10, p90) of the cosine
    similarity, the relative error ||J_model - J_fd|| / ||J_fd||, the absolute error
    ||J_model - J_fd|| and ||J_fd|| (mm/rad), the share of pairs with cosine > 0.9, and
    the counts of pairs left out because the link does not move with q (``static_pairs``).
    Relative errors blow up where ||J_fd|| is small (a point near a nearly symmetric
    link's joint axis): read their median, or the absolute error.
    """
    q, p, sdf = np.asarray(q), np.asarray(p), np.asarray(sdf, np.float64)
    N, L = sdf.shape
    names = list(link_names) if link_names is not None else [f"link_{i}" for i in range(L)]
    t0 = time.perf_counter()
    j_model = model_jacobian(network, q, p, device=device)  # (N, L, m)
    t1 = time.perf_counter()
    j_fd = finite_difference_jacobian(ground_truth, q.astype(np.float64), p.astype(np.float64), h)
    t2 = time.perf_counter()
    norm_fd = np.linalg.norm(j_fd, axis=-1)  # (N, L)
    norm_model = np.linalg.norm(j_model, axis=-1)
    in_band = (np.abs(sdf) > min_m) & (np.abs(sdf) <= max_m)
    static = in_band & (norm_fd < STATIC_JACOBIAN)
    valid = in_band & ~static
    with np.errstate(divide="ignore", invalid="ignore"):
        cosine = np.sum(j_model * j_fd, axis=-1) / np.maximum(norm_model * norm_fd, 1e-300)
        diff = np.linalg.norm(j_model - j_fd, axis=-1)  # (N, L) m/rad
        rel = diff / norm_fd

    def stats(mask: np.ndarray) -> dict[str, Any]:
        return {"cosine": _summary(cosine[mask]), "relative_error": _summary(rel[mask]),
                "abs_error_mm_per_rad": _summary(1e3 * diff[mask]),
                "fd_norm_mm_per_rad": _summary(1e3 * norm_fd[mask]),
                "cosine_above_0_9": _f((cosine[mask] > 0.9).mean()) if mask.any() else None}

    per_link = []
    for i, name in enumerate(names):
        column = np.zeros_like(valid)
        column[:, i] = valid[:, i]
        per_link.append({"link": name, "pairs": int(valid[:, i].sum()),
                         "static_pairs": int(static[:, i].sum()), **stats(column)})
    return {
        "samples": int(N),
        "h_rad": h,
        "band_mm": [min_m * 1e3, max_m * 1e3],
        "pairs": int(valid.sum()),
        "static_pairs": int(static.sum()),
        "per_link": per_link,
        "overall": stats(valid),
        "model_seconds": t1 - t0,
        "finite_difference_seconds": t2 - t1,
    }


# ------------------------------------------------------------------------ isosurface
def posed_triangles(robot: RobotDescription, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The robot's link meshes posed by FK at one configuration.

    q: (m,) -> triangles (T, 3, 3) in the base frame (m), link index per triangle (T,).
    """
    T = robot.forward_kinematics(np.asarray(q, np.float64)[None]).numpy()[0]  # (L, 4, 4)
    tris, index = [], []
    for i, mesh in enumerate(robot.meshes):
        v = mesh.vertices @ T[i, :3, :3].T + T[i, :3, 3]
        tris.append(v[mesh.faces])
        index.append(np.full(len(mesh.faces), i))
    return np.concatenate(tris), np.concatenate(index)


def _exact_inside(ground_truth: GroundTruth, q: np.ndarray, points: np.ndarray) -> np.ndarray:
    """q (m,), points (N, 3) -> (N,) bool: inside any link of the exact field.

    A RobotDistanceField answers from winding numbers alone (points outside a link's box
    are skipped), many times faster than signed distances; other fields fall back to
    min_l d_l < 0."""
    links = getattr(ground_truth, "links", None)
    if links is not None and hasattr(ground_truth, "link_frame_points"):
        p_link = ground_truth.link_frame_points(q[None], points[None])  # (L, 1, N, 3)
        inside = np.zeros(len(points), dtype=bool)
        for index, field in enumerate(links):
            inside |= field.inside(p_link[index, 0])
        return inside
    return ground_truth.signed_distances(q[None], points[None])[0].min(axis=1) < 0


def isosurface_panel(network: nn.Module, robot: RobotDescription, q: np.ndarray, *,
                     ground_truth: GroundTruth | None = None, resolution: int = 80,
                     margin_m: float = 0.05, device: torch.device | str = "cpu",
                     chunk_size: int = 16384) -> dict[str, Any]:
    """Everything one row of isosurface.png needs, for one configuration q (m,).

    The grid is ``resolution`` points per axis over the posed robot's bounding box grown
    by ``margin_m``; the model's min-over-links distance on it gives the zero level by
    marching cubes. With ``ground_truth`` the exact field on the same grid gives the voxel
    IoU of the two inside sets (d < 0).

    Returns a dict: q (m,), limits (3, 2), robot_triangles (T, 3, 3), robot_link (T,),
    model_triangles (T', 3, 3) (empty when the model has no zero level in the box),
    inside_fraction_model, inside_fraction_exact, voxel_iou (None without ground truth),
    seconds.
    """
    from skimage.measure import marching_cubes

    t0 = time.perf_counter()
    q = np.asarray(q, np.float64)
    robot_tris, robot_link = posed_triangles(robot, q)
    lower = robot_tris.reshape(-1, 3).min(0) - margin_m
    upper = robot_tris.reshape(-1, 3).max(0) + margin_m
    axes = [np.linspace(lower[i], upper[i], resolution) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)  # (R^3, 3)
    q_rep = np.broadcast_to(q.astype(np.float32), (len(grid), q.shape[0]))
    pred = predict(network, q_rep, grid.astype(np.float32), device=device, chunk_size=chunk_size)
    volume = pred.min(axis=1).reshape((resolution,) * 3).astype(np.float64)
    spacing = tuple(float(a[1] - a[0]) for a in axes)
    if volume.min() < 0 < volume.max():
        verts, faces, _, _ = marching_cubes(volume, level=0.0, spacing=spacing)
        model_tris = (verts + lower)[faces]
    else:
        model_tris = np.empty((0, 3, 3))
    inside_model = volume < 0
    panel: dict[str, Any] = {
        "q": q, "limits": np.stack([lower, upper], axis=1), "robot_triangles": robot_tris,
        "robot_link": robot_link, "model_triangles": model_tris,
        "inside_fraction_model": float(inside_model.mean()),
        "inside_fraction_exact": None, "voxel_iou": None, "resolution": resolution,
    }
    if ground_truth is not None:
        inside_exact = np.concatenate([
            _exact_inside(ground_truth, q, grid[s:s + 65536]) for s in range(0, len(grid), 65536)
        ]).reshape(volume.shape)
        union = (inside_model | inside_exact).sum()
        panel["inside_fraction_exact"] = float(inside_exact.mean())
        panel["voxel_iou"] = float((inside_model & inside_exact).sum() / union) if union else None
    panel["seconds"] = time.perf_counter() - t0
    return panel


# ------------------------------------------------------------------ checks, loading
def check_dataset_matches(checkpoint: Checkpoint, dataset: Dataset) -> None:
    """Raise DatasetError unless the dataset was made for the checkpoint's robot
    (same URDF sha256, joint names and link names)."""
    info, robot = checkpoint.robot, dataset.manifest.get("robot", {})
    if robot.get("urdf_sha256") != info.urdf_sha256:
        raise DatasetError(
            f"{dataset.root} was made for robot {robot.get('name')!r} (URDF sha256 "
            f"{str(robot.get('urdf_sha256'))[:12]}) but the model {checkpoint.model_id!r} is for "
            f"{info.name!r} (URDF sha256 {info.urdf_sha256[:12]}); evaluate on a dataset of the "
            "model's robot")
    if list(robot.get("link_names", [])) != list(info.link_names):
        raise DatasetError(f"{dataset.root}: the dataset's links {robot.get('link_names')} differ "
                           f"from the model's {list(info.link_names)}")
    if list(robot.get("joint_names", [])) != list(info.joint_names):
        raise DatasetError(f"{dataset.root}: the dataset's joints {robot.get('joint_names')} differ "
                           f"from the model's {list(info.joint_names)}")


def load_robot_for(checkpoint: Checkpoint, dataset: Dataset | None = None,
                   robot: str | os.PathLike | None = None) -> RobotDescription:
    """The robot description (meshes, FK) of the checkpoint's robot.

    Loads ``robot`` if given, else the checkpoint's robot name as a preset, else the
    dataset's robot spec; raises CheckpointError unless its URDF sha256 and link names
    are the checkpoint's.
    """
    from rndf.assets import PRESETS

    info = checkpoint.robot
    if robot is not None:
        spec = os.fspath(robot)
    elif info.name in PRESETS:
        spec = info.name
    elif dataset is not None and dataset.manifest.get("robot", {}).get("spec"):
        spec = dataset.manifest["robot"]["spec"]
    else:
        raise CheckpointError(f"the model's robot {info.name!r} is not a preset; pass --robot "
                              "with the URDF it was trained on")
    description = RobotDescription.load(spec, geometry=info.geometry)
    if description.urdf_sha256 != info.urdf_sha256:
        raise CheckpointError(
            f"the robot {spec!r} loaded here has URDF sha256 {description.urdf_sha256[:12]}, but "
            f"the model {checkpoint.model_id!r} was trained on {info.urdf_sha256[:12]}; pass "
            "--robot with the model's URDF")
    if tuple(description.link_names) != tuple(info.link_names):
        raise CheckpointError(f"the robot {spec!r} has links {list(description.link_names)}, the "
                              f"model has {list(info.link_names)}")
    return description


# ------------------------------------------------------------------------ top level
class Evaluation(NamedTuple):
    """results: the JSON-safe report; iso_panels: :func:`isosurface_panel` dicts."""

    results: dict[str, Any]
    iso_panels: list[dict[str, Any]]


def evaluate_checkpoint(model: str | os.PathLike, data: str | os.PathLike, *,
                        device: str = "auto", config: EvalConfig | None = None,
                        robot: str | os.PathLike | None = None) -> Evaluation:
    """Evaluate the checkpoint at ``model`` on the dataset at ``data`` (see the module
    docstring). Raises CheckpointError / DatasetError / ValueError with a clear message
    for a missing or bad model, dataset, or a robot mismatch."""
    from rndf_training.ground_truth import RobotDistanceField
    from rndf_training.train import describe_hardware, select_device

    config = config or EvalConfig()
    started = time.perf_counter()
    torch_device = select_device(device)
    if not Path(model).is_file():
        raise CheckpointError(f"model not found: {model}")
    checkpoint = load_checkpoint(model, device=torch_device)
    dataset = Dataset(data)
    check_dataset_matches(checkpoint, dataset)
    network = checkpoint.network.eval()
    cfg = checkpoint.config
    manifest = dataset.manifest
    train_sha = checkpoint.dataset.get("manifest_sha256")
    held_out = None if train_sha is None else train_sha != dataset.manifest_sha256
    if held_out is False:
        logger.warning("%s is the model's training dataset: the figures are not held-out", data)
    train_seed = checkpoint.dataset.get("seed")
    same_seed = held_out is not False and train_seed is not None and train_seed == manifest.get("seed")
    if same_seed:
        # shard i of any dataset is drawn from SeedSequence([seed, i]): same seed, same samples
        logger.warning("%s has the seed of the model's training data (%s): its shards may repeat "
                       "training samples", data, train_seed)

    distance, timing = evaluate_distances(network, dataset, device=torch_device, config=config)

    description: RobotDescription | None = None
    field = None
    if config.jacobian_samples or config.iso_configs:
        description = load_robot_for(checkpoint, dataset, robot)
        field = RobotDistanceField(description)

    jacobian = None
    if config.jacobian_samples:
        t0 = time.perf_counter()
        q, p, sdf = select_jacobian_samples(dataset, config.jacobian_samples, seed=config.seed,
                                            min_m=config.jacobian_min_m, max_m=config.jacobian_max_m)
        jacobian = jacobian_agreement(network, field, q, p, sdf, dataset.link_names,
                                      h=config.jacobian_h, min_m=config.jacobian_min_m,
                                      max_m=config.jacobian_max_m, device=torch_device)
        jacobian["seed"] = config.seed
        timing["jacobian_seconds"] = time.perf_counter() - t0

    panels: list[dict[str, Any]] = []
    if config.iso_configs:
        t0 = time.perf_counter()
        q_all = dataset.load(("q",))["q"]
        rng = np.random.default_rng(config.seed)
        picks = np.sort(rng.choice(len(q_all), size=min(config.iso_configs, len(q_all)), replace=False))
        for c in picks:
            panel = isosurface_panel(network, description, q_all[c], ground_truth=field,
                                     resolution=config.iso_resolution, margin_m=config.iso_margin_m,
                                     device=torch_device, chunk_size=config.chunk_size)
            panel["config_index"] = int(c)
            panels.append(panel)
        timing["isosurface_seconds"] = time.perf_counter() - t0
    timing["total_seconds"] = time.perf_counter() - started

    paper = None
    if checkpoint.robot.name == "iiwa" and cfg.n_joints == 7 and cfg.n_links == 8:
        paper = PAPER_TABLE_I.get((cfg.arch, cfg.k if cfg.arch == "rndf" else None))
    results = {
        "format": "rndf-evaluation",
        "model": {
            "path": str(model),
            "model_id": checkpoint.model_id,
            "model_version": checkpoint.model_version,
            "network": cfg.to_dict(),
            "parameters": count_parameters(network),
            "robot": checkpoint.robot.name,
            "urdf_sha256": checkpoint.robot.urdf_sha256,
            "training_dataset_sha256": train_sha,
        },
        "dataset": {
            "path": str(data),
            "manifest_sha256": dataset.manifest_sha256,
            "seed": manifest.get("seed"),
            "n_configs": manifest.get("n_configs"),
            "points_per_config": manifest.get("points_per_config"),
            "n_samples": dataset.n_samples,
            "held_out": held_out,
            "same_seed_as_training": same_seed,
            "link_names": list(dataset.link_names),
        },
        "device": str(torch_device),
        "hardware": describe_hardware(torch_device),
        "dtype": str(_param_dtype(network)).replace("torch.", ""),
        "torch": torch.__version__,
        "settings": config.to_dict(),
        "distance": distance,
        "jacobian": jacobian,
        "isosurface": [{"config_index": pnl["config_index"], "q": [float(x) for x in pnl["q"]],
                        "resolution": pnl["resolution"],
                        "model_triangles": len(pnl["model_triangles"]),
                        "inside_fraction_model": pnl["inside_fraction_model"],
                        "inside_fraction_exact": pnl["inside_fraction_exact"],
                        "voxel_iou": pnl["voxel_iou"], "seconds": pnl["seconds"]} for pnl in panels],
        "paper_table_i": paper,
        "timing": timing,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    return Evaluation(results, panels)


# -------------------------------------------------------------------------- reports
def _fmt(x: Any, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}f}"


def report_markdown(results: dict[str, Any]) -> str:
    """The report as markdown: header lines, the Table I style distance table, the
    min-over-links line, the Jacobian table and the isosurface table."""
    m, ds, dist, t = results["model"], results["dataset"], results["distance"], results["timing"]
    net = m["network"]
    arch = net["arch"] + (f" K={net['k']}" if net["arch"] == "rndf" else "")
    held = {True: "held out (not the training set)", False: "THE TRAINING SET (not held out)",
            None: "training set unknown"}[ds["held_out"]]
    if ds.get("same_seed_as_training"):
        held = "SAME SEED AS THE TRAINING SET (its shards may repeat training samples)"
    sps = t.get("samples_per_s")
    lines = [
        f"# Evaluation of {m['model_id']} {m['model_version']}",
        "",
        f"- model: `{m['path']}`, {arch}, {m['parameters']:,} parameters, robot {m['robot']} "
        f"(URDF sha256 {m['urdf_sha256'][:12]})",
        f"- test data: `{ds['path']}`, manifest sha256 {ds['manifest_sha256'][:12]}, seed {ds['seed']}, "
        f"{ds['n_configs']} configurations x {ds['points_per_config']} points = {ds['n_samples']:,} "
        f"samples; {held}",
        f"- device: {results['device']} ({results['hardware']}), {results['dtype']}, chunks of "
        f"{results['settings']['chunk_size']}; inference {t['inference_seconds']:.3f} s = "
        + (f"{sps:,.0f} samples/s ({t['us_per_sample']:.2f} us/sample, all links)" if sps else "n/a")
        + f"; evaluation total {t['total_seconds']:.1f} s"
        + "".join(f", {label} {t[key]:.1f} s" for key, label in
                  (("jacobian_seconds", "Jacobians"), ("isosurface_seconds", "isosurfaces"))
                  if t.get(key) is not None),
        f"- close: |d_true| <= {dist['close_threshold_mm']:g} mm, far: > {dist['close_threshold_mm']:g} mm; "
        f"accuracy: collided = d < {dist['collision_threshold_mm']:g} mm, predicted vs true",
        "",
        "## Distance error (mm)",
        "",
        "| link | close n | RMSE close | RMSE far | bias | max abs err | max abs err close "
        "| accuracy | missed collisions |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in dist["per_link"]:
        lines.append(
            f"| {r['link']} | {r['n_close']} | {_fmt(r['rmse_close_mm'])} | {_fmt(r['rmse_far_mm'])} "
            f"| {_fmt(r['bias_mm'])} | {_fmt(r['max_abs_error_mm'])} | {_fmt(r['max_abs_error_close_mm'])} "
            f"| {_fmt(r['accuracy'], 3)} | {r['false_free']} / {r['collided_true']} |")
    mo, po, mn = dist["mean_of_links"], dist["pooled"], dist["min_over_links"]
    lines += [
        f"| **mean of links** | | {_fmt(mo['rmse_close_mm'])} | {_fmt(mo['rmse_far_mm'])} | | "
        f"{_fmt(dist['max_abs_error_mm'])} | | {_fmt(mo['accuracy'], 3)} | |",
        f"| **pooled** | {po['n_close']} | {_fmt(po['rmse_close_mm'])} | {_fmt(po['rmse_far_mm'])} | | "
        f"{_fmt(dist['max_abs_error_mm'])} | | {_fmt(po['accuracy'], 3)} | |",
        f"| **min over links** | {mn['n_close']} | {_fmt(mn['rmse_close_mm'])} | | | | | "
        f"{_fmt(mn['accuracy'], 3)} | {mn['false_free']} / {mn['collided_true']} |",
        "",
        "*mean of links*: the mean of the per-link RMSEs (the paper's \"avg\"); *pooled*: one RMSE "
        "over every (sample, link) pair; *min over links*: the robot's distance min_l d_l "
        "(accuracy per sample). Missed collisions: truly collided, predicted free / truly collided.",
    ]
    ratio = dist["close_rmse_ratio"]
    if ratio["value"] is not None:
        verdict = "met" if ratio["met"] else "NOT met"
        lines.append(f"\nWorst / first link close RMSE: {ratio['worst_link']} / {ratio['first_link']} = "
                     f"{ratio['value']:.2f} (target <= {ratio['target']:g}: {verdict})")
    else:
        lines.append("\nWorst / first link close RMSE: n/a (no close points on the first link)")
    bands = dist.get("by_band")
    if bands:
        lines += ["", "### RMSE by true distance (mm)", "",
                  "| link | " + " | ".join(f"d {b}" for b in bands["labels"]) + " |",
                  "|---|" + "---|" * len(bands["labels"])]
        for r in bands["per_link"] + [{"link": "**pooled**", **bands["pooled"]}]:
            lines.append(f"| {r['link']} | " + " | ".join(_fmt(x) for x in r["rmse_mm"]) + " |")
        lines.append("\nBands of the true signed distance d (mm, negative inside); "
                     "the samples per band are in report.json.")
    paper = results.get("paper_table_i")
    if paper:
        lines.append(f"\nThe paper's Table I for this architecture (its own test set): avg RMSE close / far "
                     f"{paper['rmse_close_mm']} / {paper['rmse_far_mm']} mm, link 1 close "
                     f"{paper['link_1_close_mm']}, link 8 close {paper['link_8_close_mm']}, accuracy "
                     f"{paper['accuracy']}, {paper['parameters']:,} parameters.")
    jac = results.get("jacobian")
    if jac:
        lines += [
            "",
            "## Jacobian dd/dq against finite differences of the exact SDF",
            "",
            f"{jac['samples']} samples (seed {jac['seed']}), central differences h = {jac['h_rad']:g} rad "
            f"in float64, pairs with {jac['band_mm'][0]:g} < |d_true| <= {jac['band_mm'][1]:g} mm; "
            f"{jac['static_pairs']} pairs left out because the link does not move with q. "
            "The exact SDF has kinks on medial axes: read the medians and p10.",
            "",
            "| link | pairs | cosine median | cosine mean | cosine p10 | cosine > 0.9 "
            "| rel. error median | rel. error mean | abs. error median (mm/rad) | median ‖J_fd‖ (mm/rad) |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in [*jac["per_link"], {"link": "**all**", "pairs": jac["pairs"], **jac["overall"]}]:
            c, e = r["cosine"], r["relative_error"]
            lines.append(f"| {r['link']} | {r['pairs']} | {_fmt(c['median'], 4)} | {_fmt(c['mean'], 4)} "
                         f"| {_fmt(c['p10'], 4)} | {_fmt(r['cosine_above_0_9'], 3)} "
                         f"| {_fmt(e['median'], 3)} | {_fmt(e['mean'], 3)} "
                         f"| {_fmt(r['abs_error_mm_per_rad']['median'], 1)} "
                         f"| {_fmt(r['fd_norm_mm_per_rad']['median'], 1)} |")
        lines.append("\nRelative errors are large where ‖J_fd‖ is small (points near the joint axis of "
                     "a nearly symmetric link): read their median and the absolute error.")
    if results.get("isosurface"):
        lines += ["", "## Isosurfaces (isosurface.png)", "",
                  "Zero level of the model's min-over-links distance by marching cubes; voxel IoU of "
                  "the inside sets (d < 0) of model and exact field on the same grid.", "",
                  "| test configuration | grid | model triangles | inside fraction model / exact "
                  "| voxel IoU |",
                  "|---|---|---|---|---|"]
        for r in results["isosurface"]:
            lines.append(f"| {r['config_index']} | {r['resolution']}^3 | {r['model_triangles']} | "
                         f"{_fmt(r['inside_fraction_model'], 4)} / {_fmt(r['inside_fraction_exact'], 4)} "
                         f"| {_fmt(r['voxel_iou'], 3)} |")
    return "\n".join(lines) + "\n"


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return _f(obj)
    return obj


def checkpoint_record(results: dict[str, Any]) -> dict[str, Any]:
    """The compact accuracy record (metres) stored in a checkpoint and served by GetModel."""
    distance = results["distance"]
    mm = 1e-3

    def metres(x: float | None) -> float | None:
        return None if x is None else x * mm

    record = {
        "rmse_m": metres(distance["pooled"]["rmse_mm"]),
        "mae_m": metres(distance["pooled"]["mae_mm"]),
        "rmse_close_m": metres(distance["mean_of_links"]["rmse_close_mm"]),
        "rmse_far_m": metres(distance["mean_of_links"]["rmse_far_mm"]),
        "max_abs_error_m": metres(distance["max_abs_error_mm"]),
        "accuracy": distance["mean_of_links"]["accuracy"],
        "num_samples": results["dataset"]["n_samples"],
        "dataset": results["dataset"]["manifest_sha256"],
        "dataset_seed": results["dataset"]["seed"],
        "close_threshold_m": distance["close_threshold_mm"] * mm,
        "evaluated": results["created"],
    }
    for row in distance["per_link"]:
        record[f"{row['link']}_rmse_close_m"] = metres(row["rmse_close_mm"])
    return record


def default_out_dir(model: str | os.PathLike) -> Path:
    """``<model dir>/<model stem>-eval``."""
    model = Path(model)
    return model.with_name(f"{model.stem}-eval")


def write_outputs(evaluation: Evaluation, out: str | os.PathLike) -> dict[str, str]:
    """Write report.md, report.json, error_per_link.png and (with panels) isosurface.png
    into ``out``; returns {name: path}. report.json records the paths too."""
    from rndf_training import plots

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = evaluation.results
    paths = {"report_md": out / "report.md", "report_json": out / "report.json",
             "error_per_link_png": out / "error_per_link.png"}
    t0 = time.perf_counter()
    plots.plot_error_per_link(results, paths["error_per_link_png"])
    if evaluation.iso_panels:
        paths["isosurface_png"] = out / "isosurface.png"
        plots.plot_isosurfaces(evaluation.iso_panels, paths["isosurface_png"],
                               link_names=results["dataset"]["link_names"],
                               max_triangles=results["settings"]["iso_max_triangles"],
                               title=results["model"]["model_id"])
    results["timing"]["plot_seconds"] = time.perf_counter() - t0
    results["files"] = {k: str(v) for k, v in paths.items()}
    paths["report_md"].write_text(report_markdown(results))
    tmp = paths["report_json"].with_name("report.json.tmp")
    tmp.write_text(json.dumps(_json_safe(results), indent=2, allow_nan=False) + "\n")
    os.replace(tmp, paths["report_json"])
    return {k: str(v) for k, v in paths.items()}
