#!/usr/bin/env python
"""Training step time: the C kernel's gradients against torch's autograd, side by side.

    python scripts/training_speed.py [--k 64 128] [--batch 4096] [--threads 1] [--rounds 15]
                                     [--clip-grad-norm 0.5]

For each K, two copies of one random RNDF train on the same random batch, a step of
each in turn (a round is 5 steps of one, then 5 of the other): RMSE loss, its gradients,
optionally clipped, fused Adam (what ``rndf-train fit`` does with ``--native on`` and ``--native off``).
Prints the median ms per step and the ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from rndf.networks import RNDF
from rndf_training.native_step import NativeLoss


def measure(k: int, batch: int, rounds: int, clip_grad_norm: float = 0.0) -> dict[str, float]:
    torch.manual_seed(0)
    nets = {"C kernel": RNDF(k=k), "autograd": RNDF(k=k)}
    nets["autograd"].load_state_dict(nets["C kernel"].state_dict())
    native = NativeLoss(nets["C kernel"], threads=torch.get_num_threads())
    # as rndf-train fit: with the kernel, the optimiser steps its one flat parameter
    parameters = {"C kernel": native.parameters(), "autograd": list(nets["autograd"].parameters())}
    optimizers = {name: torch.optim.Adam(params, lr=1e-3, fused=True) for name, params in parameters.items()}
    q = torch.rand(batch, 7) * 6 - 3
    p = torch.rand(batch, 3) * 2 - 1
    y = torch.rand(batch, 8) * 0.3

    def clip(name: str) -> None:
        if clip_grad_norm:
            torch.nn.utils.clip_grad_norm_(parameters[name], clip_grad_norm, foreach=True)

    def native_step() -> None:
        native(q, p, y)
        clip("C kernel")
        optimizers["C kernel"].step()

    def autograd_step() -> None:
        optimizers["autograd"].zero_grad(set_to_none=True)
        torch.sqrt(torch.mean((nets["autograd"](q, p) - y) ** 2)).backward()
        clip("autograd")
        optimizers["autograd"].step()

    steps = {"C kernel": native_step, "autograd": autograd_step}
    times: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(rounds):
        for name, step in steps.items():
            step()  # the first step after the other method's is not counted
            started = time.perf_counter()
            for _ in range(5):
                step()
            times[name].append((time.perf_counter() - started) / 5)
    return {name: statistics.median(t) for name, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--k", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--clip-grad-norm", type=float, default=0.0,
                        help="clip each step's gradient as rndf-train fit --clip-grad-norm does (0: off)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"batch {args.batch}, {args.threads} thread(s), median of {args.rounds} rounds of 5 steps\n")
    print("| K | C kernel (ms/step) | autograd (ms/step) | ratio |")
    print("|---|---|---|---|")
    for k in args.k:
        t = measure(k, args.batch, args.rounds, args.clip_grad_norm)
        print(f"| {k} | {1e3 * t['C kernel']:.1f} | {1e3 * t['autograd']:.1f} | "
              f"{t['autograd'] / t['C kernel']:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
