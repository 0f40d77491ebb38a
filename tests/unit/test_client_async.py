"""The asyncio client against the in-process fake server: the sync client's behaviour, awaited."""

from __future__ import annotations

import asyncio

import grpc
import numpy as np
import pytest

from rndf_client import (
    AsyncDistanceClient,
    DeadlineExceeded,
    Internal,
    InvalidArgument,
    NotFound,
    ProtocolError,
    RetryPolicy,
    Unauthenticated,
    Unavailable,
)
from rndf_client.testing import FakeRndfServer, FakeRndfService

FAST_RETRY = RetryPolicy(max_attempts=3, initial_backoff_s=0.001, max_backoff_s=0.005)


@pytest.fixture(scope="module")
def server():
    with FakeRndfServer() as running:
        yield running


@pytest.fixture
def service(server) -> FakeRndfService:
    server.service.reset()
    return server.service


def run(coroutine):
    return asyncio.run(asyncio.wait_for(coroutine, timeout=20))


def inputs(b: int, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (b, 3)), rng.uniform(-0.5, 0.5, (n, 3)) + [0, 0, 0.5]


def test_round_trips_match_the_fake(server, service):
    q, points = inputs(3, 3)

    async def main():
        async with AsyncDistanceClient(server.address) as client:
            paired = await client.distance(q, points, mode="paired", jacobian=True, point_gradient=True)
            cloud = await client.distance(q, points, mode="cloud")
            single = await client.distance(q[0], points[0])
            collision = await client.check_collision(q, points, safety_margin=0.2, link_collided=True)
            model = await client.get_model()
            models = await client.list_models()
            return paired, cloud, single, collision, model, models

    paired, cloud, single, collision, model, models = run(main())
    d, jac, grad = service.robot.evaluate(np.float32(q), np.float32(points), "paired")
    np.testing.assert_allclose(paired.d, d, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(paired.jacobian, jac, rtol=1e-5, atol=1e-6)  # (B, L, m)
    np.testing.assert_allclose(paired.point_gradient, grad, rtol=1e-5, atol=1e-6)  # (B, L, 3)
    d_cloud = service.robot.evaluate(np.float32(q), np.float32(points), "cloud")[0]
    np.testing.assert_allclose(cloud.d, d_cloud, rtol=1e-5, atol=1e-6)  # (B, N, L)
    assert single.d.shape == (4,)
    np.testing.assert_array_equal(collision.link_collided, d_cloud.min(axis=1) < 0.2)
    assert model.id == models.default_model_id == "fake"


def test_errors_retries_and_deadlines(server, service):
    async def main():
        async with AsyncDistanceClient(server.address, retry=FAST_RETRY) as client:
            with pytest.raises(ValueError, match="points: expected shape"):
                await client.distance(np.zeros(3), np.zeros(4))
            assert service.count("Distance") == 0

            service.fail(grpc.StatusCode.UNAVAILABLE, times=2)
            await client.distance(np.zeros(3), np.zeros(3))
            assert service.count("Distance") == 3

            service.fail(grpc.StatusCode.UNAVAILABLE, "gone", times=3)
            with pytest.raises(Unavailable, match="gone"):
                await client.list_models()

            service.fail(grpc.StatusCode.INVALID_ARGUMENT, "q: bad")
            with pytest.raises(InvalidArgument, match="q: bad") as info:
                await client.distance(np.zeros(3), np.zeros(3))
            assert isinstance(info.value.__cause__, grpc.RpcError)
            assert service.count("Distance") == 4

            with pytest.raises(NotFound):
                await client.get_model("nope")

            service.delay_s = 0.5
            with pytest.raises(DeadlineExceeded):
                await client.distance(np.zeros(3), np.zeros(3), timeout=0.05)

    run(main())


def test_round_robin_and_token():
    async def main(first, second):
        async with AsyncDistanceClient([first.address, second.address], token="t") as client:
            end = asyncio.get_running_loop().time() + 5
            while not (first.service.count("Distance") and second.service.count("Distance")):
                assert asyncio.get_running_loop().time() < end, "round_robin never used both servers"
                await client.distance(np.zeros(3), np.zeros(3))  # until both connections are up
            before = first.service.count("Distance"), second.service.count("Distance")
            await asyncio.gather(*(client.distance(np.zeros(3), np.zeros(3)) for _ in range(4)))
        async with AsyncDistanceClient(first.address) as client:
            with pytest.raises(Unauthenticated):
                await client.list_models()
        return before

    with (
        FakeRndfServer(FakeRndfService(token="t")) as first,
        FakeRndfServer(FakeRndfService(token="t")) as second,
    ):
        before = run(main(first, second))
        assert first.service.count("Distance") - before[0] == 2
        assert second.service.count("Distance") - before[1] == 2
        assert first.service.calls[0].metadata["authorization"] == "Bearer t"


def test_stream_matches_out_of_order_answers(server, service):
    service.stream_window = 3
    batches = [inputs(2, 4, seed=s) for s in range(6)]

    async def main():
        async with AsyncDistanceClient(server.address) as client:
            async with client.stream() as stream:
                futures = [stream.distance(q, p, mode="cloud") for q, p in batches]  # all sent first
                results = await asyncio.gather(*futures)  # two full windows: answered, reversed
                collision = stream.check_collision(*batches[0])
                bad = stream.distance(np.zeros(3), np.zeros(3), model_id="nope")
            # Leaving the block half-closed the stream: the last, partial window was answered.
            assert (await collision).collided.shape == (2,)
            with pytest.raises(NotFound):
                await bad
            with pytest.raises(RuntimeError, match="closed"):
                stream.distance(np.zeros(3), np.zeros(3))
            return results

    for (q, p), result in zip(batches, run(main()), strict=True):
        d = service.robot.evaluate(np.float32(q), np.float32(p), "cloud")[0]
        np.testing.assert_allclose(result.d, d, rtol=1e-5, atol=1e-6)


def test_a_stream_cut_by_the_server_reopens_and_sends_the_unanswered_queries_again(server, service):
    service.stream_window = 2
    service.cut_stream(3)
    service.cut_stream(2)
    batches = [inputs(1, 2, seed=s) for s in range(9)]

    async def main():
        async with AsyncDistanceClient(server.address, retry=FAST_RETRY) as client:
            async with client.stream() as stream:
                futures = [stream.distance(q, p) for q, p in batches]
            return await asyncio.gather(*futures)

    for (q, p), result in zip(batches, run(main()), strict=True):
        d = service.robot.evaluate(np.float32(q), np.float32(p), "cloud")[0]
        np.testing.assert_allclose(result.d, d, rtol=1e-5, atol=1e-6)
    assert service.count("StreamDistance") == 3


def test_a_stream_ended_with_ok_before_answering_reopens(server, service):
    service.stream_window = 2
    service.cut_stream(3, grpc.StatusCode.OK)  # ends with OK, one answer held and more unsent
    batches = [inputs(1, 2, seed=s) for s in range(7)]

    async def main():
        async with AsyncDistanceClient(server.address, retry=FAST_RETRY) as client:
            async with client.stream() as stream:
                futures = [stream.distance(q, p) for q, p in batches]
            return await asyncio.gather(*futures)

    for (q, p), result in zip(batches, run(main()), strict=True):
        d = service.robot.evaluate(np.float32(q), np.float32(p), "cloud")[0]
        np.testing.assert_allclose(result.d, d, rtol=1e-5, atol=1e-6)
    assert service.count("StreamDistance") == 2


def test_a_stream_the_server_keeps_ending_with_ok_gives_up(server, service):
    for _ in range(FAST_RETRY.max_attempts):
        service.cut_stream(0, grpc.StatusCode.OK)

    async def main():
        async with AsyncDistanceClient(server.address, retry=FAST_RETRY) as client:
            async with client.stream() as stream:
                with pytest.raises(ProtocolError, match="the stream ended before answering this query"):
                    await stream.distance(np.zeros(3), np.zeros(3))

    run(main())
    assert service.count("StreamDistance") == FAST_RETRY.max_attempts


def test_failed_and_cancelled_streams_fail_their_queries(server, service):
    async def main():
        async with AsyncDistanceClient(server.address) as client:
            # UNAVAILABLE on every try the retry policy allows (3): the stream gives up
            service.fail(grpc.StatusCode.UNAVAILABLE, "draining", method="StreamDistance", times=3)
            async with client.stream() as stream:
                # grpc.aio loses the server's status if it arrives while a query is being written
                # (grpc/grpc#36066); the client then says so rather than report a bare INTERNAL.
                with pytest.raises((Unavailable, Internal), match=r"draining|grpc/grpc#36066"):
                    await stream.distance(np.zeros(3), np.zeros(3))

            service.stream_window = 100  # holds every answer until the client half-closes
            stream = client.stream()
            future = stream.distance(np.zeros(3), np.zeros(3))
            await stream.cancel()
            with pytest.raises(Exception, match="cancelled"):
                await future

    run(main())
