"""rndf_grasp's service backend against the SDK's in-process fake server: each link's
closest point of each cloud and its dd/dq, and the error for a server without the model."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from rndf_client.testing import FakeRndfServer, FakeRndfService
from rndf_grasp import ModelMissing, ServiceBackend
from rndf_grasp.cli import main


def test_closest_points_and_their_jacobians_match_the_fake_robot():
    service = FakeRndfService(model_id="iiwa-allegro")
    rng = np.random.default_rng(0)
    clouds = [
        rng.uniform(-0.5, 0.5, (40, 3)),
        rng.uniform(-0.5, 0.5, (25, 3)) + [0, 0, 0.5],
        np.zeros((0, 3)),
    ]
    q = np.array([0.3, -0.2, 0.5])
    with FakeRndfServer(service) as server:
        backend = ServiceBackend(server.address)
        assert backend.link_names == service.robot.link_names
        results = backend.closest(q, clouds)
        assert backend.calls == 2  # every point's distance, then the closest points' Jacobians
    for cloud, result in zip(clouds[:2], results[:2]):
        d, dd_dq, _ = service.robot.evaluate(q[None], cloud, "cloud")  # (1, N, L), (1, N, L, m)
        want = d[0].min(axis=0)
        np.testing.assert_allclose(result.d, want, atol=1e-5)
        np.testing.assert_array_equal(result.index, d[0].argmin(axis=0))
        rows = dd_dq[0][result.index, np.arange(len(want))]  # (L, m): each link at its point
        np.testing.assert_allclose(result.jacobian, rows, atol=1e-5)
    assert np.all(np.isinf(results[2].d)) and not results[2].jacobian.any()


def test_a_server_without_the_arm_hand_model(tmp_path, capsys):
    with FakeRndfServer(FakeRndfService(model_id="iiwa-rndf-k64")) as server:
        with pytest.raises(
            ModelMissing, match=r"does not serve the model 'iiwa-allegro'.*iiwa-rndf-k64.*model directory"
        ):
            ServiceBackend(server.address)
        scene = tmp_path / "s.yaml"
        scene.write_text(
            yaml.safe_dump({"object": {"shape": "sphere", "radius": 0.04, "position": [0.6, 0, 0.04]}})
        )
        assert main(["plan", str(scene), "--address", server.address]) == 2
        err = capsys.readouterr().err
        assert "iiwa-allegro" in err and "Traceback" not in err


def test_batched_distances_and_point_jacobians_match_single_queries():
    service = FakeRndfService(model_id="iiwa-allegro")
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.5, 0.5, (30, 3))
    qs = np.array([[0.3, -0.2, 0.5], [0.0, 0.4, -0.3]])
    with FakeRndfServer(service) as server:
        backend = ServiceBackend(server.address)
        batch = backend.distances_batch(qs, points)  # (B, N, L)
        assert batch.shape == (2, 30, len(service.robot.link_names)) and backend.calls == 1
        for b, q in enumerate(qs):
            np.testing.assert_allclose(batch[b], backend.distances(q, points), atol=1e-6)
        links = np.arange(len(points)) % batch.shape[2]
        rows = backend.point_jacobians(qs[0], points, links)  # (N, m)
    _, dd_dq, _ = service.robot.evaluate(qs[:1], points, "cloud")  # (1, N, L, m)
    np.testing.assert_allclose(rows, dd_dq[0][np.arange(len(points)), links], atol=1e-5)
