#!/usr/bin/env python
"""Record in checkpoints the box of the points they were trained on (rndf.domain).

    python scripts/record_domain.py rndf/models/*.safetensors [--data data/iiwa-train]

``rndf-train fit`` records it in the checkpoints it writes; this is for checkpoints
trained before it did. The box is the training set's points' bounding box; a checkpoint
whose dataset manifest is not that set's is refused. Prints each box.
"""

from __future__ import annotations

import argparse
import sys

import torch

from rndf.checkpoint import load_checkpoint, record_domain
from rndf.domain import Domain
from rndf_training.dataset import Dataset


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("models", nargs="+", help="checkpoints (.safetensors) to update in place")
    parser.add_argument("--data", default="data/iiwa-train", help="the training set they were trained on")
    args = parser.parse_args()
    dataset = Dataset(args.data)
    points = torch.from_numpy(dataset.load(("points",))["points"].reshape(-1, 3))
    domain = Domain.from_points(points)
    for path in args.models:
        checkpoint = load_checkpoint(path)
        trained_on = checkpoint.dataset.get("manifest_sha256")
        if trained_on != dataset.manifest_sha256:
            print(f"{path}: trained on dataset {str(trained_on)[:12]}, not {args.data} "
                  f"({dataset.manifest_sha256[:12]}): left alone", file=sys.stderr)
            return 2
        record_domain(path, domain)
        print(f"{path}: domain {domain.lower} - {domain.upper} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
