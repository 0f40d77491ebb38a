"""A composite's close RMSE per link beside its parts' on the same samples and on their own sets.

    python scripts/composite_vs_parts.py [--composite rndf/models/iiwa-allegro.composite.json]
        [--data data/iiwa-allegro-test] [--reports docs/models]

On the whole system's held-out set (``rndf-train data --robot iiwa-allegro --configs 1000 --seed
1``), for every link: the composite's close RMSE (|d_true| <= 100 mm, as ``rndf-train eval``); the
same link's part network (the arm model, a chain model) evaluated on the same samples with the
points moved into the chain's frame by an independent forward kinematics (pytorch-kinematics on
the system's URDF, not the composite's own code); and the part's figure on its own test set
(``docs/models/<part model>/report.json``). The first two agree where the composite adds no
error of its own; the third differs by what the two test sets sample.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytorch_kinematics as pk
import torch

from rndf.composite import load_composite
from rndf_training.dataset import Dataset

CLOSE_M = 0.1


def _own_figures(reports: Path, model_id: str) -> dict[str, float]:
    path = reports / model_id / "report.json"
    if not path.is_file():
        return {}
    per_link = json.loads(path.read_text())["distance"]["per_link"]
    return {row["link"]: row["rmse_close_mm"] for row in per_link}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--composite", default="rndf/models/iiwa-allegro.composite.json")
    parser.add_argument("--data", default="data/iiwa-allegro-test")
    parser.add_argument("--reports", default="docs/models")
    args = parser.parse_args()
    torch.set_num_threads(1)
    composite = load_composite(args.composite)
    data = Dataset(args.data).load(("q", "points", "sdf"))
    q_all, points_all, sdf_all = data["q"], data["points"], data["sdf"]  # (C, 23), (C, P, 3), (C, P, L)
    names = composite.robot.link_names
    chain = pk.build_chain_from_urdf(composite.robot.urdf_text.encode()).to(dtype=torch.float64)
    pk_order = chain.get_joint_parameter_names()
    column = [composite.robot.joint_names.index(name) for name in pk_order]

    composite_d = np.empty_like(sdf_all)
    parts_d = np.empty_like(sdf_all)
    for c in range(q_all.shape[0]):
        q = torch.from_numpy(q_all[c]).expand(points_all.shape[1], -1)  # (P, 23): one configuration
        p = torch.from_numpy(points_all[c]).contiguous()  # (P, 3), base frame
        composite_d[c] = composite.distance(q, p).numpy()
        arm = composite.arm
        parts_d[c, :, arm.link_slice] = arm.values(q[:, arm.joint_index], p).numpy()
        for part in composite.chains:
            zeroed = q_all[c].astype(np.float64).copy()
            zeroed[part.joint_index] = 0.0  # the chain's frame: its first link at its joints' zero
            poses = chain.forward_kinematics(torch.from_numpy(zeroed[column])[None])
            base = poses[names[part.link_slice.start]].get_matrix()[0]  # (4, 4), base frame
            local = (p.double() - base[:3, 3]) @ base[:3, :3]  # R^T (p - t) for every row
            q_part = q[:, part.joint_index].contiguous()
            parts_d[c, :, part.link_slice] = part.values(q_part, local.float().contiguous()).numpy()

    print("| link | part model | composite, close RMSE (mm) | the part on the same samples | difference "
          "| the part on its own test set | difference |")
    print("|---|---|---|---|---|---|---|")
    worst_same = worst_own = 0.0
    for part in composite.parts:
        own = _own_figures(Path(args.reports), part.checkpoint.model_id)
        for index in range(part.link_slice.start, part.link_slice.stop):
            truth = sdf_all[..., index]
            close = np.abs(truth) <= CLOSE_M
            rmse = [float(np.sqrt(np.mean((d[..., index][close] - truth[close]) ** 2))) * 1e3
                    for d in (composite_d, parts_d)]
            own_name = part.checkpoint.robot.link_names[index - part.link_slice.start]
            own_rmse = own.get(own_name)
            worst_same = max(worst_same, abs(rmse[0] - rmse[1]))
            own_text = diff_text = "n/a"
            if own_rmse is not None:
                worst_own = max(worst_own, abs(rmse[0] - own_rmse))
                own_text, diff_text = f"{own_rmse:.3f} ({own_name})", f"{rmse[0] - own_rmse:+.3f}"
            print(f"| {names[index]} | {part.checkpoint.model_id} | {rmse[0]:.3f} | {rmse[1]:.3f} | "
                  f"{rmse[0] - rmse[1]:+.4f} | {own_text} | {diff_text} |")
    print(f"\nlargest difference: {worst_same:.4f} mm on the same samples, {worst_own:.3f} mm against the "
          "parts' own test sets")


if __name__ == "__main__":
    main()
