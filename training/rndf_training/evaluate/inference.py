"""The network on a dataset: batched predictions, and the distance metrics of every sample of a
dataset streamed by shard, with the inference time."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch import nn

from rndf_training.dataset import Dataset, DatasetError
from rndf_training.evaluate.config import EvalConfig
from rndf_training.evaluate.metrics import DistanceAccumulator

__all__ = ["as_tensor", "evaluate_distances", "flat_shards", "param_dtype", "predict"]

logger = logging.getLogger(__name__)


def param_dtype(network: nn.Module) -> torch.dtype:
    for t in network.parameters():
        return t.dtype
    return torch.float32


def as_tensor(x: np.ndarray, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """A chunk as a tensor; copied, since memory-mapped shards and broadcast views are
    read-only (torch warns on those)."""
    return torch.from_numpy(np.array(x, dtype=np.float32, copy=True)).to(device=device, dtype=dtype)


def synchronize(device: torch.device) -> None:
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
    dtype = param_dtype(network)
    q, p = np.asarray(q), np.asarray(p)
    if q.ndim != 2 or p.shape != (q.shape[0], 3):
        raise ValueError(f"q must be (N, m) and p (N, 3), got {q.shape} and {p.shape}")
    out: list[np.ndarray] = []
    for start in range(0, q.shape[0], chunk_size):
        qt = as_tensor(q[start:start + chunk_size], device, dtype)
        pt = as_tensor(p[start:start + chunk_size], device, dtype)
        out.append(network(qt, pt).float().cpu().numpy())
    if not out:
        n_links = getattr(network, "n_links", 0)
        return np.empty((0, n_links), np.float32)
    return np.concatenate(out)


def flat_shards(dataset: Dataset) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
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
    for q, p, sdf in flat_shards(dataset):
        if sdf.shape[1] != acc.n_links:
            raise DatasetError(f"{dataset.root}: labels have {sdf.shape[1]} links, "
                               f"the manifest names {acc.n_links}")
        if not warmed and len(q):
            predict(network, q[:config.chunk_size], p[:config.chunk_size], device=device,
                    chunk_size=config.chunk_size)
            warmed = True
        synchronize(device)
        t0 = time.perf_counter()
        pred = predict(network, q, p, device=device, chunk_size=config.chunk_size)
        synchronize(device)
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
