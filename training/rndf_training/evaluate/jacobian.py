"""The model's dd/dq against central finite differences of the exact signed distance (float64),
on a seeded subset of samples near the links."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from rndf.networks import distance_and_jacobian
from rndf_training.dataset import Dataset
from rndf_training.evaluate.field import GroundTruth
from rndf_training.evaluate.inference import as_tensor, flat_shards, param_dtype
from rndf_training.evaluate.stats import json_float, percentile_summary
from rndf_training.thresholds import CLOSE_M

__all__ = ["STATIC_JACOBIAN", "finite_difference_jacobian", "jacobian_agreement", "model_jacobian",
           "select_jacobian_samples"]

STATIC_JACOBIAN = 1e-6  # m/rad: an exact Jacobian below this norm means the link does not move


def select_jacobian_samples(dataset: Dataset, n: int, *, seed: int = 0, min_m: float = 0.002,
                            max_m: float = CLOSE_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
    for q, p, sdf in flat_shards(dataset):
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
    dtype = param_dtype(network)
    out = []
    with torch.no_grad():
        for s in range(0, len(q), chunk_size):
            qt = as_tensor(q[s:s + chunk_size], device, dtype)
            pt = as_tensor(p[s:s + chunk_size], device, dtype)
            # a composite (rndf_training.evaluate.composite) computes its own Jacobian
            own = getattr(network, "distance_and_jacobian", None)
            result = own(qt, pt) if own is not None else distance_and_jacobian(network, qt, pt)
            out.append(result.dd_dq.double().cpu().numpy())
    if not out:
        return np.empty((0, getattr(network, "n_links", 0), q.shape[1]), np.float64)
    return np.concatenate(out)


def jacobian_agreement(network: nn.Module, ground_truth: GroundTruth, q: np.ndarray, p: np.ndarray,
                       sdf: np.ndarray, link_names: Sequence[str] | None = None, *,
                       h: float = 1e-4, min_m: float = 0.002, max_m: float = CLOSE_M,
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
        return {"cosine": percentile_summary(cosine[mask]), "relative_error": percentile_summary(rel[mask]),
                "abs_error_mm_per_rad": percentile_summary(1e3 * diff[mask]),
                "fd_norm_mm_per_rad": percentile_summary(1e3 * norm_fd[mask]),
                "cosine_above_0_9": json_float((cosine[mask] > 0.9).mean()) if mask.any() else None}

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
