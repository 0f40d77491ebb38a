"""The smooth minimum over links (DistanceRequest.smooth_min_temperature) through the real
server and client: against the per-link answers of the same server, inside and beyond the
model's trained box, with the gradient; and what it refuses."""

from __future__ import annotations

import numpy as np
import pytest

from rndf.domain import Domain
from rndf_client import DistanceClient, InvalidArgument
from rndf_client._gen.rndf.v1 import rndf_service_pb2
from rndf_server.app import run_server
from rndf_server.config import ServerConfig
from rndf_server.testing import make_checkpoint


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    directory = tmp_path_factory.mktemp("smooth-models")
    box = Domain((-0.6, -0.6, -0.3), (0.6, 0.6, 1.0))
    make_checkpoint(directory / "arm.safetensors", model_id="arm", weight_gain=1.5, domain=box)
    config = ServerConfig(address="127.0.0.1:0", model_dir=directory, torch_threads=1)
    with run_server(config) as server, DistanceClient(server.address, timeout=30) as sdk:
        yield sdk


@pytest.mark.parametrize("temperature", [0.005, 0.05])
def test_the_smooth_minimum_and_its_gradient_are_the_softmax_of_the_per_link_answers(client, temperature):
    rng = np.random.default_rng(0)
    q = rng.uniform(-2, 2, (12, 7)).astype(np.float32)
    points = np.concatenate([rng.uniform(-0.3, 0.5, (6, 3)), rng.uniform(-2, 2, (6, 3))]).astype(np.float32)
    full = client.distance(q, points, mode="paired", jacobian=True, point_gradient=True)
    smooth = client.distance(q, points, mode="paired", jacobian=True, point_gradient=True,
                             min_over_links=True, smooth_min_temperature=temperature)
    d = full.d.astype(np.float64)  # (B, L)
    scaled = -d / temperature
    weights = np.exp(scaled - scaled.max(axis=1, keepdims=True))
    weights /= weights.sum(axis=1, keepdims=True)
    want = -temperature * np.log(np.exp(scaled - scaled.max(axis=1, keepdims=True)).sum(axis=1)) \
        - temperature * scaled.max(axis=1)
    np.testing.assert_allclose(smooth.d, want, atol=2e-6, rtol=0)
    assert (smooth.d <= d.min(axis=1) + 1e-6).all()
    np.testing.assert_array_equal(smooth.closest_link, d.argmin(axis=1))
    np.testing.assert_allclose(smooth.jacobian, (weights[:, :, None] * full.jacobian).sum(axis=1),
                               atol=2e-4, rtol=1e-3)
    np.testing.assert_allclose(smooth.point_gradient, (weights[:, :, None] * full.point_gradient).sum(axis=1),
                               atol=2e-5, rtol=1e-4)
    values = client.distance(q, points, mode="paired", min_over_links=True,
                             smooth_min_temperature=temperature)
    np.testing.assert_allclose(values.d, smooth.d, atol=1e-6, rtol=0)


def test_a_bad_temperature_is_refused_naming_the_field(client):
    q, points = np.zeros((1, 7), np.float32), np.zeros((1, 3), np.float32)
    with pytest.raises(ValueError, match="smooth_min_temperature"):
        client.distance(q, points, mode="paired", min_over_links=True, smooth_min_temperature=-0.01)
    with pytest.raises(ValueError, match="pass min_over_links=True"):
        client.distance(q, points, mode="paired", smooth_min_temperature=0.01)
    # the server checks it too, whatever a client sends (a raw request, past the SDK's own checks)
    from rndf_client.wire import encode

    for bad, message in ((float("nan"), "must be finite and >= 0"), (0.01, "set min_over_links too")):
        request = rndf_service_pb2.DistanceRequest(
            q=encode(q), points=encode(points), point_mode=rndf_service_pb2.POINT_MODE_PAIRED,
            min_over_links=bad != 0.01, smooth_min_temperature=bad)
        with pytest.raises(InvalidArgument, match=f"smooth_min_temperature: {message}|{message}"):
            client._call("Distance", request, 10)
