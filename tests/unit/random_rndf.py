"""Random RNDF networks and inputs shared by the fast-path tests (test_fast, test_native)."""

from __future__ import annotations

import torch

from rndf.networks import RNDF

M, L = 7, 8  # the iiwa's joints and links


def rndf(
    k: int = 32,
    gain: float = 1.0,
    *,
    n_joints: int = M,
    n_links: int = L,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
    head_widths: tuple[int, ...] | None = None,
) -> RNDF:
    """A random RNDF; gain > 1 scales every weight, so that distances vary with q and p as a
    trained network's do (a fresh one is nearly constant). ``head_widths``: None, the paper's."""
    torch.manual_seed(seed)
    net = RNDF(n_joints, n_links, k, head_widths=head_widths).eval()
    with torch.no_grad():
        for name, parameter in net.named_parameters():
            if name.endswith("weight"):
                parameter.mul_(gain)
    return net.to(dtype)


def inputs(n: int, n_joints: int = M, *, seed: int = 1, dtype: torch.dtype = torch.float32):
    """q (n, n_joints) in +-3 rad and p (n, 3) in +-1 m."""
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(n, n_joints, generator=g, dtype=torch.float64) * 2 - 1) * 3.0  # rad
    p = torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1  # m
    return q.to(dtype), p.to(dtype)


def relative(got: torch.Tensor, want: torch.Tensor) -> float:
    """max over samples of |got - want| / |want|, norms over all links and inputs of a sample."""
    if got.shape[0] == 0:
        return 0.0
    diff = (got - want).flatten(1).norm(dim=1)
    return (diff / want.flatten(1).norm(dim=1).clamp_min(1e-12)).max().item()
