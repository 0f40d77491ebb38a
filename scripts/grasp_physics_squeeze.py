"""Run the PyBullet lift test again on the grasps an `rndf-grasp eval --out` file recorded,
with other squeezes (the planner is not run again): how much the held rate owes to it.

    python scripts/grasp_physics_squeeze.py docs/grasp/results/power-exact.jsonl 0.15 0.3
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from rndf_grasp.generator import generate_scenes
from rndf_grasp.hand import PALM
from rndf_grasp.ik import lift_configuration
from rndf_grasp.physics import physics_check


def main(records: str, *squeezes: str) -> int:
    from rndf_grasp.exact import ExactBackend

    exact = ExactBackend()
    palm = list(exact.link_names).index(PALM)
    rows = [json.loads(line) for line in Path(records).read_text().splitlines()]
    planned = [r for r in rows if r.get("planned")]
    held = {float(s): 0 for s in squeezes}
    for record in planned:
        grasp_type, seed, index = record["scene"].rsplit("-", 2)
        scene = generate_scenes(grasp_type, int(index) + 1, int(seed))[int(index)]
        q = np.array(record["plan"]["q"])
        q_lift = lift_configuration(exact, q, palm_index=palm)
        for squeeze in held:
            outcome = physics_check(
                scene, grasp_type, q, q_lift, exact.joint_names, exact.upper, squeeze=squeeze
            )
            held[squeeze] += outcome.held
    for squeeze, count in held.items():
        print(f"squeeze {squeeze:g} rad: held {count} of {len(rows)} ({100 * count / len(rows):.0f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
