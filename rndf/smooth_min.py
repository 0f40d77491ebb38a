"""A smooth minimum over links and its gradient: what gradient-based optimisers (SLSQP and the
like) handle better than the hard minimum.

For a point's distances d_l to the links and a temperature T (metres),

    d_T = -T log sum_l exp(-d_l / T),    d d_T / dx = sum_l s_l d d_l / dx,   s = softmax(-d / T),

x being q or p. d_T is smooth: its gradient turns continuously from one link's to the next's
where the closest link changes, where the hard minimum's jumps. It is bounded,

    min_l d_l - T log L <= d_T <= min_l d_l,

so it is never farther than the hard minimum (a constraint d_T >= margin keeps every link at
least that margin away) and at most T log L closer (with L = 8 links and T = 1 cm, 2.1 cm; the
links beyond a few T of the closest weigh nothing). T -> 0 gives the hard minimum.

The gradient takes one of two routes, whichever costs less for the pass. Where few links weigh
anything (the closest link clear of the next by several T: about one link per sample), a row's
k-th heaviest link's derivatives come from one reverse pass seeded at that link (the
evaluator's ``min_distance_and_gradient(link=)``) for the links whose weight is at least
``WEIGHT_FLOOR`` (the rest change the gradient by less than L x WEIGHT_FLOOR of a link's); each
such pass costs about half the full Jacobian of every link. Where more than
``SEEDED_PAIRS_PER_SAMPLE`` links per sample weigh in, the full Jacobian, contracted with the
weights (exact, no floor).

    out = smooth_min_distance_and_gradient(evaluator, q, p, temperature=0.01, wrt_q=True)
    out.d_smooth (B,), out.weights (B, L), out.dd_dq (B, m)
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol

import torch
from torch import Tensor

from rndf.networks import DistanceJacobian, MinDistanceGradient

__all__ = ["SEEDED_PAIRS_PER_SAMPLE", "WEIGHT_FLOOR", "SmoothMinGradient", "check_temperature",
           "smooth_from_distances", "smooth_min_distance_and_gradient"]

WEIGHT_FLOOR = 1e-7  # links lighter than this leave the seeded route's gradient out
# above this many weighted links per sample, the full Jacobian costs less than the seeded passes
# (a seeded pass with its forward is about 1.9x the values, the full Jacobian about 4x, on the
# fast path)
SEEDED_PAIRS_PER_SAMPLE = 2.0


class _Evaluator(Protocol):
    def distance(self, q: Tensor, p: Tensor) -> Tensor: ...

    def distance_and_jacobian(self, q: Tensor, p: Tensor, *, wrt_q: bool = True,
                              wrt_p: bool = False) -> DistanceJacobian: ...

    def min_distance_and_gradient(self, q: Tensor, p: Tensor, *, wrt_q: bool = True, wrt_p: bool = False,
                                  link: Tensor | None = None) -> MinDistanceGradient: ...


class SmoothMinGradient(NamedTuple):
    """d: (B, L) every link's distance; d_smooth: (B,) the smooth minimum; weights: (B, L) the
    links' softmax weights; dd_dq: (B, m) | None and dd_dp: (B, 3) | None, of d_smooth."""

    d: Tensor
    d_smooth: Tensor
    weights: Tensor
    dd_dq: Tensor | None
    dd_dp: Tensor | None


def check_temperature(temperature: float) -> float:
    """The temperature as a float; ValueError unless finite and > 0."""
    value = float(temperature)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"temperature must be a finite number of metres > 0, got {temperature!r}")
    return value


def smooth_from_distances(d: Tensor, temperature: float) -> tuple[Tensor, Tensor]:
    """d (B, L) -> (d_smooth (B,), weights (B, L)); logsumexp keeps it finite for any d."""
    t = check_temperature(temperature)
    scaled = -d / t
    return -t * torch.logsumexp(scaled, dim=1), torch.softmax(scaled, dim=1)


def smooth_min_distance_and_gradient(evaluator: _Evaluator, q: Tensor, p: Tensor, *, temperature: float,
                                     wrt_q: bool = True, wrt_p: bool = False) -> SmoothMinGradient:
    """The smooth minimum over links of q (B, m), p (B, 3) and its derivatives (see the module)."""
    d = evaluator.distance(q, p)  # (B, L)
    d_smooth, weights = smooth_from_distances(d, temperature)
    rows_total = q.shape[0]
    dd_dq = q.new_zeros((rows_total, q.shape[1])) if wrt_q else None
    dd_dp = q.new_zeros((rows_total, 3)) if wrt_p else None
    if not (wrt_q or wrt_p) or rows_total == 0:
        return SmoothMinGradient(d, d_smooth, weights, dd_dq, dd_dp)
    if float((weights >= WEIGHT_FLOOR).sum()) > SEEDED_PAIRS_PER_SAMPLE * rows_total:
        full = evaluator.distance_and_jacobian(q, p, wrt_q=wrt_q, wrt_p=wrt_p)
        _, weights = smooth_from_distances(full.d, temperature)  # the weights of this pass's d
        if dd_dq is not None and full.dd_dq is not None:
            dd_dq = (weights[:, :, None] * full.dd_dq).sum(dim=1)
        if dd_dp is not None and full.dd_dp is not None:
            dd_dp = (weights[:, :, None] * full.dd_dp).sum(dim=1)
        return SmoothMinGradient(d, d_smooth, weights, dd_dq, dd_dp)
    heaviest, order = weights.sort(dim=1, descending=True)  # (B, L) each
    for rank in range(d.shape[1]):
        rows = (heaviest[:, rank] >= WEIGHT_FLOOR).nonzero().squeeze(1)
        if rows.numel() == 0:
            break
        link = order[rows, rank]
        out = evaluator.min_distance_and_gradient(q[rows], p[rows], wrt_q=wrt_q, wrt_p=wrt_p, link=link)
        weight = heaviest[rows, rank, None]  # (R, 1)
        if dd_dq is not None and out.dd_dq is not None:
            dd_dq[rows] += weight * out.dd_dq
        if dd_dp is not None and out.dd_dp is not None:
            dd_dp[rows] += weight * out.dd_dp
    return SmoothMinGradient(d, d_smooth, weights, dd_dq, dd_dp)
