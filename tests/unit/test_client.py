"""The sync client against the in-process fake server: round trips, checks, errors, retries, streams."""

from __future__ import annotations

import json
import pickle
import random
import shutil
import subprocess
import sys
import textwrap
import time

import grpc
import numpy as np
import pytest

import rndf_client
from rndf.ports import free_port
from rndf_client import (
    DeadlineExceeded,
    DistanceClient,
    InvalidArgument,
    Keepalive,
    NotFound,
    ProtocolError,
    RetryPolicy,
    RndfError,
    TlsConfig,
    Unauthenticated,
    Unavailable,
)
from rndf_client._errors import error_from_code
from rndf_client._gen.rndf.v1 import rndf_service_pb2
from rndf_client._messages import build_collision, build_distance
from rndf_client._options import channel_options, parse_addresses, service_config
from rndf_client._requests import CollisionOptions, DistanceOptions
from rndf_client._targets import ChannelTarget, channel_target, split_host_port
from rndf_client.testing import FakeRndfServer, FakeRndfService
from rndf_client.wire import encode

FAST_RETRY = RetryPolicy(max_attempts=3, initial_backoff_s=0.001, max_backoff_s=0.005)
NO_RETRY = RetryPolicy(max_attempts=1)


@pytest.fixture(scope="module")
def server():
    with FakeRndfServer() as running:
        yield running


@pytest.fixture
def service(server) -> FakeRndfService:
    server.service.reset()
    return server.service


@pytest.fixture
def client(server, service):
    with DistanceClient(server.address, retry=FAST_RETRY) as c:
        yield c


def reference(service: FakeRndfService, q, points, mode):
    """The fake's float64 answer at the float32-rounded inputs the wire carries."""
    return service.robot.evaluate(np.float32(q), np.float32(points), mode)


def random_inputs(b: int, n: int, seed: int = 0, m: int = 3):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (b, m)), rng.uniform(-0.5, 0.5, (n, 3)) + [0, 0, 0.5]


# --- public API and packaging -----------------------------------------------------------------


def test_public_api_is_pinned():
    assert sorted(rndf_client.__all__) == [
        "Aborted",
        "Accuracy",
        "AlreadyExists",
        "AsyncDistanceClient",
        "AsyncDistanceStream",
        "Cancelled",
        "CollisionResult",
        "DataLoss",
        "DeadlineExceeded",
        "DistanceClient",
        "DistanceResult",
        "DistanceStream",
        "FailedPrecondition",
        "Internal",
        "InvalidArgument",
        "JointInfo",
        "Keepalive",
        "ModelInfo",
        "ModelList",
        "NotFound",
        "OutOfRange",
        "PermissionDenied",
        "PointMode",
        "ProtocolError",
        "ResourceExhausted",
        "RetryPolicy",
        "RndfError",
        "TlsConfig",
        "Unauthenticated",
        "Unavailable",
        "Unimplemented",
        "Unknown",
    ]
    for name in rndf_client.__all__:
        assert getattr(rndf_client, name) is not None


def test_client_imports_without_torch_or_server_packages():
    # A finder that refuses the forbidden packages, so the test holds where they are installed.
    code = textwrap.dedent(
        """
        import sys

        BLOCKED = ("torch", "rndf", "rndf_server", "rndf_training")

        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(f"{name} must not be imported by the client")
                return None

        sys.meta_path.insert(0, Block())
        import rndf_client, rndf_client.query_cli, rndf_client.loadtest_cli, rndf_client.testing
        assert rndf_client.DistanceClient and rndf_client.AsyncDistanceClient
        leaked = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
        assert not leaked, leaked
        print("ok")
        """
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


# --- round trips ------------------------------------------------------------------------------


def test_paired_round_trip_matches_the_fake(client, service):
    q, points = random_inputs(5, 5)
    result = client.distance(q, points, mode="paired", jacobian=True, point_gradient=True)
    d, jac, grad = reference(service, q, points, "paired")
    assert result.mode == "paired" and result.model_id == "fake" and result.model_version == "0.0.1"
    assert result.d.shape == (5, 4) and result.d.dtype == np.float32
    assert result.jacobian.shape == (5, 4, 3)  # (B, L, m)
    assert result.point_gradient.shape == (5, 4, 3)  # (B, L, 3)
    np.testing.assert_allclose(result.d, d, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(result.jacobian, jac, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(result.point_gradient, grad, rtol=1e-5, atol=1e-6)
    assert result.closest_link is None


def test_cloud_round_trip_matches_the_fake(client, service):
    q, points = random_inputs(2, 6, seed=1)
    result = client.distance(q, points, mode="cloud", jacobian=True)
    d, jac, _ = reference(service, q, points, "cloud")
    assert result.mode == "cloud"
    assert result.d.shape == (2, 6, 4)  # (B, N, L)
    assert result.jacobian.shape == (2, 6, 4, 3)  # (B, N, L, m)
    assert result.point_gradient is None
    np.testing.assert_allclose(result.d, d, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(result.jacobian, jac, rtol=1e-5, atol=1e-6)


def test_min_over_links_gives_the_closest_link(client, service):
    q, points = random_inputs(3, 4, seed=2)
    result = client.distance(q, points, mode="cloud", min_over_links=True, jacobian=True, point_gradient=True)
    d, jac, _ = reference(service, q, points, "cloud")
    closest = d.argmin(axis=-1)
    assert result.d.shape == (3, 4) and result.closest_link.shape == (3, 4)
    assert result.jacobian.shape == (3, 4, 3) and result.point_gradient.shape == (3, 4, 3)
    np.testing.assert_array_equal(result.closest_link, closest)
    np.testing.assert_allclose(result.d, d.min(axis=-1), rtol=1e-5, atol=1e-6)
    picked = np.take_along_axis(jac, closest[..., None, None], axis=-2)[..., 0, :]
    np.testing.assert_allclose(result.jacobian, picked, rtol=1e-5, atol=1e-6)


def test_the_smooth_minimum_is_the_softmax_weighted_answer(client, service):
    q, points = random_inputs(3, 4, seed=5)
    t = 0.05
    result = client.distance(q, points, mode="cloud", min_over_links=True, smooth_min_temperature=t,
                             jacobian=True)
    d, jac, _ = reference(service, q, points, "cloud")
    weights = np.exp(-(d - d.min(axis=-1, keepdims=True)) / t)
    weights /= weights.sum(axis=-1, keepdims=True)
    smooth = d.min(axis=-1) - t * np.log(np.exp(-(d - d.min(axis=-1, keepdims=True)) / t).sum(axis=-1))
    np.testing.assert_allclose(result.d, smooth, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(result.closest_link, d.argmin(axis=-1))
    np.testing.assert_allclose(result.jacobian, (weights[..., None] * jac).sum(axis=-2), rtol=1e-5, atol=1e-6)


def test_mode_is_inferred_only_where_the_shapes_allow_one_reading(client, service):
    q, points = random_inputs(3, 3)
    assert client.distance(q, points, mode="paired").d.shape == (3, 4)
    assert client.distance(q, points, mode="cloud").d.shape == (3, 3, 4)
    assert client.distance(q[:1], points[:1]).mode == "paired"  # 1 x 1: the same distances either way
    assert client.distance(q[:1], points).d.shape == (1, 3, 4)  # one configuration: cloud
    assert client.distance(q, points[:1]).d.shape == (3, 1, 4)  # one point: cloud
    # several of each, equal counts or not: refused before anything is sent
    for some_points in (points, points[:2], np.vstack([points, points])):
        with pytest.raises(ValueError, match=r"pass mode='paired' \(point b at configuration b.*'cloud'"):
            client.distance(q, some_points)
    with pytest.raises(ValueError, match=r"q of shape \(2, 3\) and points of shape \(3, 3\)"):
        client.distance(q[:2], points)
    assert service.count("Distance") == 5  # the five answered calls above


def test_single_configuration_and_single_point_drop_their_axes(client, service):
    q, points = random_inputs(2, 5)
    one = client.distance(q[0], points[0], jacobian=True)  # (m,), (3,): paired, no leading axes
    assert one.d.shape == (4,) and one.jacobian.shape == (4, 3)
    np.testing.assert_allclose(one.d, reference(service, q[:1], points[:1], "paired")[0][0], rtol=1e-5)
    assert client.distance(q[0], points).d.shape == (5, 4)  # one q, a cloud: (N, L)
    assert client.distance(q, points[0]).d.shape == (2, 4)  # a point at every q: (B, L)


def test_any_real_dtype_is_sent_as_little_endian_float32(client, service):
    q, points = random_inputs(2, 2)
    expected = client.distance(q.astype(np.float32), points, mode="paired").d
    np.testing.assert_array_equal(
        client.distance(q.astype(">f8"), points.astype(">f4"), mode="paired").d, expected
    )
    np.testing.assert_array_equal(
        client.distance([[0, 0, 0]], [[1, 0, 0]]).d, client.distance(np.zeros((1, 3)), [[1.0, 0, 0]]).d
    )


def test_results_are_read_only_views(client):
    result = client.distance(np.zeros(3), [0.5, 0, 0.5])
    with pytest.raises(ValueError, match="read-only"):
        result.d[0] = 1.0


@pytest.mark.parametrize(
    ("q", "points", "kwargs", "error", "match"),
    [
        (np.zeros((2, 3, 1)), np.zeros((2, 3)), {}, ValueError, r"q: expected shape \(m,\) or \(B, m\)"),
        (np.zeros((2, 0)), np.zeros((2, 3)), {}, ValueError, "q: needs one column per joint"),
        (
            [[0, np.nan, 0]],
            np.zeros((1, 3)),
            {},
            ValueError,
            r"q: every value must be finite.*q\[0, 1\] is nan",
        ),
        (np.zeros(3), [[0, 0, np.inf]], {}, ValueError, "points: every value must be finite"),
        (np.full(3, 1e39), np.zeros(3), {}, ValueError, "q: .*float32 range"),
        (np.zeros((2, 3)), np.zeros((2, 2)), {}, ValueError, r"points: expected shape \(3,\) or \(N, 3\)"),
        (np.zeros((2, 3)), np.zeros((3, 3)), {"mode": "paired"}, ValueError, "points: paired mode needs"),
        (
            np.zeros((2, 3)),
            np.zeros((2, 3)),
            {"mode": "grid"},
            ValueError,
            "mode: expected 'paired' or 'cloud'",
        ),
        (np.zeros((2, 3), dtype=bool), np.zeros((2, 3)), {}, TypeError, "q: expected real numbers"),
        (np.zeros(3), np.array([["a", "b", "c"]]), {}, TypeError, "points: expected real numbers"),
        ([[0, 0], [0]], np.zeros(3), {}, ValueError, "q: not a rectangular array"),
    ],
)
def test_bad_arguments_fail_locally_naming_the_argument(client, service, q, points, kwargs, error, match):
    with pytest.raises(error, match=match):
        client.distance(q, points, **kwargs)
    assert service.count("Distance") == 0  # nothing was sent


def test_bad_collision_arguments_fail_locally(client, service):
    with pytest.raises(ValueError, match="safety_margin: expected a finite distance >= 0"):
        client.check_collision(np.zeros(3), np.zeros((1, 3)), safety_margin=-0.1)
    with pytest.raises(ValueError, match="obstacle_points: expected shape"):
        client.check_collision(np.zeros(3), np.zeros((4, 2)))
    assert service.count("CheckCollision") == 0


def test_wrong_joint_count_is_the_servers_invalid_argument(client):
    with pytest.raises(InvalidArgument, match=r"q: expected shape \[B, 3\], got \[1, 7\]") as info:
        client.distance(np.zeros(7), np.zeros(3))
    assert info.value.code == grpc.StatusCode.INVALID_ARGUMENT


def test_strict_joint_limits_are_passed_on(client):
    # outside the fake's +-2.5 but inside its trained range (+-2.625): answered unless strict
    client.distance(np.full(3, 2.6), np.zeros(3))
    with pytest.raises(InvalidArgument, match=r"outside the limits .*strict_joint_limits"):
        client.distance(np.full(3, 2.6), np.zeros(3), strict_joint_limits=True)
    with pytest.raises(InvalidArgument, match=r"q: element \[0, 0\] = 3 is outside the trained range"):
        client.distance(np.full(3, 3.0), np.zeros(3))  # beyond it: refused, as by the real server


def test_check_collision_round_trip(client, service):
    q, obstacles = random_inputs(3, 5, seed=3)
    result = client.check_collision(q, obstacles, safety_margin=0.3, link_collided=True)
    d = reference(service, q, obstacles, "cloud")[0]  # (B, N, L)
    assert result.collided.shape == result.min_distance.shape == result.closest_link.shape == (3,)
    np.testing.assert_allclose(result.min_distance, d.min(axis=(1, 2)), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(result.collided, d.min(axis=(1, 2)) < 0.3)
    np.testing.assert_array_equal(result.link_collided, d.min(axis=1) < 0.3)  # (B, L)
    b = 0
    assert d[b, result.closest_point[b], result.closest_link[b]] == pytest.approx(d[b].min(), rel=1e-6)


def test_check_collision_without_obstacles_and_for_one_configuration(client):
    empty = client.check_collision(np.zeros((2, 3)), np.zeros((0, 3)))
    assert not empty.collided.any() and np.isinf(empty.min_distance).all()
    assert (empty.closest_link == -1).all() and (empty.closest_point == -1).all()
    assert empty.link_collided is None
    one = client.check_collision(np.zeros(3), [0.0, 0.0, 0.1], link_collided=True)
    assert one.collided.shape == () and bool(one.collided)
    assert one.link_collided.shape == (4,)


def test_list_and_get_model(client):
    models = client.list_models()
    assert models.default_model_id == "fake" and len(models) == 1
    model = client.get_model()
    assert model == next(iter(models))
    assert model.joint_names == ("joint_0", "joint_1", "joint_2")
    assert model.link_names == ("link_0", "link_1", "link_2", "link_3")
    assert model.joints[0].type == "revolute"
    np.testing.assert_array_equal(model.joint_limits, [[-2.5, 2.5]] * 3)  # (m, 2)
    assert model.accuracy is not None and model.accuracy.dataset == "exact"
    with pytest.raises(NotFound, match="no model 'nope'") as info:
        client.get_model("nope")
    assert info.value.details.startswith("model_id:")


def test_client_default_model_id_is_used(server, service):
    with DistanceClient(server.address, model_id="other") as c, pytest.raises(NotFound):
        c.distance(np.zeros(3), np.zeros(3))


# --- errors -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "code", [c for c in grpc.StatusCode if c != grpc.StatusCode.OK], ids=lambda c: c.name
)
def test_every_status_code_maps_to_its_exception(server, service, code):
    service.fail(code, f"details of {code.name}", method="Distance")
    with DistanceClient(server.address, retry=NO_RETRY) as c, pytest.raises(RndfError) as info:
        c.distance(np.zeros(3), np.zeros(3))
    error = info.value
    assert error.code == code
    assert error.details == f"details of {code.name}"
    assert str(error) == f"{code.name}: details of {code.name}"
    expected = "".join(part.capitalize() for part in code.name.split("_"))
    assert type(error).__name__ == expected
    assert getattr(rndf_client, type(error).__name__) is type(error)
    assert isinstance(error.__cause__, grpc.RpcError)  # raised from the gRPC error


def test_error_from_code_numbers_and_pickling():
    error = error_from_code(8, "queue full")
    assert isinstance(error, rndf_client.ResourceExhausted) and error.details == "queue full"
    assert isinstance(error_from_code(99, "?"), rndf_client.Unknown)
    copy = pickle.loads(pickle.dumps(error))
    assert type(copy) is type(error) and copy.code == error.code and copy.details == "queue full"


def test_malformed_response_is_a_protocol_error():
    query = build_distance(np.zeros((2, 3)), np.zeros((2, 3)), DistanceOptions(mode="paired"))
    bad = rndf_service_pb2.DistanceResponse(distance=encode(np.zeros((3, 4), np.float32)))
    with pytest.raises(ProtocolError, match=r"distance: expected shape \[2, L\], got \[3, 4\]"):
        query.parse(bad)
    assert query.request.point_mode == rndf_service_pb2.POINT_MODE_PAIRED


def test_a_stream_query_is_sent_and_parsed_as_its_own_type():
    distance = build_distance(np.zeros(3), np.zeros(3), DistanceOptions(jacobian=True, model_id="m"))
    collision = build_collision(np.zeros(3), np.zeros((2, 3)), CollisionOptions(safety_margin=0.1))
    assert distance.stream_request("7").WhichOneof("query") == "distance"
    assert distance.stream_request("7").distance.return_jacobian and distance.request.model_id == "m"
    assert collision.stream_request("8").check_collision.safety_margin == pytest.approx(0.1)
    answer = rndf_service_pb2.StreamDistanceResponse(
        request_id="7", check_collision=rndf_service_pb2.CheckCollisionResponse()
    )
    with pytest.raises(ProtocolError, match="distance query answered with 'check_collision'"):
        distance.parse_stream(answer)
    with pytest.raises(ProtocolError, match="check_collision query answered with None"):
        collision.parse_stream(rndf_service_pb2.StreamDistanceResponse(request_id="8"))


def test_options_take_the_stream_then_the_client_default_model():
    options = DistanceOptions()
    assert options.with_default_model("stream").model_id == "stream"
    assert DistanceOptions(model_id="own").with_default_model("stream").model_id == "own"
    assert options.with_default_model(None) is options
    assert CollisionOptions().with_default_model("c").model_id == "c"


def test_stream_model_id_defaults(server, service):
    with DistanceClient(server.address, model_id="fake") as c, c.stream(model_id="nope") as stream:
        with pytest.raises(NotFound, match="nope"):
            stream.distance(np.zeros(3), np.zeros(3)).result(timeout=5)  # the stream's default wins
        assert stream.distance(np.zeros(3), np.zeros(3), model_id="fake").result(timeout=5).d.shape == (4,)


# --- retries and deadlines --------------------------------------------------------------------


def test_unavailable_is_retried_then_succeeds(client, service):
    service.fail(grpc.StatusCode.UNAVAILABLE, "draining", times=2)
    assert client.distance(np.zeros(3), np.zeros(3)).d.shape == (4,)
    assert service.count("Distance") == 3


def test_retries_give_up_after_max_attempts(client, service):
    service.fail(grpc.StatusCode.UNAVAILABLE, "draining", times=5)
    with pytest.raises(Unavailable, match="draining"):
        client.list_models()
    assert service.count("ListModels") == 3


def test_cancelled_by_the_server_is_retried_but_not_when_the_client_cancels(client, service):
    service.fail(grpc.StatusCode.CANCELLED, "server stopping", times=1)
    assert client.distance(np.zeros(3), np.zeros(3)).d.shape == (4,)
    assert service.count("Distance") == 2
    service.reset()
    request = rndf_service_pb2.ListModelsRequest()
    service.delay_s = 2.0
    future = client._stub.ListModels.future(request, timeout=5)
    end = time.monotonic() + 5
    while not service.count("ListModels"):  # the call reached the server
        assert time.monotonic() < end
        time.sleep(0.01)
    future.cancel()
    with pytest.raises(grpc.FutureCancelledError):
        future.result()
    time.sleep(0.5)  # a retry would have arrived by now
    assert service.count("ListModels") == 1


def test_other_codes_are_not_retried(client, service):
    service.fail(grpc.StatusCode.INVALID_ARGUMENT, "q: bad")
    with pytest.raises(InvalidArgument):
        client.distance(np.zeros(3), np.zeros(3))
    assert service.count("Distance") == 1


def test_retries_never_outlive_the_deadline(server, service):
    service.fail(grpc.StatusCode.UNAVAILABLE, times=50)
    slow = RetryPolicy(max_attempts=50, initial_backoff_s=0.05, max_backoff_s=0.05, backoff_multiplier=1)
    with DistanceClient(server.address, retry=slow, timeout=0.3) as c:
        start = time.monotonic()
        # the last UNAVAILABLE, or on a loaded machine an attempt that the deadline cut
        with pytest.raises((Unavailable, DeadlineExceeded)):
            c.distance(np.zeros(3), np.zeros(3))
        assert time.monotonic() - start < 1.0
    assert 1 < service.count("Distance") < 50


def test_retries_with_millisecond_backoffs_never_hang(client, service):
    """FAST_RETRY asks for 1 ms backoffs, which can hang a retried call in grpcio 1.86
    (grpc/grpc#41036): about half of these calls did until GRPC_MIN_BACKOFF_S."""
    for _ in range(100):
        service.fail(grpc.StatusCode.UNAVAILABLE, "draining", times=1)
        client.distance(np.zeros(3), np.zeros(3), timeout=2)
    assert service.count("Distance") == 200


def test_a_request_larger_than_grpcs_retry_buffer_is_retried(client, service):
    """gRPC retries a call only while its request fits the per-call retry buffer
    (256 KiB by default); the client sets it to the largest message."""
    q, points = np.zeros((1, 3)), np.zeros((30_000, 3))  # 360 kB of points
    service.fail(grpc.StatusCode.UNAVAILABLE, "draining", times=1)
    assert client.distance(q, points).d.shape == (1, 30_000, 4)
    assert service.count("Distance") == 2


def test_retry_policy_becomes_grpcs_service_config():
    config = json.loads(service_config(RetryPolicy(max_attempts=9, initial_backoff_s=0.2, max_backoff_s=3)))
    assert config["loadBalancingConfig"] == [{"round_robin": {}}]
    (method_config,) = config["methodConfig"]
    assert method_config["retryPolicy"] == {
        "maxAttempts": 5,  # gRPC's cap
        "initialBackoff": "0.200000000s",
        "maxBackoff": "3.000000000s",
        "backoffMultiplier": 2.0,
        "retryableStatusCodes": ["UNAVAILABLE", "CANCELLED"],
    }
    methods = {(n["service"], n["method"]) for n in method_config["name"]}
    assert methods == {
        ("rndf.v1.RndfService", m) for m in ("ListModels", "GetModel", "Distance", "CheckCollision",
                                             "RegisterScene", "UpdateScene", "DeleteScene",
                                             "ForwardKinematics")
    }
    tiny = RetryPolicy(initial_backoff_s=0, max_backoff_s=0.001).grpc_retry_policy()
    assert tiny["initialBackoff"] == tiny["maxBackoff"] == "0.010000000s"  # GRPC_MIN_BACKOFF_S
    assert "methodConfig" not in json.loads(service_config(NO_RETRY))  # gRPC needs maxAttempts >= 2


def test_backoff_is_capped_exponential_with_full_jitter():
    policy = RetryPolicy(max_attempts=5, initial_backoff_s=0.1, max_backoff_s=0.3, backoff_multiplier=2)
    rng = random.Random(0)
    for retry, cap in [(1, 0.1), (2, 0.2), (3, 0.3), (4, 0.3)]:
        waits = [policy.backoff(retry, rng) for _ in range(200)]
        assert 0 <= min(waits) and max(waits) <= cap and max(waits) > 0.8 * cap
    with pytest.raises(ValueError, match="max_attempts"):
        RetryPolicy(max_attempts=0)


def test_deadline_exceeded(server, service):
    service.delay_s = 0.5
    with DistanceClient(server.address, timeout=0.05) as c:
        with pytest.raises(DeadlineExceeded):
            c.distance(np.zeros(3), np.zeros(3))  # the client's default deadline
        with pytest.raises(DeadlineExceeded):
            c.list_models(timeout=0.05)  # a call's own


# --- channels ---------------------------------------------------------------------------------


def served_by_both(client, first, second, timeout_s: float = 5.0) -> None:
    """Call until both servers have answered once: round_robin adds a server to its
    rotation when its connection is up, which the first calls may beat."""
    end = time.monotonic() + timeout_s
    while not (first.service.count("Distance") and second.service.count("Distance")):
        assert time.monotonic() < end, "round_robin never used both servers"
        client.distance(np.zeros(3), np.zeros(3))


def test_round_robin_across_two_servers():
    with FakeRndfServer() as first, FakeRndfServer() as second:
        with DistanceClient([first.address, second.address]) as c:
            assert c.target.target == f"ipv4:{first.address},{second.address}"  # one channel
            served_by_both(c, first, second)
            before = first.service.count("Distance"), second.service.count("Distance")
            for _ in range(6):
                c.distance(np.zeros(3), np.zeros(3))
        assert first.service.count("Distance") - before[0] == 3  # strict alternation
        assert second.service.count("Distance") - before[1] == 3


def test_a_dead_address_is_skipped_by_the_retry(server, service):
    dead = f"127.0.0.1:{free_port()}"  # a port with nobody listening
    with DistanceClient(f"{dead},{server.address}", retry=FAST_RETRY) as c:
        for _ in range(4):
            c.distance(np.zeros(3), np.zeros(3))
    assert service.count("Distance") == 4


def test_several_addresses_become_one_target_list():
    target = channel_target(["localhost:1", "localhost:2"])
    assert target.target == "ipv4:127.0.0.1:1,127.0.0.1:2"  # resolved once
    assert target.authority == "localhost:1" and target.host_name == "localhost"
    mixed = channel_target(["127.0.0.1:1", "[::1]:2", "10.0.0.1:3"][::2])
    assert mixed == ChannelTarget("ipv4:127.0.0.1:1,10.0.0.1:3", "127.0.0.1:1", None)
    assert channel_target(["[::1]:1", "[::1]:2"]).target == "ipv6:[::1]:1,[::1]:2"
    for one in ("dns:///rndf:50051", "unix:/run/rndf.sock", "localhost:50051", "ipv4:1.2.3.4:1,1.2.3.5:1"):
        assert channel_target([one]) == ChannelTarget(one)  # passed on as it is
    with pytest.raises(ValueError, match="must each be 'host:port'"):
        channel_target(["dns:///a:1", "b:2"])
    with pytest.raises(ValueError, match="no address family"):
        channel_target(["[::1]:1", "127.0.0.1:2"])
    with pytest.raises(ValueError, match="cannot resolve"):
        channel_target(["no-such-host.invalid:1", "127.0.0.1:2"])
    assert split_host_port("h:70000") is None and split_host_port("[::1]:5") == ("::1", 5)


def test_bearer_token_is_sent():
    with FakeRndfServer(FakeRndfService(token="s3cret")) as secured:
        with DistanceClient(secured.address, token="s3cret") as c:
            c.list_models()
        assert secured.service.calls[-1].metadata["authorization"] == "Bearer s3cret"
        with DistanceClient(secured.address) as c, pytest.raises(Unauthenticated):
            c.list_models()
        with DistanceClient(secured.address, token="wrong") as c, pytest.raises(Unauthenticated):
            c.list_models()


def test_channel_options_and_addresses():
    options = dict(
        channel_options(max_message_bytes=64 << 20, keepalive=Keepalive(time_s=30), tls=None, extra=[])
    )
    assert options["grpc.max_send_message_length"] == options["grpc.max_receive_message_length"] == 64 << 20
    assert options["grpc.keepalive_time_ms"] == 30_000
    assert "round_robin" in options["grpc.service_config"]
    assert "grpc.keepalive_time_ms" not in dict(
        channel_options(max_message_bytes=1, keepalive=None, tls=None, extra=[])
    )
    assert parse_addresses("a:1, b:2") == ["a:1", "b:2"]
    assert parse_addresses("ipv4:10.0.0.1:1,10.0.0.2:1") == ["ipv4:10.0.0.1:1,10.0.0.2:1"]
    with pytest.raises(ValueError, match="address"):
        parse_addresses(" , ")


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make a certificate")
def test_tls_and_mutual_tls(tmp_path):
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
         "-keyout", key, "-out", cert, "-days", "1", "-subj", "/CN=localhost",
         "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
        check=True, capture_output=True, timeout=30,
    )  # fmt: skip
    pair = [(key.read_bytes(), cert.read_bytes())]
    mutual = grpc.ssl_server_credentials(pair, root_certificates=cert.read_bytes(), require_client_auth=True)
    with FakeRndfServer(credentials=mutual) as secured:
        tls = TlsConfig.from_files(ca=cert, cert=cert, key=key)
        with DistanceClient(secured.address, tls=tls) as c:
            assert c.distance(np.zeros(3), np.zeros(3)).d.shape == (4,)
        no_client_cert = TlsConfig.from_files(ca=cert)
        with (
            DistanceClient(secured.address, tls=no_client_cert, retry=NO_RETRY) as c,
            pytest.raises(Unavailable),
        ):
            c.list_models()
    with FakeRndfServer(credentials=mutual) as first, FakeRndfServer(credentials=mutual) as second:
        # an IP-literal target list: the certificates are still checked against "localhost"
        addresses = [
            first.address.replace("127.0.0.1", "localhost"),
            second.address.replace("127.0.0.1", "localhost"),
        ]
        with DistanceClient(addresses, tls=tls) as c:
            assert c.target.target.startswith("ipv4:127.0.0.1:")
            served_by_both(c, first, second)
        with pytest.raises(ValueError, match="different hosts"):
            DistanceClient([first.address, addresses[1]], tls=tls)
        wrong_name = TlsConfig.from_files(ca=cert, cert=cert, key=key, server_name="elsewhere")
        with (
            DistanceClient(addresses, tls=wrong_name, retry=NO_RETRY, timeout=5) as c,
            pytest.raises(Unavailable),
        ):
            c.list_models()
    with pytest.raises(ValueError, match="both"):
        TlsConfig(certificate_chain=b"x")


# --- streams ----------------------------------------------------------------------------------


def test_stream_matches_out_of_order_answers_by_request_id(client, service):
    service.stream_window = 4  # answers come in groups of four, each group reversed
    inputs = [random_inputs(2, 3, seed=s) for s in range(8)]
    with client.stream() as stream:
        futures = [stream.distance(q, p, mode="cloud", jacobian=True) for q, p in inputs]
        collision = stream.check_collision(inputs[0][0], inputs[0][1], safety_margin=0.1)
    for (q, p), future in zip(inputs, futures, strict=True):
        result = future.result(timeout=5)
        d, jac, _ = reference(service, q, p, "cloud")
        np.testing.assert_allclose(result.d, d, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(result.jacobian, jac, rtol=1e-5, atol=1e-6)
    assert collision.result(timeout=5).collided.shape == (2,)
    assert service.count("StreamDistance") == 1


def test_a_failed_query_leaves_the_stream_open(client):
    with client.stream() as stream:
        bad = stream.distance(np.zeros(3), np.zeros(3), model_id="nope")
        wrong_m = stream.distance(np.zeros(5), np.zeros(3))
        good = stream.distance(np.zeros(3), np.zeros(3))
        with pytest.raises(NotFound, match="nope"):
            bad.result(timeout=5)
        with pytest.raises(InvalidArgument, match=r"q: expected shape \[B, 3\]"):
            wrong_m.result(timeout=5)
        assert good.result(timeout=5).d.shape == (4,)
        with pytest.raises(ValueError, match="points"):
            stream.distance(np.zeros(3), np.zeros(2))  # checked locally, at once
        assert stream.pending == 0
    with pytest.raises(RuntimeError, match="closed"):
        stream.distance(np.zeros(3), np.zeros(3))


def test_a_failed_stream_fails_its_queries(client, service):
    service.fail(grpc.StatusCode.UNAUTHENTICATED, "no token", method="StreamDistance")
    with client.stream() as stream:
        future = stream.distance(np.zeros(3), np.zeros(3))
        with pytest.raises(Unauthenticated, match="no token"):
            future.result(timeout=5)
        with pytest.raises(Unauthenticated):
            stream.distance(np.zeros(3), np.zeros(3)).result(timeout=5)


def test_a_stream_cut_by_the_server_reopens_and_sends_the_unanswered_queries_again(client, service):
    """UNAVAILABLE ends the call (a server closing an old connection): the stream opens
    a new one and nothing is lost, twice in a row and with queries in flight."""
    service.stream_window = 2  # answers in pairs: a cut drops one still held
    service.cut_stream(3)
    service.cut_stream(2)
    inputs = [random_inputs(1, 2, seed=s) for s in range(9)]
    with client.stream() as stream:  # the last answer of an odd window comes at the half-close
        futures = [stream.distance(q, p) for q, p in inputs]
    results = [f.result(timeout=10) for f in futures]
    for (q, p), result in zip(inputs, results, strict=True):
        np.testing.assert_allclose(result.d, reference(service, q, p, "cloud")[0], rtol=1e-5, atol=1e-6)
    assert service.count("StreamDistance") == 3


def test_a_stream_ended_with_ok_before_answering_reopens_and_sends_them_again(client, service):
    """A server that ends the call with OK while queries are unanswered (a draining server
    that closes its streams): the stream reopens as after UNAVAILABLE, nothing is lost."""
    service.stream_window = 2  # answers in pairs: the end drops one still held
    service.cut_stream(3, grpc.StatusCode.OK)
    inputs = [random_inputs(1, 2, seed=s) for s in range(7)]
    with client.stream() as stream:
        futures = [stream.distance(q, p) for q, p in inputs]
    for (q, p), future in zip(inputs, futures, strict=True):
        result = future.result(timeout=10)
        np.testing.assert_allclose(result.d, reference(service, q, p, "cloud")[0], rtol=1e-5, atol=1e-6)
    assert service.count("StreamDistance") == 2


def test_a_stream_the_server_keeps_ending_with_ok_fails_after_the_retry_policy(client, service):
    for _ in range(FAST_RETRY.max_attempts):
        service.cut_stream(0, grpc.StatusCode.OK)  # every call ends at its first query, never answering
    with client.stream() as stream:
        future = stream.distance(np.zeros(3), np.zeros(3))
        with pytest.raises(ProtocolError, match="the stream ended before answering this query"):
            future.result(timeout=10)
    assert service.count("StreamDistance") == FAST_RETRY.max_attempts


def test_a_stream_that_cannot_reopen_fails_after_the_retry_policy(client, service):
    for _ in range(FAST_RETRY.max_attempts):
        service.cut_stream(0)  # every call ends at its first query, never answering
    with client.stream() as stream:
        future = stream.distance(np.zeros(3), np.zeros(3))
        with pytest.raises(rndf_client.Unavailable, match="max connection age"):
            future.result(timeout=10)
    assert service.count("StreamDistance") == FAST_RETRY.max_attempts


def test_stream_cancel_fails_pending_queries(client, service):
    service.stream_window = 100  # the fake holds every answer until the client half-closes
    stream = client.stream()
    future = stream.distance(np.zeros(3), np.zeros(3))
    stream.cancel()
    with pytest.raises(rndf_client.Cancelled):
        future.result(timeout=5)


def test_the_trained_range_and_q_clamped_reach_the_results():
    from rndf_client import wire
    from rndf_client.testing import FakeRndfServer, FakeRndfService

    service = FakeRndfService(limits=wire.Limits(joint_domain="clamp"))
    with FakeRndfServer(service) as server, DistanceClient(server.address) as client:
        joint = client.get_model().joints[0]
        assert (joint.lower, joint.upper) == (-2.5, 2.5)
        assert (joint.trained_lower, joint.trained_upper) == pytest.approx((-2.625, 2.625))
        clamped = client.distance(np.full(3, 9.0), np.zeros(3))
        assert clamped.q_clamped
        at_edge = client.distance(np.full(3, 2.625), np.zeros(3))
        np.testing.assert_allclose(clamped.d, at_edge.d, atol=1e-6)
        assert not at_edge.q_clamped
        assert client.check_collision(np.full(3, -9.0), np.zeros((2, 3))).q_clamped
