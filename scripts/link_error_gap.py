"""Is a model's error along the chain a generalisation gap, or does it fit its training set no
better? Per link, the close and far RMSE (|d| <= 100 mm, the paper's split) on configurations
it was trained on, on the validation configurations it never trained on (the split
``rndf-train fit`` makes from its seed and validation fraction), and on the held-out test set;
then, on the test set, how the close error is spread: median, 99th and 99.9th percentiles
and the share of the squared error in the worst 0.1 % of points (an error made of a few
outliers, such as sign flips in mesh holes, has most of it there).

    python scripts/link_error_gap.py rndf/models/iiwa-rndf-k64.safetensors \
        --train data/iiwa-train --test data/iiwa-test [--configs 1000]

Equal train and test errors mean that more samples of the same kind will not help that
link: the model underfits it.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from rndf.checkpoint import load_checkpoint
from rndf.fast import fast_evaluator
from rndf_training.dataset import Dataset
from rndf_training.evaluate import CLOSE_M, check_dataset_matches


def configurations(dataset: Dataset, chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The chosen configurations (sorted indices): q (C, m), points (C, N, 3), sdf (C, N, L)."""
    parts: dict[str, list[np.ndarray]] = {"q": [], "points": [], "sdf": []}
    first = 0
    for arrays in dataset.shards():
        count = arrays["q"].shape[0]
        local = chosen[(chosen >= first) & (chosen < first + count)] - first
        for name, part in parts.items():
            part.append(np.asarray(arrays[name][local]))
        first += count
    q, points, sdf = (np.concatenate(parts[name]) for name in ("q", "points", "sdf"))
    return q, points, sdf


def errors_mm(network: torch.nn.Module, q: np.ndarray, points: np.ndarray,
              sdf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed error (C * N, L) in mm and the true distance (C * N, L) in m, sample-major."""
    n_points = points.shape[1]
    q_rows = torch.from_numpy(np.repeat(q, n_points, axis=0))  # (C * N, m)
    p_rows = torch.from_numpy(points.reshape(-1, 3))  # (C * N, 3)
    with torch.no_grad():
        predicted = fast_evaluator(network, workers=1).distance(q_rows, p_rows).numpy()
    true = sdf.reshape(-1, sdf.shape[-1])
    return (predicted - true) * 1e3, true


def rmse_by_link(error: np.ndarray, mask: np.ndarray) -> list[float]:
    return [float(np.sqrt(np.mean(error[mask[:, i], i] ** 2))) for i in range(error.shape[1])]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", help="checkpoint (.safetensors) trained on --train")
    parser.add_argument("--train", default="data/iiwa-train", help="the model's training dataset")
    parser.add_argument("--test", default="data/iiwa-test", help="held-out dataset")
    parser.add_argument("--configs", type=int, default=1000,
                        help="training and validation configurations to evaluate, each")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    checkpoint = load_checkpoint(args.model)
    train, test = Dataset(args.train), Dataset(args.test)
    for dataset in (train, test):
        check_dataset_matches(checkpoint, dataset)
    if checkpoint.dataset.get("manifest_sha256") not in (None, train.manifest_sha256):
        parser.error(f"{args.model} was not trained on {args.train} (manifest sha256 differs)")
    config = (checkpoint.training or {}).get("config", {})
    n_configs = int(train.manifest["n_configs"])
    order = np.random.default_rng(config.get("seed", 0)).permutation(n_configs)  # fit's split
    n_val = max(1, round(config.get("val_fraction", 0.02) * n_configs))
    splits = {
        "train": (train, np.sort(order[n_val:][: args.configs])),
        "validation": (train, np.sort(order[:n_val][: args.configs])),
        "test": (test, np.arange(int(test.manifest["n_configs"]))),
    }
    links = len(checkpoint.robot.link_names)
    print(f"{checkpoint.model_id} {checkpoint.model_version}: RMSE by link 0..{links - 1}, mm")
    for name, (dataset, chosen) in splits.items():
        error, true = errors_mm(checkpoint.network, *configurations(dataset, chosen))
        close = np.abs(true) <= CLOSE_M
        close_rmse, far_rmse = rmse_by_link(error, close), rmse_by_link(error, ~close)
        print(f"  {name:10s} ({len(chosen):5d} configurations) close "
              + " ".join(f"{x:5.2f}" for x in close_rmse)
              + f" | mean close {np.mean(close_rmse):.2f}, far {np.mean(far_rmse):.2f}")
    print("  test set, |close error| by link: median, p99, p99.9 (mm), share of squared error "
          "in the worst 0.1 %")
    for i in range(links):
        magnitude = np.sort(np.abs(error[close[:, i], i]))
        worst = magnitude[int(0.999 * len(magnitude)):]
        share = float((worst ** 2).sum() / (magnitude ** 2).sum())
        print(f"    link {i}: {np.median(magnitude):5.2f} {np.percentile(magnitude, 99):6.2f} "
              f"{np.percentile(magnitude, 99.9):6.2f}  {share:.2f}")


if __name__ == "__main__":
    main()
