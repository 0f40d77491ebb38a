"""Link 6's close error inside and outside the recess of its flange face.

The iiwa's link 6 has a circular recess (25 mm in radius, floor at local y = 71 mm)
on its output axis, where link 7 sits; docs/models/README.md found the networks
predicting it as if filled. This prints, for each model, link 6's close RMSE (|d| <=
100 mm) in a cylinder of that radius along the local y axis from y = 60 to 120 mm
(the recess and the space just beyond it), in the rest of the close points, and by
bands of y along the axis and of distance from it.

    python scripts/link6_recess.py rndf/models/iiwa-rndf-k64.safetensors \
        rndf/models/iiwa-rndf-k128.safetensors --data data/iiwa-test
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from rndf.checkpoint import load_checkpoint
from rndf.fast import fast_evaluator
from rndf_training.dataset import Dataset
from rndf_training.evaluate import CLOSE_M, check_dataset_matches, load_robot_for

LINK = 6
RECESS_RADIUS_M = 0.025
RECESS_Y_M = (0.06, 0.12)
AXIS_Y_BANDS_M = ((-0.10, 0.0), (0.0, 0.03), (0.03, 0.06), (0.06, 0.08), (0.08, 0.10), (0.10, 0.12),
                  (0.12, 0.20))
RADIUS_BANDS_M = ((0.025, 0.05), (0.05, 0.08), (0.08, 0.20))


def _summary(error_mm: np.ndarray, mask: np.ndarray) -> str:
    e = error_mm[mask]
    return f"RMSE {np.sqrt(np.mean(e ** 2)):5.2f} mm, mean {e.mean():+5.2f}, n {mask.sum()}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("models", nargs="+", help="iiwa checkpoints (.safetensors)")
    parser.add_argument("--data", default="data/iiwa-test", help="held-out dataset")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    dataset = Dataset(args.data)
    checkpoints = [load_checkpoint(path, expect_robot="iiwa") for path in args.models]
    for checkpoint in checkpoints:  # the labels must be of the models' robot
        check_dataset_matches(checkpoint, dataset)
    arrays = dataset.load(("q", "points", "sdf"))
    q, points, sdf = arrays["q"], arrays["points"], arrays["sdf"]  # (C, 7), (C, N, 3), (C, N, L)
    n_points = points.shape[1]
    robot = load_robot_for(checkpoints[0], dataset)
    pose = robot.forward_kinematics(q.astype(np.float64)).numpy()[:, LINK]
    rotation, origin = pose[:, :3, :3], pose[:, :3, 3]  # (C, 3, 3), (C, 3)
    # each point in link 6's frame, R^T (p - t): (C, N, 3) -> (C * N, 3)
    local = np.einsum("cji,cnj->cni", rotation, points - origin[:, None, :]).reshape(-1, 3)
    axis_y = local[:, 1]
    radius = np.hypot(local[:, 0], local[:, 2])
    true = sdf.reshape(-1, sdf.shape[-1])[:, LINK]
    close = np.abs(true) <= CLOSE_M
    recess = close & (radius <= RECESS_RADIUS_M) & (axis_y >= RECESS_Y_M[0]) & (axis_y <= RECESS_Y_M[1])
    q_rows = torch.from_numpy(np.repeat(q, n_points, axis=0))  # (C * N, 7)
    p_rows = torch.from_numpy(points.reshape(-1, 3))

    for checkpoint in checkpoints:
        with torch.no_grad():
            predicted = fast_evaluator(checkpoint.network, workers=1).distance(q_rows, p_rows).numpy()
        error_mm = (predicted[:, LINK] - true) * 1e3

        print(f"{checkpoint.model_id} {checkpoint.model_version}, link {LINK} close points:")
        print(f"  all                          {_summary(error_mm, close)}")
        print(f"  recess cylinder              {_summary(error_mm, recess)}")
        print(f"  the rest                     {_summary(error_mm, close & ~recess)}")
        for low, high in AXIS_Y_BANDS_M:
            mask = close & (radius <= RECESS_RADIUS_M) & (axis_y > low) & (axis_y <= high)
            print(f"  on the axis, y ({low * 1e3:4.0f}, {high * 1e3:4.0f}] mm  {_summary(error_mm, mask)}")
        for low, high in RADIUS_BANDS_M:
            mask = close & (radius > low) & (radius <= high)
            print(f"  off the axis, r ({low * 1e3:3.0f}, {high * 1e3:3.0f}] mm  {_summary(error_mm, mask)}")


if __name__ == "__main__":
    main()
