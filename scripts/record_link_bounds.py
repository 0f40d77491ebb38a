#!/usr/bin/env python
"""Record in checkpoints the bounding spheres of their robot's links (rndf.bounds).

    python scripts/record_link_bounds.py rndf/models/*.safetensors

``rndf-train fit`` records them in the checkpoints it writes; this is for checkpoints
trained before it did. The spheres are fitted to the meshes of the checkpoint's robot,
loaded as the preset of its name (or ``--urdf``); a robot whose URDF is not the
checkpoint's is refused. The slack is ``rndf.bounds.default_slack`` of the checkpoint's
evaluation record. The weights are copied as they are: the script checks that every tensor
is bit for bit the same afterwards and that the network's outputs on random samples are
unchanged. Prints each link's spheres.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from rndf.bounds import bounds_from_robot, default_slack
from rndf.checkpoint import load_checkpoint, record_link_bounds
from rndf.robot import RobotDescription


def _outputs(path: str, q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return load_checkpoint(path).network(q, p)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("models", nargs="+", help="checkpoints (.safetensors) to update in place")
    parser.add_argument("--urdf", help="the robot's URDF (default: the preset of its name)")
    parser.add_argument("--max-spheres", type=int, default=6, help="spheres per link at most")
    args = parser.parse_args(argv)
    from safetensors.torch import load_file

    for path in args.models:
        checkpoint = load_checkpoint(path)
        info = checkpoint.robot
        robot = RobotDescription.load(args.urdf or info.name, geometry=info.geometry,
                                      links=tuple(info.link_names))
        if robot.urdf_sha256 != info.urdf_sha256:
            print(f"{path}: trained on another URDF of {info.name!r}; left alone", file=sys.stderr)
            return 2
        bounds = bounds_from_robot(robot, default_slack(checkpoint.evaluation), args.max_spheres)
        before = load_file(path)
        rng = np.random.default_rng(0)
        q = torch.from_numpy(robot.sample_q(512, rng).astype(np.float32))
        p = torch.from_numpy(rng.uniform(-1.0, 1.0, (512, 3)).astype(np.float32))
        outputs = _outputs(path, q, p)
        record_link_bounds(path, bounds)
        after = load_file(path)
        changed = [name for name in before if not torch.equal(before[name], after[name])]
        if changed or set(before) != set(after):
            print(f"{path}: weights changed ({changed[:5]}); this is a bug", file=sys.stderr)
            return 1
        if not torch.equal(outputs, _outputs(path, q, p)):
            print(f"{path}: outputs changed; this is a bug", file=sys.stderr)
            return 1
        print(f"{path}: slack {bounds.slack_m * 1000:.1f} mm; weights and outputs unchanged")
        for name, spheres in bounds.links.items():
            radii = ", ".join(f"{r * 1000:.0f}" for r in spheres.radii)
            print(f"  {name}: {spheres.radii.size} spheres, radii {radii} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
