#!/usr/bin/env python
"""What models answer beyond the box they were trained in, raw and as served (rndf.domain).

    python scripts/beyond_the_box.py rndf/models/*.safetensors [--samples 50000] [--reach 2.0]

Draws q uniform within each model's joint limits and p uniform in +-reach m (base frame),
keeps the points outside the checkpoint's trained box and prints, for the network itself
and for the server's evaluator (the bound from the projection on the box): the smallest
and largest distance, and the share of points that would count as a collision (the
minimum over links below 30 mm). Every such point is at least |p - c| from the box, so
its true distance is at least that: no collision is right for all of them.
"""

from __future__ import annotations

import argparse

import torch

from rndf.checkpoint import load_checkpoint
from rndf_server.compute import Evaluator, Kind

COLLIDED_M = 0.03


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("models", nargs="+")
    parser.add_argument("--samples", type=int, default=50000)
    parser.add_argument("--reach", type=float, default=2.0, help="points uniform in +-reach m")
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args()
    for path in args.models:
        checkpoint = load_checkpoint(path)
        if checkpoint.domain is None:
            print(f"{path}: no trained box recorded (scripts/record_domain.py)")
            continue
        g = torch.Generator().manual_seed(args.seed)
        lower, upper = torch.tensor(checkpoint.robot.joint_limits, dtype=torch.float32).T
        q = lower + torch.rand(args.samples, len(lower), generator=g) * (upper - lower)
        p = (torch.rand(args.samples, 3, generator=g) * 2 - 1) * args.reach
        _, outside = checkpoint.domain.project(p)
        q, p = q[outside], p[outside]
        with torch.no_grad():
            raw = checkpoint.network(q, p)
        served = Evaluator(checkpoint.network, domain=checkpoint.domain)(Kind(), q, p).d
        box = " x ".join(f"[{lo:.3f}, {hi:.3f}]" for lo, hi in zip(checkpoint.domain.lower,
                                                                 checkpoint.domain.upper, strict=True))
        print(f"{checkpoint.model_id} {checkpoint.model_version}: {len(p):,} of {args.samples:,} points "
              f"beyond the box {box} m")
        for name, d in (("network", raw), ("served", served)):
            collided = (d.min(dim=1).values < COLLIDED_M).float().mean().item()
            print(f"  {name:8s} d from {d.min().item():10.3f} to {d.max().item():10.3f} m; "
                  f"counted as collisions: {100 * collided:.2f} %")


if __name__ == "__main__":
    main()
