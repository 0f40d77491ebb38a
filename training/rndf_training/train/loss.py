"""The loss weights of the outputs (close and per-link factors), and the validation RMSE with the
weighted objective."""

from __future__ import annotations

import math

import torch

from rndf.networks import DistanceNetwork
from rndf_training.thresholds import CLOSE_M
from rndf_training.train.data import TrainingData
from rndf_training.train.distributed import SINGLE_PROCESS, Distributed

__all__ = ["evaluate_rmse", "link_weight_tensor", "loss_weights"]


def loss_weights(d: torch.Tensor, close_weight: float,
                 link_weights: torch.Tensor | None = None) -> torch.Tensor | None:
    """The loss weight of each output, d (B, L) true distances -> (B, L): close_weight where
    |d| <= 100 mm, 1 elsewhere, times link_weights (L,) where given; None where every weight
    is 1 (the plain RMSE)."""
    if close_weight == 1.0 and link_weights is None:
        return None
    weights = torch.where(d.abs() <= CLOSE_M, close_weight, 1.0).to(d.dtype)  # (B, L)
    if link_weights is not None:
        weights = weights * link_weights.to(device=d.device, dtype=d.dtype)[None, :]
    return weights


def link_weight_tensor(link_weights: tuple[float, ...], n_links: int) -> torch.Tensor | None:
    """TrainConfig.link_weights checked against the robot's link count -> (L,) float64, or
    None where there are none (every link weighs 1)."""
    if not link_weights:
        return None
    if len(link_weights) != n_links:
        raise ValueError(f"link_weights has {len(link_weights)} values; the robot has {n_links} "
                         "links, one weight each")
    if not all(w > 0 and math.isfinite(w) for w in link_weights):
        raise ValueError(f"link_weights must be positive numbers, got {list(link_weights)}")
    if all(w == 1.0 for w in link_weights):
        return None
    return torch.tensor(link_weights, dtype=torch.float64)


@torch.no_grad()
def evaluate_rmse(network: DistanceNetwork, data: TrainingData, index: torch.Tensor,
                  batch_size: int = 16384, close_weight: float = 1.0,
                  link_weights: torch.Tensor | None = None,
                  distributed: Distributed = SINGLE_PROCESS) -> dict:
    """RMSE (mm) over all links, close (|d| <= 100 mm) and far points, and per link; and the
    training objective, the RMSE weighted by close_weight on the close outputs and by
    link_weights (L,) on each link's. Under torchrun each rank evaluates its share of ``index``
    and the sums are added over ranks, so every rank gets the same figures."""
    n = len(index)
    index = distributed.share(index)
    was_training = network.training
    network.eval()
    L = data.sdf.shape[1]
    sq_sum = torch.zeros(L, dtype=torch.float64)
    sq_close, n_close = torch.zeros(L, dtype=torch.float64), torch.zeros(L, dtype=torch.float64)
    for start in range(0, len(index), batch_size):
        q, p, d = data.batch(index[start:start + batch_size])
        err = (network(q, p) - d).double().cpu() ** 2  # (B, L)
        close = (d.abs() <= CLOSE_M).cpu()
        sq_sum += err.sum(0)
        sq_close += (err * close).sum(0)
        n_close += close.sum(0)
    network.train(was_training)
    if distributed.active:  # (3, L): every rank's sums added
        sq_sum, sq_close, n_close = distributed.all_reduce_sum(torch.stack([sq_sum, sq_close, n_close]))
    n_far = n - n_close
    per_link = torch.sqrt(sq_sum / n) * 1e3
    close_sq, far_sq = sq_close.sum(), (sq_sum - sq_close).sum()
    rmse_mm = float(torch.sqrt(sq_sum.sum() / (n * L)) * 1e3)
    if close_weight == 1.0 and link_weights is None:
        objective_mm = rmse_mm
    else:
        per_link_weight = torch.ones(L, dtype=torch.float64) if link_weights is None else link_weights
        # per link (L,): the weighted sum of squared errors and the sum of the weights
        weighted_sq = close_weight * sq_close + (sq_sum - sq_close)
        weight_sum = close_weight * n_close + n_far
        objective_mm = float(torch.sqrt((per_link_weight * weighted_sq).sum()
                                        / (per_link_weight * weight_sum).sum()) * 1e3)
    return {
        "objective_mm": objective_mm,
        "rmse_mm": rmse_mm,
        "rmse_close_mm": float(torch.sqrt(close_sq / n_close.sum().clamp(min=1)) * 1e3),
        "rmse_far_mm": float(torch.sqrt(far_sq / n_far.sum().clamp(min=1)) * 1e3),
        "per_link_rmse_mm": [float(x) for x in per_link],
    }
