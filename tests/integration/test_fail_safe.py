"""Fail safety, one test per defect found from outside: a non-finite value never becomes
"free", q and points far beyond the trained domain are refused, a corrupt model is never
served, idle streams cannot starve the server, a drain answers what it took in, cancelled
work stops, the model directory is rescanned safely, and bad input is answered briefly."""

from __future__ import annotations

import logging
import shutil
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc

from rndf.checkpoint import load_checkpoint, save_checkpoint
from rndf.domain import Domain
from rndf_client._gen.rndf.v1 import rndf_service_pb2 as pb
from rndf_client._gen.rndf.v1 import rndf_service_pb2_grpc as pb_grpc
from rndf_client._gen.rndf.v1 import tensor_pb2
from rndf_client.wire import decode, encode
from rndf_server import compute
from rndf_server.app import run_server
from rndf_server.config import ServerConfig
from rndf_server.testing import JOINT_LIMIT, make_checkpoint

M, L = 7, 8
PAIRED, CLOUD = pb.POINT_MODE_PAIRED, pb.POINT_MODE_CLOUD
BOX = Domain((-1.0, -1.0, -0.5), (1.0, 1.0, 1.5))


def config(model_dir: Path, **kwargs) -> ServerConfig:
    kwargs.setdefault("drain_notice_s", 0.0)
    kwargs.setdefault("model_poll_s", 0.0)
    return ServerConfig(address="127.0.0.1:0", model_dir=model_dir, torch_threads=1, **kwargs)


def q_request(q, points, mode=PAIRED, **kwargs) -> pb.DistanceRequest:
    return pb.DistanceRequest(
        q=encode(np.asarray(q, np.float32)), points=encode(np.asarray(points, np.float32)), point_mode=mode,
        **kwargs,
    )


def collision_request(q, obstacles, margin=0.02) -> pb.CheckCollisionRequest:
    return pb.CheckCollisionRequest(
        q=encode(np.asarray(q, np.float32)), obstacle_points=encode(np.asarray(obstacles, np.float32)),
        safety_margin=margin,
    )


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("fail-safe-models")
    make_checkpoint(directory / "arm.safetensors", model_id="arm", weight_gain=1.5, domain=BOX)
    return directory


@pytest.fixture(scope="module")
def server(model_dir):
    with run_server(config(model_dir, grpc_threads=16, max_batch_samples=4096)) as running:
        yield running


@pytest.fixture(scope="module")
def stub(server):
    with grpc.insecure_channel(server.address) as channel:
        yield pb_grpc.RndfServiceStub(channel)


def metric(server, name: str, **labels) -> float:
    return server.metrics.registry.get_sample_value(name, labels) or 0.0


# --- 1. non-finite outputs fail closed ---------------------------------------------------------


def test_non_finite_outputs_are_refused_never_answered_free(server, stub, monkeypatch):
    """A model that computes NaN for half the samples: CheckCollision answered free for the
    NaN configurations before; now the whole call is INTERNAL and counted."""
    evaluator = next(iter(server.host._hosted.values())).evaluator
    network_outputs = evaluator._network_outputs

    def half_nan(kind, q, p):
        out = network_outputs(kind, q, p)
        d = out.d.clone()
        d[::2] = float("nan")
        return compute.Outputs(d, out.dd_dq, out.dd_dp)

    monkeypatch.setattr(evaluator, "_network_outputs", half_nan)
    before = metric(server, "rndf_nonfinite_samples_total", model="arm")
    q = np.zeros((6, M), np.float32)
    for call in (
        lambda: stub.CheckCollision(collision_request(q, np.full((5, 3), 0.4)), timeout=10),
        lambda: stub.Distance(q_request(q, np.full((6, 3), 0.4)), timeout=10),
    ):
        with pytest.raises(grpc.RpcError) as info:
            call()
        assert info.value.code() == grpc.StatusCode.INTERNAL
        assert "non-finite" in info.value.details()
    assert metric(server, "rndf_nonfinite_samples_total", model="arm") > before


@pytest.mark.parametrize("coordinate", [1e7, 1e20, 3e38])
def test_points_beyond_a_million_metres_are_refused(stub, coordinate):
    for request, field in (
        (lambda p: stub.Distance(q_request(np.zeros((1, M)), p), timeout=10), "points"),
        (
            lambda p: stub.CheckCollision(collision_request(np.zeros((1, M)), p), timeout=10),
            "obstacle_points",
        ),
    ):
        with pytest.raises(grpc.RpcError) as info:
            request([[coordinate, 0.0, 0.0]])
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert info.value.details().startswith(f"{field}: element [0, 0]")


def test_far_points_within_the_bound_get_a_finite_lower_bound(stub):
    far = np.array([[1e5, 0.0, 0.0], [0.0, -9e5, 3e5]], np.float32)
    request = q_request(np.zeros((2, M)), far, return_jacobian=True, return_point_gradient=True)
    response = stub.Distance(request, timeout=10)
    d = decode(response.distance)
    assert np.isfinite(d).all() and (d > 0.9e5).all()
    assert np.isfinite(decode(response.jacobian)).all() and np.isfinite(decode(response.point_gradient)).all()
    hit = stub.CheckCollision(collision_request(np.zeros((1, M)), far), timeout=10)
    assert not decode(hit.collided, expected_dtype=tensor_pb2.DATA_TYPE_BOOL)[0]
    assert np.isfinite(decode(hit.min_distance)).all()


# --- 2. integrity and the probe at load -------------------------------------------------------


def test_a_flipped_byte_or_a_diverged_model_is_refused_and_the_rest_served(tmp_path, model_dir, caplog):
    shutil.copy(model_dir / "arm.safetensors", tmp_path / "arm.safetensors")
    data = bytearray((model_dir / "arm.safetensors").read_bytes())
    data[-9] ^= 0x01  # one bit of one weight
    (tmp_path / "flipped.safetensors").write_bytes(bytes(data))
    # a model whose file is intact but one of whose weights is -5.4e37 (distances ~1e34 m)
    diverged = load_checkpoint(model_dir / "arm.safetensors")
    with torch.no_grad():
        diverged.network.backbone.layers[1].weight.view(-1)[200] = -5.4e37
    save_checkpoint(
        type(diverged)(**{**diverged.__dict__, "model_id": "diverged", "path": None}),
        tmp_path / "diverged.safetensors",
    )
    with (
        caplog.at_level(logging.ERROR, logger="rndf_server.hosting"),
        run_server(config(tmp_path)) as running,
    ):
        assert sorted(running.registry) == ["arm"]
    messages = [r.getMessage() for r in caplog.records]
    refused = {m.split(":")[0] for m in messages if "refusing checkpoint" in m}
    assert refused == {f"refusing checkpoint {tmp_path / 'flipped.safetensors'}",
                       f"refusing checkpoint {tmp_path / 'diverged.safetensors'}"}
    messages = " ".join(r.getMessage() for r in caplog.records)
    assert "does not match its recorded sha256 digest" in messages and "implausible" in messages


# --- 3. joint angles beyond the trained range --------------------------------------------------


def test_degrees_sent_as_radians_are_refused_naming_the_joint(stub):
    with pytest.raises(grpc.RpcError) as info:
        stub.Distance(q_request(np.full((1, M), 90.0), [[0.5, 0, 0.5]]), timeout=10)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    details = info.value.details()
    assert "q: element [0, 0] = 90 is outside the trained range [-2.9, 2.9] of joint 'joint_1'" in details
    assert "7 values outside in all" in details
    with pytest.raises(grpc.RpcError) as info:
        stub.CheckCollision(collision_request(np.full((1, M), 90.0), [[0.5, 0, 0.5]]), timeout=10)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT


def test_the_clamp_policy_answers_at_the_clamped_q_and_says_so(model_dir):
    network = load_checkpoint(model_dir / "arm.safetensors").network
    q = np.zeros((2, M), np.float32)
    q[0, 3] = 90.0
    points = np.array([[0.3, 0.1, 0.5], [0.2, -0.2, 0.4]], np.float32)
    with run_server(config(model_dir, joint_domain="clamp")) as running:
        with grpc.insecure_channel(running.address) as channel:
            stub = pb_grpc.RndfServiceStub(channel)
            response = stub.Distance(q_request(q, points), timeout=10)
            inside = stub.Distance(q_request(np.zeros((2, M)), points), timeout=10)
            model = stub.GetModel(pb.GetModelRequest(), timeout=10).model
    assert response.q_clamped and not inside.q_clamped
    clamped = q.copy()
    clamped[0, 3] = JOINT_LIMIT
    with torch.no_grad():
        expected = network(torch.from_numpy(clamped), torch.from_numpy(points))
    np.testing.assert_allclose(decode(response.distance), expected.numpy(), atol=2e-5)
    assert model.robot.joints[3].trained_upper == pytest.approx(JOINT_LIMIT)


# --- 5. idle streams cannot starve unary calls and health -------------------------------------


def test_idle_streams_never_take_the_threads_of_unary_calls_and_health(server, stub):
    """grpc_threads 16: before, 16 idle streams blocked every other call; now the 9th stream
    is refused and unary calls and health keep answering."""
    channel = grpc.insecure_channel(server.address)
    release = threading.Event()

    def idle():
        release.wait(30)
        yield from ()

    calls = [pb_grpc.RndfServiceStub(channel).StreamDistance(idle(), timeout=30) for _ in range(16)]
    try:
        time.sleep(0.5)
        started = time.monotonic()
        health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=5)
        response = stub.Distance(q_request(np.zeros((1, M)), [[0.5, 0, 0.5]]), timeout=5)
        assert time.monotonic() - started < 2
        assert health.status == health_pb2.HealthCheckResponse.SERVING
        assert decode(response.distance).shape == (1, L)
        refused = []
        for call in calls:
            if call.done():
                try:
                    call.code()
                except grpc.RpcError:
                    pass
                refused.append(call)
        assert len(refused) == 16 - server.config.resolved_max_streams == 8
        assert all(c.code() == grpc.StatusCode.RESOURCE_EXHAUSTED for c in refused)
        assert "--max-streams 8" in refused[0].details()
    finally:
        release.set()
        for call in calls:
            call.cancel()
        channel.close()


# --- 6. a drain answers every query it took in ------------------------------------------------


def test_a_drain_answers_what_it_took_in_ends_streams_unavailable_and_ends_watches(model_dir):
    """65 queries in flight on a stream at the drain: each is answered, or (if it arrived
    after the drain began) not taken in, and the stream ends UNAVAILABLE so that the client
    sends those again elsewhere; never an OK end with queries unanswered. Check says
    NOT_SERVING during the notice; an open Watch does not hold the shutdown."""
    sent, answers, errors, statuses = [], [], [], []
    with run_server(config(model_dir, grace_s=8, drain_notice_s=0.5)) as running:
        channel = grpc.insecure_channel(running.address)
        stub = pb_grpc.RndfServiceStub(channel)
        health = health_pb2_grpc.HealthStub(channel)
        watch = health.Watch(health_pb2.HealthCheckRequest(), timeout=30)
        stop_sending = threading.Event()
        rng = np.random.default_rng(0)

        def queries():
            for i in range(65):
                if stop_sending.is_set():
                    return
                q = rng.uniform(-2, 2, (50, M))
                sent.append(str(i))
                yield pb.StreamDistanceRequest(
                    request_id=str(i), distance=q_request(q, rng.uniform(-1, 1, (200, 3)), CLOUD)
                )
                time.sleep(0.01)
            stop_sending.wait(30)

        responses = stub.StreamDistance(queries(), timeout=30)

        def consume():
            try:
                for response in responses:
                    answers.append(response)
            except grpc.RpcError as exc:
                errors.append(exc)

        consumer = threading.Thread(target=consume)
        consumer.start()
        while len(sent) < 20:
            time.sleep(0.005)

        def check_during_notice():
            time.sleep(0.2)
            statuses.append(health.Check(health_pb2.HealthCheckRequest(), timeout=5).status)

        checker = threading.Thread(target=check_during_notice)
        checker.start()
        stopping = time.monotonic()
    stop_seconds = time.monotonic() - stopping
    checker.join(10)
    consumer.join(10)
    stop_sending.set()
    watched = [r.status for r in watch]  # the Watch ended (OK) during the drain
    channel.close()
    assert statuses == [health_pb2.HealthCheckResponse.NOT_SERVING]
    assert watched[-1] == health_pb2.HealthCheckResponse.NOT_SERVING
    assert stop_seconds < 5, "an open Watch or stream held the shutdown for its grace period"
    assert len(errors) == 1 and errors[0].code() == grpc.StatusCode.UNAVAILABLE
    assert all(a.WhichOneof("result") == "distance" for a in answers)
    answered = [a.request_id for a in answers]
    assert len(answered) == len(set(answered)) and set(answered) <= set(sent)
    # every query not answered was sent after the drain began; none was dropped before it
    assert answered == sent[: len(answered)]


# --- 7. cancelled work stops between passes ----------------------------------------------------


def test_a_cancelled_call_stops_computing_between_passes(server, stub, monkeypatch):
    batcher = server.servicer.models.batchers["arm"]
    evaluate, passes = batcher._evaluate, []

    def slow_evaluate(kind, q, p):
        passes.append(q.shape[0])
        time.sleep(0.05)
        return evaluate(kind, q, p)

    monkeypatch.setattr(batcher, "_evaluate", slow_evaluate)
    q = np.zeros((40, M), np.float32)
    points = np.random.default_rng(0).uniform(-1, 1, (1000, 3)).astype(np.float32)
    n_passes = 40 * 1000 // server.config.max_batch_samples + 1  # 10
    future = stub.Distance.future(q_request(q, points, CLOUD), timeout=30)
    time.sleep(0.12)
    future.cancel()
    deadline = time.monotonic() + 5
    while (batcher._busy or batcher._queue) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(passes) <= 5 < n_passes, f"{len(passes)} of {n_passes} passes ran after the cancel"


# --- 9. the model directory -------------------------------------------------------------------


def _wait_for(predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.05)


def test_the_model_directory_is_rescanned_and_swapped_atomically(tmp_path, model_dir, caplog):
    shutil.copy(model_dir / "arm.safetensors", tmp_path / "arm.safetensors")
    shutil.copy(model_dir / "arm.safetensors", tmp_path / "arm.bak.safetensors")  # a stray copy
    with caplog.at_level(logging.INFO, logger="rndf_server.hosting"), \
            run_server(config(tmp_path, model_poll_s=0.1)) as running:
        assert sorted(running.registry) == ["arm"]
        assert any("serving " + str(tmp_path / "arm.safetensors") in r.getMessage() for r in caplog.records)
        with grpc.insecure_channel(running.address) as channel:
            stub = pb_grpc.RndfServiceStub(channel)

            def version(model_id="arm"):
                return stub.GetModel(pb.GetModelRequest(model_id=model_id), timeout=5).model.version

            # a new model dropped in is served without a restart
            make_checkpoint(tmp_path / "other.safetensors", model_id="other", version="1.0.0")
            _wait_for(lambda: "other" in running.registry)
            assert version("other") == "1.0.0" and version() == "0.1.0"
            # a new version replaces the old one atomically
            make_checkpoint(tmp_path / "staging.tmp", model_id="other", version="2.0.0", seed=3)
            (tmp_path / "staging.tmp").replace(tmp_path / "other.safetensors")
            _wait_for(lambda: version("other") == "2.0.0")
            # a broken replacement: the old version keeps serving
            (tmp_path / "other.safetensors").write_bytes(b"half a file")
            time.sleep(0.5)
            assert version("other") == "2.0.0"
            assert any("keeping the version loaded before" in r.getMessage() for r in caplog.records)
            # removing a file unloads its model
            (tmp_path / "other.safetensors").unlink()
            _wait_for(lambda: "other" not in running.registry)
            with pytest.raises(grpc.RpcError) as info:
                version("other")
            assert info.value.code() == grpc.StatusCode.NOT_FOUND
            # removing the last model turns health NOT_SERVING
            (tmp_path / "arm.safetensors").unlink()
            (tmp_path / "arm.bak.safetensors").unlink()
            _wait_for(lambda: not running.registry)
            health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=5)
            assert health.status == health_pb2.HealthCheckResponse.NOT_SERVING


def test_duplicates_without_a_canonical_name_are_refused_and_the_rest_served(tmp_path, model_dir):
    shutil.copy(model_dir / "arm.safetensors", tmp_path / "a.safetensors")
    shutil.copy(model_dir / "arm.safetensors", tmp_path / "b.safetensors")
    make_checkpoint(tmp_path / "other.safetensors", model_id="other")
    with run_server(config(tmp_path)) as running:
        assert sorted(running.registry) == ["other"]


# --- 10. smaller ones -------------------------------------------------------------------------


def test_a_huge_model_id_is_not_echoed_whole(stub):
    with pytest.raises(grpc.RpcError) as info:
        stub.GetModel(pb.GetModelRequest(model_id="x" * 65536), timeout=10)
    assert info.value.code() == grpc.StatusCode.NOT_FOUND
    assert len(info.value.details()) < 400 and "65536 characters" in info.value.details()


def test_malformed_requests_are_invalid_argument_and_logged_once_per_interval(server, caplog):
    with grpc.insecure_channel(server.address) as channel, caplog.at_level(logging.DEBUG):
        raw = channel.unary_unary(
            "/rndf.v1.RndfService/Distance", request_serializer=lambda b: b, response_deserializer=lambda b: b
        )
        for _ in range(20):
            with pytest.raises(grpc.RpcError) as info:
                raw(b"\xff\xff\xff\x01garbage", timeout=5)
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert "not a valid rndf.v1.DistanceRequest" in info.value.details()
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING or r.exc_info]


def test_reflection_can_be_turned_off_and_metrics_bind_to_loopback(model_dir):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    assert ServerConfig().metrics_host == "127.0.0.1"
    with run_server(config(model_dir, reflection=False)) as running:
        with grpc.insecure_channel(running.address) as channel:
            stub = reflection_pb2_grpc.ServerReflectionStub(channel)
            with pytest.raises(grpc.RpcError) as info:
                list(stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]),
                                               timeout=5))
    assert info.value.code() == grpc.StatusCode.UNIMPLEMENTED


def test_tokens_over_plaintext_are_warned_about(model_dir, caplog):
    with caplog.at_level(logging.WARNING), run_server(config(model_dir, auth_tokens=("s3cret",))):
        pass
    assert any("over plaintext" in r.getMessage() for r in caplog.records)
