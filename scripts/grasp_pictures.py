"""Draw grasps that `rndf-grasp eval --out` recorded (PyBullet's headless renderer).

    python scripts/grasp_pictures.py docs/grasp/results/power-exact.jsonl power-0-001 docs/grasp/power.png

The scene is generated again from its name (``<type>-<seed>-<index>``), the robot drawn at
the recorded q.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from rndf_grasp.generator import generate_scenes
from rndf_grasp.physics import render_png


def main(records: str, scene_name: str, out: str) -> int:
    from rndf.robot import RobotDescription

    grasp_type, seed, index = scene_name.rsplit("-", 2)
    lines = Path(records).read_text().splitlines()
    record = next(r for r in map(json.loads, lines) if r["scene"] == scene_name)
    scene = generate_scenes(grasp_type, int(index) + 1, int(seed))[int(index)]
    joints = RobotDescription.load("iiwa-allegro").joint_names
    render_png(scene, np.array(record["plan"]["q"]), joints, Path(out))
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:4]))
