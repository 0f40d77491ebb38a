"""The trainer's loss weights (--close-weight, --link-weights), its sampling pool
(--oversample-links), and the validation objective that chooses the best checkpoint: both
are the weighted RMSE sqrt(sum w e^2 / sum w)."""

from __future__ import annotations

import pytest
import torch
from random_rndf import L, inputs, rndf


def targets(n: int) -> torch.Tensor:
    """(n, L) true distances in -0.1 .. 0.3 m: close and far outputs both."""
    return torch.rand(n, L, generator=torch.Generator().manual_seed(2)) * 0.4 - 0.1


def test_loss_weights_mark_the_close_outputs():
    from rndf_training.train import loss_weights

    d = torch.tensor([[-0.25, -0.1, -0.02, 0.0], [0.05, 0.1, 0.1001, 1.2]])
    assert loss_weights(d, 1.0) is None  # the plain RMSE
    assert loss_weights(d, 3.0).tolist() == [[1.0, 3.0, 3.0, 3.0], [3.0, 3.0, 1.0, 1.0]]


def test_link_weights_scale_each_links_outputs():
    from rndf_training.train import link_weight_tensor, loss_weights

    d = torch.tensor([[-0.25, 0.05], [0.02, 0.3]])
    links = link_weight_tensor((2.0, 5.0), 2)
    assert loss_weights(d, 1.0, links).tolist() == [[2.0, 5.0], [2.0, 5.0]]
    assert loss_weights(d, 3.0, links).tolist() == [[2.0, 15.0], [6.0, 5.0]]
    assert link_weight_tensor((), 2) is None and link_weight_tensor((1.0, 1.0), 2) is None
    for bad, message in (((1.0,), "has 1 values"), ((1.0, -2.0), "positive"),
                         ((1.0, float("inf")), "positive")):
        with pytest.raises(ValueError, match=message):
            link_weight_tensor(bad, 2)


def test_weighted_objective_is_the_weighted_rmse():
    """evaluate_rmse's objective: sqrt(sum w e^2 / sum w) with the training loss's weights."""
    from rndf_training.train import evaluate_rmse, link_weight_tensor, loss_weights

    class Data:  # the TrainingData interface evaluate_rmse uses
        sdf = targets(300)

        def batch(self, index):
            q, p = inputs(300)
            return q[index], p[index], self.sdf[index]

    net = rndf(32, 2.0).eval()
    index = torch.arange(300)
    q, p = inputs(300)
    err = (net(q, p) - Data.sdf).double() ** 2
    for close, links in ((1.0, None), (4.0, None), (1.0, (1, 1, 1, 1, 1, 3, 4, 4)),
                         (4.0, (0.5, 1, 1, 1, 2, 3, 4, 4))):
        link_weights = None if links is None else link_weight_tensor(links, L)
        w = loss_weights(Data.sdf, close, link_weights)
        w = torch.ones_like(err) if w is None else w.double()
        want = 1e3 * torch.sqrt((w * err).sum() / w.sum()).item()
        got = evaluate_rmse(net, Data(), index, batch_size=128, close_weight=close,
                            link_weights=link_weights)
        assert got["objective_mm"] == pytest.approx(want, rel=1e-6)
        assert got["rmse_mm"] == pytest.approx(1e3 * err.mean().sqrt().item(), rel=1e-6)


def test_sampling_pool_repeats_the_samples_near_the_chosen_links():
    """--oversample-links 1,2 --oversample-factor 3: a sample within 100 mm of link 1 or 2
    is in the pool 3 times, every other training sample once, validation samples never."""
    from rndf_training.train import sampling_pool

    class Data:  # the TrainingData interface sampling_pool uses
        sdf = torch.tensor([[0.0, 0.5, 0.5], [0.5, 0.1, 0.5], [0.5, 0.5, -0.05],
                            [0.5, 0.2, -0.3], [0.5, -0.01, 0.0], [0.01, 0.5, 0.5]])

    train_index = torch.tensor([0, 1, 2, 3, 5])  # sample 4 is held out
    assert sampling_pool(Data(), train_index, (), 1) is train_index
    counts = torch.bincount(sampling_pool(Data(), train_index, (1, 2), 3), minlength=6)
    assert counts.tolist() == [1, 3, 3, 1, 0, 1]
    counts = torch.bincount(sampling_pool(Data(), train_index, (0,), 2), minlength=6)
    assert counts.tolist() == [2, 1, 1, 1, 0, 2]
    for links, factor, message in (((1,), 1, "at least 2"), ((1,), 2.5, "whole number"),
                                   ((3,), 2, r"link indices in 0\.\.2"), ((1, 1), 2, "distinct"),
                                   ((-1,), 2, "link indices")):
        with pytest.raises(ValueError, match=message):
            sampling_pool(Data(), train_index, links, factor)
