"""rndf.smooth_min: the smooth minimum against its definition, its bounds, its gradient against
the weighted full Jacobian and finite differences, on the fast path and the eager network."""

from __future__ import annotations

import math

import pytest
import torch
from random_rndf import L, inputs, rndf

from rndf.fast import EagerEvaluator, FastRNDF
from rndf.networks import distance_and_jacobian
from rndf.smooth_min import check_temperature, smooth_min_distance_and_gradient


@pytest.mark.parametrize("make", [lambda net: FastRNDF(net, native=False, workers=1),
                                  lambda net: EagerEvaluator(net)], ids=["torch", "eager"])
@pytest.mark.parametrize("temperature", [0.002, 0.02, 0.2])
def test_the_gradient_is_the_weighted_full_jacobian(make, temperature):
    net = rndf(32, 2.0, dtype=torch.float64)
    q, p = inputs(64, dtype=torch.float64)
    out = smooth_min_distance_and_gradient(make(net), q, p, temperature=temperature, wrt_q=True, wrt_p=True)
    with torch.no_grad():
        d, dd_dq, dd_dp = distance_and_jacobian(net, q, p, wrt_q=True, wrt_p=True)
    want = -temperature * torch.logsumexp(-d / temperature, dim=1)
    assert torch.allclose(out.d_smooth, want, atol=1e-12)
    weights = torch.softmax(-d / temperature, dim=1)
    assert torch.allclose(out.weights, weights, atol=1e-12)
    assert torch.allclose(out.dd_dq, (weights[:, :, None] * dd_dq).sum(1), atol=1e-6)
    assert torch.allclose(out.dd_dp, (weights[:, :, None] * dd_dp).sum(1), atol=1e-6)
    hard = d.min(dim=1).values
    assert bool((out.d_smooth <= hard + 1e-12).all())  # never farther than the hard minimum
    assert bool((out.d_smooth >= hard - temperature * math.log(L) - 1e-12).all())


def test_the_gradient_matches_finite_differences_of_the_smooth_minimum():
    net = rndf(32, 2.0, dtype=torch.float64)
    evaluator = EagerEvaluator(net)
    q, p = inputs(8, dtype=torch.float64)
    out = smooth_min_distance_and_gradient(evaluator, q, p, temperature=0.05, wrt_q=True, wrt_p=True)
    eps = 1e-6

    def smooth(q_, p_):
        return smooth_min_distance_and_gradient(evaluator, q_, p_, temperature=0.05, wrt_q=False).d_smooth

    fd_q = torch.stack([(smooth(q + eps * e, p) - smooth(q - eps * e, p)) / (2 * eps)
                        for e in torch.eye(q.shape[1], dtype=q.dtype)], dim=1)
    fd_p = torch.stack([(smooth(q, p + eps * e) - smooth(q, p - eps * e)) / (2 * eps)
                        for e in torch.eye(3, dtype=q.dtype)], dim=1)
    assert torch.allclose(out.dd_dq, fd_q, atol=1e-6)
    assert torch.allclose(out.dd_dp, fd_p, atol=1e-6)


def test_a_low_temperature_is_the_hard_minimum_and_its_closest_links_gradient():
    net = rndf(32, 2.0, dtype=torch.float64)
    evaluator = FastRNDF(net, native=False, workers=1)
    q, p = inputs(32, dtype=torch.float64)
    soft = smooth_min_distance_and_gradient(evaluator, q, p, temperature=1e-6, wrt_q=True)
    hard = evaluator.min_distance_and_gradient(q, p, wrt_q=True)
    gap = (hard.d.sort(dim=1).values[:, 1] - hard.d_min)  # rows whose two closest links are clear
    clear = gap > 1e-4
    assert int(clear.sum()) > 20
    assert torch.allclose(soft.d_smooth[clear], hard.d_min[clear], atol=1e-12)
    assert torch.allclose(soft.dd_dq[clear], hard.dd_dq[clear], atol=1e-12)


@pytest.mark.parametrize("bad", [0.0, -0.01, math.inf, math.nan])
def test_a_bad_temperature_is_refused(bad):
    with pytest.raises(ValueError, match="temperature must be a finite number of metres > 0"):
        check_temperature(bad)
