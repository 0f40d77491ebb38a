"""scripts/plan_ompl.py, the OMPL example: RRTConnect through rndf_client.ompl on a seeded scene
(and the same planner with PyBullet's check), every path checked against exact mesh distances."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

pytest.importorskip("ompl")
pytest.importorskip("pybullet")

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
import plan_ompl


def test_the_example_plans_clear_paths(tmp_path):
    out = tmp_path / "runs.json"
    assert plan_ompl.main(["--scenes", "1", "--seed", "5", "--time-limit", "15", "--check-step", "0.02",
                           "--json", str(out)]) == 0
    record = json.loads(out.read_text())
    runs = {r["checker"]: r for r in record["runs"]}
    assert set(runs) == {"rndf", "pybullet"}
    rndf = runs["rndf"]
    assert rndf["solved"] and rndf["path_states"] >= 2
    assert rndf["clearance_m"] >= 0.02 - plan_ompl.TOLERANCE_M  # exact mesh distances
    assert rndf["states_checked"] > 0 and rndf["calls"] > 0


def test_scene_helpers():
    obstacles = plan_ompl.make_obstacles(3)
    assert 3 <= len(obstacles) <= 6 and obstacles == plan_ompl.make_obstacles(3)
    points = plan_ompl.obstacle_points(obstacles, 0.025)
    assert points.shape[1] == 3 and 300 < len(points) < 3000
    import numpy as np

    path = np.array([[0.0, 0.0], [0.1, -0.05]])
    dense = plan_ompl.densify(path, 0.01)
    assert len(dense) == 11 and np.abs(np.diff(dense, axis=0)).max() <= 0.01 + 1e-12
