"""A composite model (the iiwa-allegro description over random-weight checkpoints of the real
robots) served by a real server on a loopback port and called with the real client: listed and
described like any model, every mode answers what the composite computes in process, the
Jacobian covers all 23 joints, bad joint counts are refused naming the model's joints, and a
broken composite is refused at load while the other models keep serving."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from composite_fixtures import write_composite

from rndf.composite import load_composite
from rndf_client import DistanceClient, InvalidArgument, NotFound
from rndf_server.app import run_server
from rndf_server.config import ServerConfig


def config(model_dir: Path) -> ServerConfig:
    return ServerConfig(address="127.0.0.1:0", model_dir=model_dir, torch_threads=1, drain_notice_s=0.0,
                        model_poll_s=0.0)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("composite-models")
    write_composite(directory)
    return directory


@pytest.fixture(scope="module")
def client(model_dir):
    with run_server(config(model_dir)) as server, DistanceClient(server.address) as client:
        yield client


@pytest.fixture(scope="module")
def in_process(model_dir):
    return load_composite(model_dir / "iiwa-allegro.composite.json")


def sample_q(model, n: int, seed: int = 0) -> np.ndarray:
    lower = np.array([j.lower for j in model.joints])
    upper = np.array([j.upper for j in model.joints])
    return np.random.default_rng(seed).uniform(lower, upper, size=(n, len(lower))).astype(np.float32)


def test_listed_and_described_like_any_model(client):
    assert {"arm", "iiwa-allegro"} <= {m.id for m in client.list_models().models}
    model = client.get_model("iiwa-allegro")
    assert len(model.joints) == 23 and model.joints[7].name == "joint_0.0"
    assert len(model.link_names) == 29 and model.link_names[8] == "palm_link"
    assert model.architecture.startswith("composite: arm rndf K=32, palm rndf K=32, index rndf")
    # the chain checkpoints in chains/ are the composite's parts, not models of their own
    assert "allegro-finger" not in {m.id for m in client.list_models().models}


def test_every_mode_answers_what_the_composite_computes(client, in_process):
    model = client.get_model("iiwa-allegro")
    q = sample_q(model, 3)
    poses = in_process.link_poses(torch.from_numpy(q)).numpy()
    points = (poses[:, [9, 14, 26], :3, 3].reshape(-1, 3) + 0.01).astype(np.float32)  # near fingertips
    qt, pt = torch.from_numpy(q), torch.from_numpy(points)

    paired = client.distance(q, points[:3], mode="paired", model_id="iiwa-allegro", jacobian=True)
    d, dd_dq, _ = in_process.distance_and_jacobian(qt, pt[:3], wrt_q=True)
    assert paired.d.shape == (3, 29) and paired.jacobian.shape == (3, 29, 23)
    np.testing.assert_allclose(paired.d, d.numpy(), atol=1e-6)
    np.testing.assert_allclose(paired.jacobian, dd_dq.numpy(), atol=1e-5)
    assert np.abs(paired.jacobian[:, 8:, :7]).max() > 0  # arm joints move the hand's links

    cloud = client.distance(q, points, mode="cloud", model_id="iiwa-allegro")
    assert cloud.d.shape == (3, 9, 29)
    want = in_process.distance(qt.repeat_interleave(9, 0), pt.repeat(3, 1)).numpy().reshape(3, 9, 29)
    np.testing.assert_allclose(cloud.d, want, atol=1e-6)

    closest = client.distance(q, points, mode="cloud", model_id="iiwa-allegro", min_over_links=True,
                              jacobian=True)
    np.testing.assert_allclose(closest.d, want.min(axis=2), atol=1e-6)
    np.testing.assert_array_equal(closest.closest_link, want.argmin(axis=2))
    assert closest.jacobian.shape == (3, 9, 23)

    collision = client.check_collision(q, points, safety_margin=0.02, model_id="iiwa-allegro")
    np.testing.assert_allclose(collision.min_distance, want.min(axis=(1, 2)), atol=1e-6)
    np.testing.assert_array_equal(collision.collided, want.min(axis=(1, 2)) < 0.02)


def test_wrong_joint_counts_are_refused_naming_the_models_joints(client):
    arm_q = np.zeros((1, 7), np.float32)
    with pytest.raises(InvalidArgument) as raised:
        client.distance(arm_q, np.zeros((1, 3), np.float32), mode="paired", model_id="iiwa-allegro")
    assert "23" in raised.value.details and "joint_15.0" in raised.value.details
    with pytest.raises(InvalidArgument) as raised:
        client.distance(np.zeros((1, 23), np.float32), np.zeros((1, 3), np.float32), mode="paired",
                        model_id="arm")
    assert "7" in raised.value.details and "lbr_iiwa_joint_1" in raised.value.details


@pytest.mark.parametrize(("fault", "edit"), [
    ("missing chain checkpoint", lambda d, root: (root / "chains" / "allegro-thumb.safetensors").unlink()),
    ("chain of another robot",
     lambda d, root: d["chains"][4].update(checkpoint="chains/allegro-finger.safetensors")),
    ("joint names differ", lambda d, root: d["chains"][1].update(model_joints=["a", "b", "c", "d"])),
])
def test_a_broken_composite_is_refused_at_load_and_the_rest_served(model_dir, tmp_path, caplog, fault, edit):
    broken = tmp_path / "models"
    shutil.copytree(model_dir, broken)
    path = broken / "iiwa-allegro.composite.json"
    data = json.loads(path.read_text())
    edit(data, broken)
    path.write_text(json.dumps(data))
    with run_server(config(broken)) as server, DistanceClient(server.address) as client:
        assert {m.id for m in client.list_models().models} == {"arm"}
        with pytest.raises(NotFound):
            client.get_model("iiwa-allegro")
    refusal = [r.getMessage() for r in caplog.records if "refusing" in r.getMessage()]
    assert any("iiwa-allegro.composite.json" in m and "chain" in m for m in refusal), (fault, refusal)


def test_the_composite_bench_measures_in_process_and_through_grpc(model_dir, in_process, tmp_path):
    from rndf_training.bench import composite as bench

    rows = bench.measure_in_process(in_process, [256], repeats=1)
    assert set(rows[0]["us_per_sample"]) == set(bench.MODES)
    assert all(value > 0 for value in rows[0]["us_per_sample"].values())
    grpc = bench.measure_grpc(model_dir, in_process, "arm", cloud_points=64, repeats=1, threads=1)
    assert grpc["p50_ms"]["composite values + dd/dq"] > 0
    text = bench.markdown({"cpu": "test", "threads": 1, "load_average_start": [0.0],
                           "load_average_end": [0.0],
                           "composite": "iiwa-allegro", "composite_architecture": in_process.architecture,
                           "arm": "arm", "in_process": rows, "grpc": grpc})
    assert "| 256 |" in text and "composite closest link + dd/dq" in text
