"""A dataset in memory, split by configuration into training and validation samples, and the pool
each epoch draws its samples from."""

from __future__ import annotations

import logging

import numpy as np
import torch

from rndf_training.dataset import Dataset
from rndf_training.thresholds import CLOSE_M

__all__ = ["TrainingData", "sampling_pool"]

logger = logging.getLogger(__name__)


class TrainingData:
    """A dataset in memory as flat tensors, split by configuration into train / validation.

    q: (C, m); points: (C, P, 3); sdf: (C, P, L). A sample index i means configuration
    i // P, point i % P.
    """

    def __init__(self, dataset: Dataset, val_fraction: float, seed: int, device: torch.device):
        arrays = dataset.load(("q", "points", "sdf"))
        C, P = arrays["points"].shape[:2]
        self.P = P
        self.q = torch.from_numpy(arrays["q"]).to(device)
        self.points = torch.from_numpy(arrays["points"].reshape(C * P, 3)).to(device)
        self.sdf = torch.from_numpy(arrays["sdf"].reshape(C * P, -1)).to(device)
        order = np.random.default_rng(seed).permutation(C)
        n_val = max(1, round(val_fraction * C)) if C > 1 else 0
        self.val_configs = np.sort(order[:n_val])
        self.train_configs = np.sort(order[n_val:])
        if len(self.train_configs) == 0:
            raise ValueError(f"the dataset has {C} configuration(s): too few to hold out validation")

    def sample_indices(self, configs: np.ndarray) -> torch.Tensor:
        """All sample indices of the given configurations, (len(configs) * P,) int64."""
        c = torch.from_numpy(configs).long()
        return (c[:, None] * self.P + torch.arange(self.P)[None, :]).reshape(-1)

    def batch(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """index (B,) sample indices -> q (B, m), p (B, 3), d (B, L)."""
        index = index.to(self.points.device)
        return self.q[index // self.P], self.points[index], self.sdf[index]


def sampling_pool(data: TrainingData, train_index: torch.Tensor, links: tuple[int, ...],
                  factor: int) -> torch.Tensor:
    """The sample indices each epoch draws from, (N,) int64: train_index, plus factor - 1 more
    copies of the samples whose true distance to any of ``links`` is within 100 mm (so that
    they are drawn about factor times as often); train_index itself without links."""
    if not links:
        return train_index
    n_links = data.sdf.shape[1]
    if isinstance(factor, bool) or not isinstance(factor, int) or factor < 2:
        raise ValueError(f"oversample_factor must be a whole number of at least 2 with "
                         f"oversample_links, got {factor!r}")
    if not all(0 <= i < n_links for i in links) or len(set(links)) != len(links):
        raise ValueError(f"oversample_links must be distinct link indices in 0..{n_links - 1}, "
                         f"got {list(links)}")
    columns, chunk_size = list(links), 1 << 22  # chunks: (chunk_size, L) sdf rows gathered at a time
    close = torch.zeros(len(train_index), dtype=torch.bool)
    for start in range(0, len(train_index), chunk_size):
        chunk = train_index[start:start + chunk_size].to(data.sdf.device)
        close[start:start + len(chunk)] = (data.sdf[chunk][:, columns].abs() <= CLOSE_M).any(1).cpu()
    favoured = train_index[close]
    logger.info("oversampling %d of %d training samples (within 100 mm of links %s) %dx",
                len(favoured), len(train_index), list(links), factor)
    return torch.cat([train_index, favoured.repeat(factor - 1)])
