"""Property-based fuzzing of a real server on a loopback port (hypothesis): requests with
random shapes, dtypes, byte lengths, enum values, margins, model ids and values (NaN, inf,
huge, degrees for radians), and random bytes for whole messages. Every call must end in
time with OK (outputs of the right shapes, all finite) or with a client error status
whose message names the field; never INTERNAL or UNKNOWN, never a hang. Afterwards valid
requests still get the in-process network's answers.

RNDF_FUZZ_EXAMPLES sets the examples per property (default 60; the closing figures used
more)."""

from __future__ import annotations

import os
import re

import grpc
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rndf.checkpoint import load_checkpoint
from rndf_client._gen.rndf.v1 import rndf_service_pb2 as pb
from rndf_client._gen.rndf.v1 import rndf_service_pb2_grpc as pb_grpc
from rndf_client._gen.rndf.v1 import tensor_pb2
from rndf_client.wire import decode, encode
from rndf_server.app import run_server
from rndf_server.config import ServerConfig
from rndf_server.testing import make_checkpoint

M, L = 7, 8
EXAMPLES = int(os.environ.get("RNDF_FUZZ_EXAMPLES", "60"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    database=None,
    derandomize=os.environ.get("RNDF_FUZZ_RANDOM") is None,  # CI: the same cases every run
)
CLIENT_ERRORS = {
    grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND, grpc.StatusCode.RESOURCE_EXHAUSTED
}
# every error message starts with the field it is about (with its place in a stream query)
FIELD = re.compile(
    r"^(distance\.|check_collision\.)?(q|points|obstacle_points|point_mode|safety_margin|model_id|query|request)\b"
)
MAX_REQUEST_SAMPLES = 50_000


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    directory = tmp_path_factory.mktemp("fuzz-models")
    make_checkpoint(directory / "arm.safetensors", model_id="arm", weight_gain=1.5)
    config = ServerConfig(
        address="127.0.0.1:0", model_dir=directory, torch_threads=1, drain_notice_s=0.0, model_poll_s=0.0,
        max_request_samples=MAX_REQUEST_SAMPLES, max_message_bytes=2**20,
    )
    with run_server(config) as running:
        yield running


@pytest.fixture(scope="module")
def stub(server):
    with grpc.insecure_channel(server.address) as channel:
        yield pb_grpc.RndfServiceStub(channel)


counts = {"calls": 0, "ok": 0, "refused": 0}

normal_values = st.floats(-2.5, 2.5, width=32)
poison_values = st.sampled_from([np.nan, np.inf, -np.inf, 90.0, -3.2, 1e7, -1e20, 3e38])


@st.composite
def tensors(draw, rows: int | None = None, cols: int | None = None, broken: bool = True):
    """Well-formed float32 arrays of the expected shape, or (``broken``) often not."""
    kinds = ["good"] * 3 + ["poison", "poison", "shape", "bytes", "dtype", "huge", "empty"]
    kind = draw(st.sampled_from(kinds)) if broken else "good"
    n = rows if rows is not None else draw(st.integers(0, 6))
    c = cols if cols is not None else 3
    if kind == "empty":
        return tensor_pb2.Tensor()
    shape = [n, c]
    if kind == "shape":
        shape = draw(st.lists(st.integers(-2, 9), min_size=0, max_size=4))
    if kind == "huge":
        shape = [draw(st.sampled_from([2**31, 2**62, 10**6])), c]
    size = int(np.prod([max(s, 0) for s in shape])) if shape and kind != "huge" else 0
    array = np.array(draw(st.lists(normal_values, min_size=size, max_size=size)), np.float32)
    if kind == "poison" and size:
        array[draw(st.integers(0, size - 1))] = draw(poison_values)
    data = array.tobytes()
    if kind == "bytes":
        data = data + draw(st.binary(min_size=1, max_size=7))
    dtype = draw(st.sampled_from([0, 2, 3, 7])) if kind == "dtype" else tensor_pb2.DATA_TYPE_FLOAT32
    return tensor_pb2.Tensor(dtype=dtype, shape=shape, data=data)


model_ids = st.sampled_from(["", "", "arm", "arm", "nope", "x" * 5000, "arm\x00", "ärm"])


@st.composite
def distance_requests(draw):
    broken = draw(st.booleans())  # half the requests are valid throughout
    b = draw(st.integers(0, 5))
    mode = draw(st.sampled_from([1, 2, 0, 9] if broken else [1, 2]))
    n = b if mode == 1 else draw(st.integers(0, 6))
    m = draw(st.sampled_from([M, M, 3, 0])) if broken else M
    return pb.DistanceRequest(
        model_id=draw(model_ids if broken else st.sampled_from(["", "arm"])), q=draw(tensors(b, m, broken)),
        points=draw(tensors(n, 3, broken)), point_mode=mode, return_jacobian=draw(st.booleans()),
        return_point_gradient=draw(st.booleans()), min_over_links=draw(st.booleans()),
        strict_joint_limits=draw(st.booleans()),
    )


@st.composite
def collision_requests(draw):
    broken = draw(st.booleans())
    b = draw(st.integers(0, 5))
    bad_margins = st.sampled_from([-0.01, float("nan"), float("inf")])
    return pb.CheckCollisionRequest(
        model_id=draw(model_ids if broken else st.sampled_from(["", "arm"])), q=draw(tensors(b, M, broken)),
        obstacle_points=draw(tensors(None, 3, broken)),
        safety_margin=draw(st.one_of(st.floats(0, 0.1), bad_margins) if broken else st.floats(0, 0.1)),
        return_link_collided=draw(st.booleans()), strict_joint_limits=draw(st.booleans()),
    )


def _check_outcome(call):
    counts["calls"] += 1
    try:
        response = call()
    except grpc.RpcError as exc:
        assert exc.code() in CLIENT_ERRORS, (exc.code(), exc.details())
        assert FIELD.match(exc.details()), exc.details()
        counts["refused"] += 1
        return None
    counts["ok"] += 1
    return response


def _check_distance(request, response):
    q, points = decode(request.q), decode(request.points)
    lead = (q.shape[0],) if request.point_mode == 1 else (q.shape[0], points.shape[0])
    d = decode(response.distance)
    assert d.shape == lead + (() if request.min_over_links else (L,))
    assert np.isfinite(d).all()
    for field in ("jacobian", "point_gradient"):
        if response.HasField(field):
            assert np.isfinite(decode(getattr(response, field))).all()


@FUZZ
@given(request=distance_requests())
def test_fuzzed_distance_requests(stub, request):
    response = _check_outcome(lambda: stub.Distance(request, timeout=10))
    if response is not None:
        _check_distance(request, response)


@FUZZ
@given(request=collision_requests())
def test_fuzzed_collision_requests(stub, request):
    response = _check_outcome(lambda: stub.CheckCollision(request, timeout=10))
    if response is not None:
        min_distance = decode(response.min_distance)
        n_points = decode(request.obstacle_points).shape[0]
        # +inf only for the documented "no obstacles" case, never from a non-finite output
        assert np.isfinite(min_distance).all() or n_points == 0
        collided = decode(response.collided, expected_dtype=tensor_pb2.DATA_TYPE_BOOL)
        assert (collided == (min_distance < request.safety_margin)).all()


@FUZZ
@given(queries=st.lists(
    st.one_of(distance_requests(), collision_requests(), st.none()), min_size=1, max_size=6
))
def test_fuzzed_streams(stub, queries):
    """Each query gets exactly one answer, an error naming its field or a result; the stream ends OK."""
    requests = []
    for i, query in enumerate(queries):
        if isinstance(query, pb.DistanceRequest):
            requests.append(pb.StreamDistanceRequest(request_id=str(i), distance=query))
        elif isinstance(query, pb.CheckCollisionRequest):
            requests.append(pb.StreamDistanceRequest(request_id=str(i), check_collision=query))
        else:
            requests.append(pb.StreamDistanceRequest(request_id=str(i)))
    counts["calls"] += 1
    answers = list(stub.StreamDistance(iter(requests), timeout=20))
    assert sorted(a.request_id for a in answers) == sorted(r.request_id for r in requests)
    for answer in answers:
        if answer.WhichOneof("result") == "error":
            assert grpc.StatusCode.INVALID_ARGUMENT.value[0] <= answer.error.code  # a real status code
            assert answer.error.code in {c.value[0] for c in CLIENT_ERRORS}, answer.error
            assert FIELD.match(answer.error.message), answer.error.message


@FUZZ
@given(data=st.binary(max_size=300), method=st.sampled_from(["Distance", "CheckCollision", "GetModel"]))
def test_random_bytes_are_invalid_argument_or_parse(server, data, method):
    with grpc.insecure_channel(server.address) as channel:
        raw = channel.unary_unary(f"/rndf.v1.RndfService/{method}", request_serializer=lambda b: b,
                                  response_deserializer=lambda b: b)
        _check_outcome(lambda: raw(data, timeout=10))


def test_valid_requests_are_still_right_after_the_fuzz(server, stub):
    """Run last in this module: the server keeps giving the network's own answers."""
    network = load_checkpoint(next(iter(server.host._hosted)).as_posix()).network
    rng = np.random.default_rng(0)
    q = rng.uniform(-2, 2, (16, M)).astype(np.float32)
    p = rng.uniform(-1, 1, (16, 3)).astype(np.float32)
    response = stub.Distance(pb.DistanceRequest(q=encode(q), points=encode(p), point_mode=1), timeout=10)
    with torch.no_grad():
        expected = network(torch.from_numpy(q), torch.from_numpy(p)).numpy()
    np.testing.assert_allclose(decode(response.distance), expected, atol=2e-5)
    print(f"fuzz: {counts['calls']} calls, {counts['ok']} answered, {counts['refused']} refused with "
          "a client status naming the field, 0 other outcomes")
