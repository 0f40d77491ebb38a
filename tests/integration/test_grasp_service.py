"""rndf-grasp through the service: the bundled iiwa-allegro composite served by the real
server, the planner's kinematics from ForwardKinematics and its distances from Distance, the
result judged by exact geometry. Runs where the composite is bundled
(rndf/models/iiwa-allegro.composite.json)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from rndf_grasp import PlannerConfig, ServiceBackend, plan_grasp, scene_from_dict

pytestmark = pytest.mark.slow

MODELS = Path(__file__).resolve().parents[2] / "rndf" / "models"
COMPOSITE = MODELS / "iiwa-allegro.composite.json"
SCENE = {
    "units": "m",
    "object": {"shape": "sphere", "radius": 0.04, "position": [0.6, 0.05, 0.041]},
    "obstacles": [{"shape": "box", "size": [0.05, 0.05, 0.12], "position": [0.6, -0.2, 0.06]}],
}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    if not COMPOSITE.is_file():
        pytest.skip("the iiwa-allegro composite is not bundled (rndf/models/iiwa-allegro.composite.json)")
    from rndf_server.app import run_server
    from rndf_server.config import ServerConfig

    directory = tmp_path_factory.mktemp("grasp-models")
    description = json.loads(COMPOSITE.read_text())
    for name in [description["arm"]["checkpoint"], *(c["checkpoint"] for c in description["chains"])]:
        (directory / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(MODELS / name, directory / name)
    shutil.copy(COMPOSITE, directory / COMPOSITE.name)
    with run_server(ServerConfig(address="127.0.0.1:0", model_dir=directory, torch_threads=1)) as running:
        yield running


def test_kinematics_through_the_service_are_the_exact_ones(server):
    from rndf_grasp.exact import ExactBackend

    service, exact = ServiceBackend(server.address), ExactBackend()
    assert service.link_names == exact.link_names and service.joint_names == exact.joint_names
    q = np.r_[0.1, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0, np.tile([0.0, 0.3, 0.3, 0.3], 3), 1.0, 0.3, 0.3, 0.3]
    poses, jacobian = service.kinematics(q)
    want_poses, want_jacobian = exact.kinematics(q)
    np.testing.assert_allclose(poses, want_poses, atol=1e-5)
    np.testing.assert_allclose(jacobian, want_jacobian, atol=1e-5)


def test_a_power_grasp_planned_through_the_service(server):
    from rndf_grasp.judge import ExactJudge

    backend = ServiceBackend(server.address)
    scene = scene_from_dict(SCENE)
    result = plan_grasp(backend, scene, "power", PlannerConfig(restarts=3, max_iterations=60))
    assert result.feasible and result.calls == backend.calls
    verdict = ExactJudge().judge(scene, "power", result.q)
    assert verdict.collision_free, verdict.summary()
