"""A real server on a loopback port, called through the generated stub: answers equal the
model evaluated in-process, every error has its status and names its field, and the
server keeps serving; streaming, health, reflection and metrics."""

from __future__ import annotations

import threading
import time
import urllib.request

import grpc
import numpy as np
import pytest
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

from rndf.checkpoint import load_checkpoint
from rndf.networks import distance_and_jacobian
from rndf.ports import free_port
from rndf_client._gen.rndf.v1 import model_pb2, tensor_pb2
from rndf_client._gen.rndf.v1 import rndf_service_pb2 as pb
from rndf_client._gen.rndf.v1 import rndf_service_pb2_grpc as pb_grpc
from rndf_client.wire import decode, encode
from rndf_server.app import run_server
from rndf_server.config import ServerConfig
from rndf_server.testing import JOINT_LIMIT, fake_robot, make_checkpoint

M, L = 7, 8
PAIRED, CLOUD = pb.POINT_MODE_PAIRED, pb.POINT_MODE_CLOUD
I32, BOOL = tensor_pb2.DATA_TYPE_INT32, tensor_pb2.DATA_TYPE_BOOL
MAX_REQUEST_SAMPLES = 20_000


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    directory = tmp_path_factory.mktemp("models")
    arm = make_checkpoint(
        directory / "arm.safetensors",
        model_id="arm",
        version="1.2.0",
        weight_gain=1.5,
        evaluation={
            "rmse_m": 0.0021,
            "mae_m": 0.0015,
            "max_abs_error_m": 0.03,
            "num_samples": 1000,
            "dataset": "abc123",
            "rmse_near_surface_m": 0.002,
        },
    )
    make_checkpoint(
        directory / "small.safetensors",
        model_id="small",
        robot=fake_robot(3, 2, name="small"),
        k=20,
        weight_gain=1.5,
    )
    return directory, load_checkpoint(arm).network


@pytest.fixture(scope="module")
def server(models):
    directory, _ = models
    config = ServerConfig(
        address="127.0.0.1:0",
        model_dir=directory,
        torch_threads=1,
        grpc_threads=48,
        max_batch_samples=4096,
        max_delay_us=5000,
        max_request_samples=MAX_REQUEST_SAMPLES,
        max_message_bytes=2**20,
        metrics_port=free_port(),
        drain_notice_s=0.0,
    )
    with run_server(config) as running:
        yield running


@pytest.fixture(scope="module")
def channel(server):
    with grpc.insecure_channel(server.address) as channel:
        yield channel


@pytest.fixture(scope="module")
def stub(channel):
    return pb_grpc.RndfServiceStub(channel)


@pytest.fixture(scope="module")
def network(models):
    return models[1]


def random_inputs(seed: int, n_configs: int, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.5, 2.5, (n_configs, M)).astype(np.float32)  # (B, m), inside the limits
    p = rng.uniform(-1, 1, (n_points, 3)).astype(np.float32)  # (N, 3)
    return q, p


def reference(network, q: np.ndarray, p: np.ndarray, cloud: bool, derivatives: bool = True):
    """d (*P, L), dd_dq (*P, L, m), dd_dp (*P, L, 3) evaluated in-process, P = (B,) or (B, N);
    the derivatives are None unless asked for."""
    qt, pt = torch.from_numpy(q), torch.from_numpy(p)
    lead = (len(q), len(p)) if cloud else (len(q),)
    if cloud:
        qt, pt = qt.repeat_interleave(len(p), 0), pt.repeat(len(q), 1)
    with torch.no_grad():
        r = distance_and_jacobian(network, qt, pt, wrt_q=derivatives, wrt_p=derivatives)
    return tuple(None if t is None else t.numpy().reshape(*lead, *t.shape[1:]) for t in r)


def assert_distance_close(got: np.ndarray, want: np.ndarray) -> None:
    """Within 1e-6 m. (float32 sums come out a few ulps apart when the server batches a
    request with others: about 2e-7 m for these networks, whose |d| stays under 1 m.)"""
    np.testing.assert_allclose(got, want, atol=1e-6, rtol=0)


def assert_jacobian_close(got: np.ndarray, want: np.ndarray) -> None:
    """Each (sample, link) row within 1e-5 of its norm (and of 1e-5 absolute near zero)."""
    assert got.shape == want.shape
    norm = np.linalg.norm(want, axis=-1, keepdims=True)
    assert (np.abs(got - want) <= 1e-5 * np.maximum(norm, 1.0)).all()


def distance_request(q, p, mode=CLOUD, **options) -> pb.DistanceRequest:
    return pb.DistanceRequest(q=encode(q), points=encode(p), point_mode=mode, **options)


def check_distance(network, response, q, p, cloud, *, jacobian, gradient, min_over_links):
    d, dd_dq, dd_dp = reference(network, q, p, cloud, derivatives=jacobian or gradient)
    assert response.model_id == "arm" and response.model_version == "1.2.0"
    if min_over_links:
        link = d.argmin(-1)

        def pick(a):
            return None if a is None else np.take_along_axis(a, link[..., None, None], axis=-2)[..., 0, :]

        d, dd_dq, dd_dp = d.min(-1), pick(dd_dq), pick(dd_dp)
        np.testing.assert_array_equal(decode(response.closest_link, expected_dtype=I32), link)
    else:
        assert not response.HasField("closest_link")
    assert_distance_close(decode(response.distance), d)
    assert response.HasField("jacobian") == jacobian
    assert response.HasField("point_gradient") == gradient
    if jacobian:
        assert_jacobian_close(decode(response.jacobian), dd_dq)
    if gradient:
        assert_jacobian_close(decode(response.point_gradient), dd_dp)


# --- models ------------------------------------------------------------------------------


def test_list_models_describes_every_model(server, stub):
    response = stub.ListModels(pb.ListModelsRequest(), timeout=10)
    assert [m.id for m in response.models] == ["arm", "small"]
    assert response.default_model_id == "arm"
    arm = response.models[0]
    assert arm.version == "1.2.0" and arm.architecture == "rndf"
    assert arm.compute_dtype == "float32" and arm.device == str(server.registry["arm"].device)
    assert arm.device in ("cpu", "cuda:0")
    assert arm.robot.name == "fake-arm"
    assert [j.name for j in arm.robot.joints] == [f"joint_{i + 1}" for i in range(M)]
    assert all(j.type == model_pb2.JOINT_TYPE_REVOLUTE for j in arm.robot.joints)
    assert all(
        j.lower == pytest.approx(-JOINT_LIMIT) and j.upper == pytest.approx(JOINT_LIMIT)
        for j in arm.robot.joints
    )
    assert list(arm.robot.link_names) == [f"link_{i}" for i in range(L)]
    assert arm.accuracy.rmse == pytest.approx(0.0021) and arm.accuracy.num_samples == 1000
    assert arm.accuracy.dataset == "abc123"
    assert dict(arm.accuracy.extra) == {"rmse_near_surface_m": pytest.approx(0.002)}
    assert not response.models[1].HasField("accuracy")


def test_get_model_defaults_and_not_found(stub):
    assert stub.GetModel(pb.GetModelRequest(), timeout=10).model.id == "arm"
    assert len(stub.GetModel(pb.GetModelRequest(model_id="small"), timeout=10).model.robot.joints) == 3
    with pytest.raises(grpc.RpcError) as info:
        stub.GetModel(pb.GetModelRequest(model_id="nope"), timeout=10)
    assert info.value.code() == grpc.StatusCode.NOT_FOUND
    assert "model_id" in info.value.details() and "nope" in info.value.details()


# --- answers -----------------------------------------------------------------------------

OPTIONS = [
    dict(jacobian=False, gradient=False, min_over_links=False),
    dict(jacobian=True, gradient=True, min_over_links=False),
    dict(jacobian=True, gradient=True, min_over_links=True),
    dict(jacobian=False, gradient=False, min_over_links=True),
]


@pytest.mark.parametrize("cloud", [False, True], ids=["paired", "cloud"])
@pytest.mark.parametrize("options", OPTIONS, ids=["values", "derivatives", "min+derivatives", "min"])
def test_distance_equals_the_model_in_process(stub, network, cloud, options):
    q, p = random_inputs(seed=3, n_configs=6, n_points=9 if cloud else 6)
    request = distance_request(
        q,
        p,
        CLOUD if cloud else PAIRED,
        return_jacobian=options["jacobian"],
        return_point_gradient=options["gradient"],
        min_over_links=options["min_over_links"],
    )
    response = stub.Distance(request, timeout=30)
    check_distance(network, response, q, p, cloud, **options)


def test_a_cloud_larger_than_one_pass_is_split_and_rejoined(stub, network):
    q, p = random_inputs(seed=4, n_configs=5, n_points=1700)  # 8500 samples, passes of 4096
    response = stub.Distance(distance_request(q, p, CLOUD), timeout=30)
    check_distance(network, response, q, p, True, jacobian=False, gradient=False, min_over_links=False)


def test_other_model_by_id(stub):
    q = np.zeros((2, 3), np.float32)
    p = np.zeros((2, 3), np.float32)
    response = stub.Distance(distance_request(q, p, PAIRED, model_id="small"), timeout=10)
    assert response.model_id == "small" and decode(response.distance).shape == (2, 2)


@pytest.mark.parametrize("margin", [0.0, 0.25])
def test_check_collision_matches_brute_force(stub, network, margin):
    q, p = random_inputs(seed=5, n_configs=7, n_points=40)
    response = stub.CheckCollision(
        pb.CheckCollisionRequest(
            q=encode(q), obstacle_points=encode(p), safety_margin=margin, return_link_collided=True
        ),
        timeout=30,
    )
    d = reference(network, q, p, cloud=True, derivatives=False)[0]  # (B, N, L)
    flat = d.reshape(len(q), -1).argmin(1)
    assert_distance_close(decode(response.min_distance), d.min(axis=(1, 2)))
    np.testing.assert_array_equal(decode(response.closest_point, expected_dtype=I32), flat // L)
    np.testing.assert_array_equal(decode(response.closest_link, expected_dtype=I32), flat % L)
    np.testing.assert_array_equal(decode(response.collided, expected_dtype=BOOL), d.min(axis=(1, 2)) < margin)
    np.testing.assert_array_equal(decode(response.link_collided, expected_dtype=BOOL), d.min(axis=1) < margin)


def test_check_collision_without_obstacles(stub):
    q, _ = random_inputs(seed=6, n_configs=3, n_points=0)
    response = stub.CheckCollision(
        pb.CheckCollisionRequest(q=encode(q), obstacle_points=encode(np.zeros((0, 3), np.float32))),
        timeout=10,
    )
    assert not decode(response.collided, expected_dtype=BOOL).any()
    assert np.isposinf(decode(response.min_distance)).all()
    assert (decode(response.closest_point, expected_dtype=I32) == -1).all()
    assert not response.HasField("link_collided")


def test_empty_batches_are_valid(stub):
    q, p = random_inputs(seed=7, n_configs=0, n_points=0)
    response = stub.Distance(distance_request(q, p, PAIRED, return_jacobian=True), timeout=10)
    assert decode(response.distance).shape == (0, L) and decode(response.jacobian).shape == (0, L, M)


def test_32_concurrent_clients_get_their_own_answers(server, stub, network):
    def samples_computed() -> float:
        return server.metrics.registry.get_sample_value("rndf_batch_size_count", {"model": "arm"}) or 0.0

    n_threads = 32
    cases = []
    for i in range(n_threads):
        cloud = i % 2 == 1
        q, p = random_inputs(seed=100 + i, n_configs=1 + i % 5, n_points=(2 + i % 7) if cloud else 1 + i % 5)
        cases.append((q, p, cloud, dict(jacobian=i % 3 == 0, gradient=i % 4 == 0, min_over_links=i % 5 == 0)))
    barrier = threading.Barrier(n_threads)
    responses: list = [None] * n_threads

    def client(i: int) -> None:
        q, p, cloud, options = cases[i]
        request = distance_request(
            q,
            p,
            CLOUD if cloud else PAIRED,
            return_jacobian=options["jacobian"],
            return_point_gradient=options["gradient"],
            min_over_links=options["min_over_links"],
        )
        barrier.wait(timeout=30)
        responses[i] = stub.Distance(request, timeout=60)

    passes_before = samples_computed()
    threads = [threading.Thread(target=client, args=(i,)) for i in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=90)
    for (q, p, cloud, options), response in zip(cases, responses, strict=True):
        assert response is not None
        check_distance(network, response, q, p, cloud, **options)
    # 32 requests of 3 kinds (values, dq, dq+dp...) in fewer passes: they were batched
    assert samples_computed() - passes_before < n_threads


# --- errors ------------------------------------------------------------------------------

Q, P = random_inputs(seed=8, n_configs=4, n_points=4)
BAD_Q = Q.copy()
BAD_Q[2, 5] = np.inf
BAD_P = P.copy()
BAD_P[1, 2] = np.nan
OUTSIDE = Q.copy()
OUTSIDE[1, 2] = JOINT_LIMIT + 0.1


def short_bytes(array: np.ndarray) -> tensor_pb2.Tensor:
    t = encode(array)
    t.data = t.data[:-12]
    return t


def untyped(array: np.ndarray, dtype: int) -> tensor_pb2.Tensor:
    t = encode(array)
    t.dtype = dtype
    return t


BIG_Q, BIG_P = random_inputs(seed=9, n_configs=30, n_points=700)  # 21,000 samples
OK_Q, OK_P = random_inputs(seed=9, n_configs=20, n_points=700)  # 14,000 samples

ERROR_CASES = {
    "q-wrong-columns": (
        "Distance",
        pb.DistanceRequest(q=encode(Q[:, :6]), points=encode(P), point_mode=PAIRED),
        "INVALID_ARGUMENT",
        "q: expected shape [B, 7], got [4, 6]",
    ),
    "q-wrong-rank": (
        "Distance",
        pb.DistanceRequest(q=encode(Q.ravel()), points=encode(P), point_mode=CLOUD),
        "INVALID_ARGUMENT",
        "q: expected shape [B, 7], got [28]",
    ),
    "q-missing": (
        "Distance",
        pb.DistanceRequest(points=encode(P), point_mode=CLOUD),
        "INVALID_ARGUMENT",
        "q: missing",
    ),
    "q-byte-length": (
        "Distance",
        pb.DistanceRequest(q=short_bytes(Q), points=encode(P), point_mode=CLOUD),
        "INVALID_ARGUMENT",
        "q: shape [4, 7] of DATA_TYPE_FLOAT32 needs 112 bytes, got 100",
    ),
    "q-int32": (
        "Distance",
        pb.DistanceRequest(q=encode(Q.astype(np.int32)), points=encode(P), point_mode=CLOUD),
        "INVALID_ARGUMENT",
        "q: expected dtype DATA_TYPE_FLOAT32, got DATA_TYPE_INT32",
    ),
    "q-unknown-dtype": (
        "Distance",
        pb.DistanceRequest(q=untyped(Q, 42), points=encode(P), point_mode=CLOUD),
        "INVALID_ARGUMENT",
        "q: unsupported dtype (unknown DataType 42)",
    ),
    "q-inf": (
        "Distance",
        pb.DistanceRequest(q=encode(BAD_Q), points=encode(P), point_mode=CLOUD),
        "INVALID_ARGUMENT",
        "q: element [2, 5] is inf",
    ),
    "points-nan": (
        "Distance",
        pb.DistanceRequest(q=encode(Q), points=encode(BAD_P), point_mode=PAIRED),
        "INVALID_ARGUMENT",
        "points: element [1, 2] is nan",
    ),
    "points-paired-rows": (
        "Distance",
        pb.DistanceRequest(q=encode(Q), points=encode(P[:3]), point_mode=PAIRED),
        "INVALID_ARGUMENT",
        "points: expected shape [B, 3] with B = 4",
    ),
    "points-columns": (
        "Distance",
        pb.DistanceRequest(q=encode(Q), points=encode(P[:, :2]), point_mode=CLOUD),
        "INVALID_ARGUMENT",
        "points: expected shape [N, 3], got [4, 2]",
    ),
    "mode-unspecified": (
        "Distance",
        pb.DistanceRequest(q=encode(Q), points=encode(P)),
        "INVALID_ARGUMENT",
        "point_mode: required",
    ),
    "mode-unknown": (
        "Distance",
        pb.DistanceRequest(q=encode(Q), points=encode(P), point_mode=7),
        "INVALID_ARGUMENT",
        "point_mode: unknown value 7",
    ),
    "strict-limits": (
        "Distance",
        pb.DistanceRequest(q=encode(OUTSIDE), points=encode(P), point_mode=CLOUD, strict_joint_limits=True),
        "INVALID_ARGUMENT",
        "q: element [1, 2] = 3 is outside the limits [-2.9, 2.9] of joint 'joint_3'",
    ),
    "unknown-model": (
        "Distance",
        pb.DistanceRequest(model_id="ghost", q=encode(Q), points=encode(P), point_mode=CLOUD),
        "NOT_FOUND",
        "model_id: unknown model 'ghost'",
    ),
    "too-many-samples": (
        "Distance",
        pb.DistanceRequest(q=encode(BIG_Q), points=encode(BIG_P), point_mode=CLOUD),
        "RESOURCE_EXHAUSTED",
        "B x N = 30 x 700 = 21000 samples, over the server's limit",
    ),
    "response-too-large": (
        "Distance",
        pb.DistanceRequest(q=encode(OK_Q), points=encode(OK_P), point_mode=CLOUD, return_jacobian=True),
        "RESOURCE_EXHAUSTED",
        "the response would be",
    ),
    "collision-margin": (
        "CheckCollision",
        pb.CheckCollisionRequest(q=encode(Q), obstacle_points=encode(P), safety_margin=-0.1),
        "INVALID_ARGUMENT",
        "safety_margin: must be finite and >= 0",
    ),
    "collision-obstacles": (
        "CheckCollision",
        pb.CheckCollisionRequest(q=encode(Q), obstacle_points=encode(P.T)),
        "INVALID_ARGUMENT",
        "obstacle_points: expected shape [N, 3], got [3, 4]",
    ),
    "collision-q": (
        "CheckCollision",
        pb.CheckCollisionRequest(q=encode(Q[:, :3]), obstacle_points=encode(P)),
        "INVALID_ARGUMENT",
        "q: expected shape [B, 7], got [4, 3]",
    ),
    "collision-unknown-model": (
        "CheckCollision",
        pb.CheckCollisionRequest(model_id="ghost", q=encode(Q), obstacle_points=encode(P)),
        "NOT_FOUND",
        "model_id: unknown model",
    ),
}


@pytest.mark.parametrize("case", ERROR_CASES.values(), ids=ERROR_CASES.keys())
def test_errors_have_their_status_and_name_the_field(stub, case):
    method, request, code, message = case
    with pytest.raises(grpc.RpcError) as info:
        getattr(stub, method)(request, timeout=10)
    assert info.value.code() == grpc.StatusCode[code]
    assert message in info.value.details()
    # and the server keeps serving
    assert decode(stub.Distance(distance_request(Q, P, PAIRED), timeout=10).distance).shape == (4, L)


def test_beyond_the_trained_range_is_refused_by_default(stub):
    # these fake models record no training margin: their trained range is their limits
    with pytest.raises(grpc.RpcError) as info:
        stub.Distance(distance_request(OUTSIDE, P, CLOUD), timeout=10)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "q: element [1, 2] = 3 is outside the trained range [-2.9, 2.9] of joint 'joint_3'" in (
        info.value.details()
    )
    inside = OUTSIDE.copy()
    inside[1, 2] = JOINT_LIMIT
    response = stub.Distance(distance_request(inside, P, CLOUD), timeout=10)
    assert decode(response.distance).shape == (4, 4, L) and not response.q_clamped


def test_tiny_deadline_is_deadline_exceeded(server, stub, monkeypatch):
    with pytest.raises(grpc.RpcError) as info:
        stub.Distance(distance_request(Q, P, CLOUD), timeout=1e-4)
    assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    # a deadline shorter than the compute: the server gives up on it too, between passes.
    # Each pass is slowed to 0.1 s so that this holds on a machine of any speed.
    passes = []
    batchers = list(server.servicer.models.batchers.values())
    for batcher in batchers:
        evaluate = batcher._evaluate

        def slow_evaluate(kind, q, p, evaluate=evaluate):
            passes.append(q.shape[0])
            time.sleep(0.1)
            return evaluate(kind, q, p)

        monkeypatch.setattr(batcher, "_evaluate", slow_evaluate)
    n_passes = -(-OK_Q.shape[0] * OK_P.shape[0] // server.config.max_batch_samples)  # 4
    with pytest.raises(grpc.RpcError) as info:
        stub.Distance(
            distance_request(OK_Q, OK_P, CLOUD, return_jacobian=True, min_over_links=True), timeout=0.15
        )
    assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    labels = {"method": "Distance", "code": "DEADLINE_EXCEEDED"}
    deadline = time.monotonic() + 5
    while not server.metrics.registry.get_sample_value("rndf_requests_total", labels):
        assert time.monotonic() < deadline, "the server did not count the call as DEADLINE_EXCEEDED"
        time.sleep(0.01)
    # the pass running when the call ended finishes; the batcher starts no further one
    while any(b._busy or b._queue for b in batchers):
        assert time.monotonic() < deadline, "the batcher did not go idle"
        time.sleep(0.01)
    assert 1 <= len(passes) < n_passes, f"{len(passes)} of {n_passes} passes ran"
    monkeypatch.undo()
    assert decode(stub.Distance(distance_request(Q, P, PAIRED), timeout=10).distance).shape == (4, L)


# --- streaming ---------------------------------------------------------------------------


def test_stream_answers_tagged_queries_and_reports_bad_ones_in_band(stub, network):
    q, p = random_inputs(seed=10, n_configs=3, n_points=5)
    queries = [
        pb.StreamDistanceRequest(request_id="paired", distance=distance_request(q, p[:3], PAIRED)),
        pb.StreamDistanceRequest(request_id="bad", distance=distance_request(q, BAD_P, CLOUD)),
        pb.StreamDistanceRequest(
            request_id="cloud", distance=distance_request(q, p, CLOUD, return_jacobian=True)
        ),
        pb.StreamDistanceRequest(request_id="empty"),
        pb.StreamDistanceRequest(
            request_id="collision",
            check_collision=pb.CheckCollisionRequest(
                q=encode(q), obstacle_points=encode(p), safety_margin=0.1
            ),
        ),
        pb.StreamDistanceRequest(
            request_id="ghost",
            check_collision=pb.CheckCollisionRequest(
                model_id="ghost", q=encode(q), obstacle_points=encode(p)
            ),
        ),
    ]
    responses = {r.request_id: r for r in stub.StreamDistance(iter(queries), timeout=30)}
    assert sorted(responses) == sorted(r.request_id for r in queries)  # one answer each
    bad = responses["bad"]
    assert bad.WhichOneof("result") == "error"
    assert bad.error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
    assert "distance.points: element [1, 2] is nan" in bad.error.message
    assert responses["empty"].error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
    assert "query" in responses["empty"].error.message
    assert responses["ghost"].error.code == grpc.StatusCode.NOT_FOUND.value[0]
    assert "check_collision.model_id" in responses["ghost"].error.message
    check_distance(
        network,
        responses["paired"].distance,
        q,
        p[:3],
        False,
        jacobian=False,
        gradient=False,
        min_over_links=False,
    )
    check_distance(
        network, responses["cloud"].distance, q, p, True, jacobian=True, gradient=False, min_over_links=False
    )
    d = reference(network, q, p, cloud=True, derivatives=False)[0]
    assert_distance_close(decode(responses["collision"].check_collision.min_distance), d.min(axis=(1, 2)))


def test_stream_answers_while_the_client_keeps_sending(stub):
    """Answers arrive before the client half-closes: the stream is a real loop."""
    q, p = random_inputs(seed=11, n_configs=2, n_points=2)
    answered = threading.Event()
    sent = []

    def queries():
        for i in range(3):
            sent.append(i)
            yield pb.StreamDistanceRequest(request_id=str(i), distance=distance_request(q, p, PAIRED))
            assert answered.wait(10)  # the next query waits for this one's answer
            answered.clear()

    ids = []
    for response in stub.StreamDistance(queries(), timeout=30):
        ids.append(response.request_id)
        assert response.WhichOneof("result") == "distance"
        answered.set()
    assert ids == ["0", "1", "2"] and sent == [0, 1, 2]


# --- health, reflection, metrics ------------------------------------------------------------


def test_health_is_serving(channel):
    health = health_pb2_grpc.HealthStub(channel)
    for service in ("", "rndf.v1.RndfService"):
        status = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=10).status
        assert status == health_pb2.HealthCheckResponse.SERVING
    with pytest.raises(grpc.RpcError) as info:
        health.Check(health_pb2.HealthCheckRequest(service="no.such.Service"), timeout=10)
    assert info.value.code() == grpc.StatusCode.NOT_FOUND


def test_reflection_lists_the_service(channel):
    database = ProtoReflectionDescriptorDatabase(channel)
    services = database.get_services()
    assert "rndf.v1.RndfService" in services and "grpc.health.v1.Health" in services
    file = database.FindFileContainingSymbol("rndf.v1.RndfService")
    assert file.package == "rndf.v1"
    assert "Distance" in [m.name for m in file.service[0].method]


def test_metrics_endpoint_shows_the_counters(server, stub):
    stub.Distance(distance_request(Q, P, PAIRED), timeout=10)
    with pytest.raises(grpc.RpcError):
        stub.Distance(pb.DistanceRequest(q=encode(Q), points=encode(P)), timeout=10)
    with urllib.request.urlopen(f"http://127.0.0.1:{server.metrics_port}/metrics", timeout=10) as reply:
        text = reply.read().decode()
    assert 'rndf_requests_total{code="OK",method="Distance"}' in text
    assert 'rndf_requests_total{code="INVALID_ARGUMENT",method="Distance"}' in text
    assert 'rndf_request_seconds_bucket{le="0.001",method="Distance"}' in text
    assert 'rndf_queue_seconds_count{model="arm"}' in text
    assert 'rndf_batch_size_bucket{le="4096.0",model="arm"}' in text
    assert 'rndf_samples_total{model="arm"}' in text
    assert 'rndf_model_info{model="arm",version="1.2.0"} 1.0' in text
    assert 'rndf_model_info{model="small",version="0.1.0"} 1.0' in text
