"""The real client SDK against the real server: the two halves of the contract agree."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
import torch

from rndf.checkpoint import load_checkpoint
from rndf_client import AsyncDistanceClient, DistanceClient, InvalidArgument, NotFound, Unauthenticated
from rndf_server.app import run_server
from rndf_server.config import ServerConfig
from rndf_server.testing import make_checkpoint


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    directory = tmp_path_factory.mktemp("sdk-models")
    path = make_checkpoint(directory / "arm.safetensors", model_id="arm", weight_gain=1.5)
    config = ServerConfig(address="127.0.0.1:0", model_dir=directory, torch_threads=1, auth_tokens=("t0k",))
    with run_server(config) as server:
        yield server, load_checkpoint(path).network


def test_sync_client_round_trip(served):
    server, network = served
    rng = np.random.default_rng(0)
    q = rng.uniform(-2, 2, (3, 7)).astype(np.float32)
    points = rng.uniform(-1, 1, (5, 3)).astype(np.float32)
    with DistanceClient(server.address, token="t0k", timeout=30) as client:
        model = client.get_model()
        assert model.id == "arm" and len(model.joint_names) == 7 and len(model.link_names) == 8
        assert model.trained_box is None  # its checkpoint records none
        result = client.distance(q, points, mode="cloud", jacobian=True)
        with torch.no_grad():
            want = network(torch.from_numpy(q).repeat_interleave(5, 0), torch.from_numpy(points).repeat(3, 1))
        np.testing.assert_allclose(result.d, want.numpy().reshape(3, 5, 8), atol=1e-6, rtol=0)
        assert result.jacobian.shape == (3, 5, 8, 7)
        collision = client.check_collision(q, points, safety_margin=0.05, link_collided=True)
        assert collision.collided.shape == (3,) and collision.link_collided.shape == (3, 8)
        with client.stream() as stream:
            futures = [stream.distance(q, points[:3], mode="paired", min_over_links=True) for _ in range(4)]
            bad = stream.distance(q[:, :6], points[:3], mode="paired")
            answers = [f.result(timeout=30) for f in futures]
            with pytest.raises(InvalidArgument, match=r"distance\.q"):
                bad.result(timeout=30)
        assert all(a.closest_link.shape == (3,) for a in answers)
        with pytest.raises(NotFound):
            client.get_model("ghost")
    with DistanceClient(server.address, timeout=10) as anonymous, pytest.raises(Unauthenticated):
        anonymous.list_models()


def test_async_client_round_trip(served):
    server, _ = served

    async def run():
        async with AsyncDistanceClient(server.address, token="t0k", timeout=30) as client:
            q = np.zeros((2, 7), np.float32)
            results = await asyncio.gather(
                *(client.distance(q, np.full((2, 3), 0.1 * i), mode="paired") for i in range(8))
            )
            return [r.d.shape for r in results]

    assert asyncio.run(run()) == [(2, 8)] * 8


def _in_process(network, q, points, cloud):
    """Eager reference: d (B[, N], L) and dd/dq (B[, N], L, m) in float32."""
    from rndf.networks import distance_and_jacobian

    qt, pt = torch.from_numpy(q), torch.from_numpy(points)
    if cloud:
        B, N = len(q), len(points)
        qt, pt = qt.repeat_interleave(N, 0), pt.repeat(B, 1)
    with torch.no_grad():
        d, dd_dq, _ = distance_and_jacobian(network, qt, pt, wrt_q=True)
    if cloud:
        return d.reshape(B, N, -1).numpy(), dd_dq.reshape(B, N, *dd_dq.shape[1:]).numpy()
    return d.numpy(), dd_dq.numpy()


@pytest.mark.parametrize("cloud", [False, True])
@pytest.mark.parametrize("jacobian", [False, True])
def test_client_answers_equal_the_model_in_process(served, cloud, jacobian):
    server, network = served
    rng = np.random.default_rng(3)
    q = rng.uniform(-2, 2, (6, 7)).astype(np.float32)
    points = rng.uniform(-1, 1, (9 if cloud else 6, 3)).astype(np.float32)
    want_d, want_j = _in_process(network, q, points, cloud)
    with DistanceClient(server.address, token="t0k", timeout=30) as client:
        result = client.distance(q, points, mode="cloud" if cloud else "paired", jacobian=jacobian)
    np.testing.assert_allclose(result.d, want_d, atol=1e-6, rtol=0)
    if jacobian:
        scale = np.linalg.norm(want_j, axis=-1, keepdims=True)
        assert np.all(np.abs(result.jacobian - want_j) <= 1e-5 * np.maximum(scale, 1e-3))
    else:
        assert result.jacobian is None


def test_32_concurrent_sdk_clients_get_their_own_answers(served):
    import threading

    server, network = served
    cases = []
    for i in range(32):
        rng = np.random.default_rng(200 + i)
        cloud = i % 2 == 1
        q = rng.uniform(-2, 2, (1 + i % 4, 7)).astype(np.float32)
        points = rng.uniform(-1, 1, ((2 + i % 5) if cloud else len(q), 3)).astype(np.float32)
        cases.append((q, points, cloud, i % 3 == 0))
    results: list = [None] * 32
    errors: list = []
    barrier = threading.Barrier(32)

    def run(i: int) -> None:
        q, points, cloud, jacobian = cases[i]
        try:
            with DistanceClient(server.address, token="t0k", timeout=60) as client:
                barrier.wait(timeout=30)
                results[i] = client.distance(q, points, mode="cloud" if cloud else "paired",
                                             jacobian=jacobian)
        except Exception as exc:  # collected and reported below
            errors.append((i, exc))

    threads = [threading.Thread(target=run, args=(i,)) for i in range(32)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors
    for (q, points, cloud, jacobian), result in zip(cases, results):
        want_d, want_j = _in_process(network, q, points, cloud)
        np.testing.assert_allclose(result.d, want_d, atol=1e-6, rtol=0)
        if jacobian:
            scale = np.linalg.norm(want_j, axis=-1, keepdims=True)
            assert np.all(np.abs(result.jacobian - want_j) <= 1e-5 * np.maximum(scale, 1e-3))


def test_streams_outlive_the_servers_connection_age(tmp_path):
    """The server closes every connection after max_connection_age (here 1 s, 0.5 s of
    grace): open streams reopen on a new connection and their queries all come back."""
    import time

    make_checkpoint(tmp_path / "arm.safetensors", model_id="arm")
    config = ServerConfig(
        address="127.0.0.1:0", model_dir=tmp_path, torch_threads=1, max_connection_age_s=1.0, grace_s=0.5
    )
    q, points = np.zeros((1, 7)), np.zeros((2, 3))

    def use_for(seconds, stream):
        futures, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            futures.append(stream.distance(q, points))
            time.sleep(0.02)
        return futures

    async def use_async(address):
        async with AsyncDistanceClient(address) as client, client.stream() as stream:
            futures, end = [], time.monotonic() + 3.0
            while time.monotonic() < end:
                futures.append(stream.distance(q, points))
                await asyncio.sleep(0.02)
            # bounded: a query lost across a reconnect fails the test instead of hanging it
            # (once in a CI run this waited for good: the health deadlock that rndf_server.health fixes)
            return await asyncio.wait_for(asyncio.gather(*futures), timeout=60)

    with run_server(config) as server:
        with DistanceClient(server.address) as client, client.stream() as stream:
            futures = use_for(3.0, stream)
            results = [f.result(timeout=10) for f in futures]
        async_results = asyncio.run(use_async(server.address))
    assert len(results) > 50 and all(r.d.shape == (1, 2, 8) for r in results)
    assert len(async_results) > 50 and all(r.d.shape == (1, 2, 8) for r in async_results)


def test_points_beyond_the_trained_box_get_its_bound(tmp_path):
    """A checkpoint with its trained box (rndf.domain): through the real server and client,
    points inside are the network's answer, points beyond get the bound from the network at
    their projection on the box, Jacobians included, and never a false collision."""
    from rndf.domain import Domain
    from rndf.networks import distance_and_jacobian

    box = Domain((-0.6, -0.6, -0.3), (0.6, 0.6, 1.0))
    path = make_checkpoint(tmp_path / "arm.safetensors", model_id="arm", weight_gain=1.5, domain=box)
    network = load_checkpoint(path).network
    rng = np.random.default_rng(3)
    q = rng.uniform(-2, 2, (6, 7)).astype(np.float32)
    points = np.concatenate([rng.uniform(-0.25, 0.5, (6, 3)), rng.uniform(-3, 3, (6, 3))]).astype(np.float32)
    q = np.concatenate([q, q])
    config = ServerConfig(address="127.0.0.1:0", model_dir=tmp_path, torch_threads=1)
    with run_server(config) as server, DistanceClient(server.address, timeout=30) as client:
        assert client.get_model().trained_box == (box.lower, box.upper)
        got = client.distance(q, points, mode="paired", jacobian=True)
        counted = server.metrics.registry.get_sample_value("rndf_beyond_box_samples_total", {"model": "arm"})
    assert counted == 6  # the Prometheus counter of samples answered by the bound
    qt, pt = torch.from_numpy(q), torch.from_numpy(points)
    c, outside = box.project(pt)
    assert outside[6:].all() and not outside[:6].any()
    with torch.no_grad():
        at_c = distance_and_jacobian(network, qt, c, wrt_q=True)
        d, dd_dq, _ = box.extend(pt, c, outside, at_c.d, at_c.dd_dq)
    np.testing.assert_allclose(got.d, d.numpy(), atol=1e-6, rtol=0)
    np.testing.assert_allclose(got.jacobian, dd_dq.numpy(), atol=1e-5, rtol=1e-4)
    beyond = got.d[6:] - (pt - c).norm(dim=1, keepdim=True)[6:].numpy()
    assert (beyond[at_c.d[6:].numpy() >= 0] >= -1e-6).all()
