#!/usr/bin/env python
"""Would bf16 matrix products (AMX on this CPU) keep the fast path's accuracy bounds?

    python scripts/reduced_precision.py [--data data/iiwa-test] [--samples 100000]

Emulates products of operands split into bfloat16 parts (x = x_0 + x_1 + ..., each part
rounded to bf16, as bf16 matrix units would take them, accumulated in float32) for every
linear layer of the bundled models, and reports:

- values: max |d - d_eager| in m with the forward products split (the fast path must stay
  within 1e-5 m of the eager network);
- derivatives: max over samples of |J - J_autograd| / |J| (norms over all links and joints
  of a sample, the tests' measure; bound 1e-4) with the forward exact and the reverse
  products split, since the reverse pass is where 4/5 of the Jacobian's arithmetic is.

"bf16xP" below is P products of parts: x2w2 3p = hi*hi + hi*lo + lo*hi.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
import torch.nn.functional as F

from rndf.checkpoint import load_checkpoint
from rndf_training.bench import load_samples

MODELS = Path(__file__).resolve().parents[1] / "rndf" / "models"
# name: (parts of x, parts of w, products (i, j) of part i of x and part j of w)
VARIANTS = {
    "bf16x3 (2+2 parts)": (2, 2, [(0, 0), (0, 1), (1, 0)]),
    "bf16x4 (2+2 parts)": (2, 2, [(0, 0), (0, 1), (1, 0), (1, 1)]),
    "bf16x5 (3+3 parts)": (3, 3, [(0, 0), (0, 1), (1, 0), (0, 2), (2, 0)]),
    "bf16x6 (3+3 parts)": (3, 3, [(0, 0), (0, 1), (1, 0), (0, 2), (2, 0), (1, 1)]),
}
_linear = F.linear


def split(x: torch.Tensor, parts: int) -> list[torch.Tensor]:
    """x = sum of ``parts`` bf16-representable tensors (the last with the remainder dropped)."""
    out, rest = [], x
    for _ in range(parts):
        part = rest.bfloat16().float()
        out.append(part)
        rest = rest - part
    return out


def split_product(a: torch.Tensor, b: torch.Tensor, variant: str) -> torch.Tensor:
    """a (..., n) @ b (n, m) from split parts."""
    a_parts, b_parts, pairs = VARIANTS[variant]
    xa, xb = split(a, a_parts), split(b, b_parts)
    return sum(xa[i] @ xb[j] for i, j in pairs)


def values_error(net, q, p, variant: str) -> float:
    def linear(x, w, b=None):
        y = split_product(x, w.T, variant)
        return y if b is None else y + b

    with torch.no_grad():
        want = net(q, p)
        F.linear = linear
        try:
            got = net(q, p)
        finally:
            F.linear = _linear
    return (got - want).abs().max().item()


class _ReverseSplit(torch.autograd.Function):
    """An exact linear layer whose input cotangent is a split product: g (.., out) @ W (out, in)."""

    variant = ""

    @staticmethod
    def forward(ctx, x, w, b):
        ctx.save_for_backward(w)
        return _linear(x, w, b)

    @staticmethod
    def backward(ctx, g):
        (w,) = ctx.saved_tensors
        return split_product(g, w, _ReverseSplit.variant), None, None


def jacobian(net, q, p) -> torch.Tensor:
    """dd/dq (B, L, m) by L reverse passes (plain autograd: no vmap, so the Function above applies)."""
    q = q.clone().requires_grad_(True)
    d = net(q, p)
    rows = [torch.autograd.grad(d[:, k].sum(), q, retain_graph=True)[0] for k in range(d.shape[1])]
    return torch.stack(rows, 1)


def jacobian_error(net, q, p, variant: str) -> float:
    want = jacobian(net, q, p)
    _ReverseSplit.variant = variant
    F.linear = lambda x, w, b=None: _ReverseSplit.apply(x, w, b)
    try:
        got = jacobian(net, q, p)
    finally:
        F.linear = _linear
    diff = (got - want).flatten(1).norm(dim=1)
    return (diff / want.flatten(1).norm(dim=1).clamp_min(1e-12)).max().item()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path("data/iiwa-test"))
    parser.add_argument("--samples", type=int, default=100_000)
    parser.add_argument("--jacobian-samples", type=int, default=4000)
    args = parser.parse_args()
    samples = load_samples(args.data, args.samples, seed=0)
    q, p = torch.from_numpy(samples["q"]), torch.from_numpy(samples["p"])
    nj = args.jacobian_samples
    print("| model | products | values: max abs diff (m), bound 1e-5 | dd/dq: max rel diff, bound 1e-4 |")
    print("|---|---|---|---|")
    for path in sorted(MODELS.glob("*.safetensors")):
        net = load_checkpoint(path).network.eval()
        for parameter in net.parameters():
            parameter.requires_grad_(False)
        for variant in VARIANTS:
            v = values_error(net, q, p, variant)
            j = jacobian_error(net, q[:nj], p[:nj], variant)
            print(f"| {path.stem} | {variant} | {v:.2e} | {j:.2e} |")


if __name__ == "__main__":
    main()
