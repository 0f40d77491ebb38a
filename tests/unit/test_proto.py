"""The wire contract: generated stubs are fresh and importable, the array codec is exact."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from rndf_client._gen.rndf.v1 import model_pb2, rndf_service_pb2, tensor_pb2
from rndf_client.wire import ArrayDecodeError, decode, encode

REPO_ROOT = Path(__file__).resolve().parents[2]
F32, I32, BOOL = tensor_pb2.DATA_TYPE_FLOAT32, tensor_pb2.DATA_TYPE_INT32, tensor_pb2.DATA_TYPE_BOOL


def _load_generate_script():
    spec = importlib.util.spec_from_file_location(
        "generate_proto", REPO_ROOT / "scripts" / "generate_proto.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# --- generated stubs ---------------------------------------------------------------------------


def test_generated_stubs_are_fresh():
    problems = _load_generate_script().check()
    assert not problems, "run `python scripts/generate_proto.py`:\n" + "\n".join(problems)


def test_check_reports_a_stale_file(tmp_path):
    generate_proto = _load_generate_script()
    stale = tmp_path / "_gen"
    generate_proto.generate(stale)
    (stale / "rndf" / "v1" / "tensor_pb2.py").write_text("# edited\n")
    (stale / "rndf" / "v1" / "old_pb2.py").write_text("")
    problems = generate_proto.check(stale)
    assert any(p.startswith("differs: rndf/v1/tensor_pb2.py") for p in problems)
    assert "unexpected: rndf/v1/old_pb2.py" in problems


def test_stubs_import_without_torch_or_the_model_package():
    # A finder that refuses torch and the server-side packages, so the test holds
    # even where they are installed.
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
        from rndf_client._gen.rndf.v1 import model_pb2, rndf_service_pb2, tensor_pb2
        from rndf_client._gen.rndf.v1 import rndf_service_pb2_grpc
        import rndf_client.wire
        assert rndf_service_pb2_grpc.RndfServiceStub
        print("ok")
        """
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


def test_service_shape():
    service = rndf_service_pb2.DESCRIPTOR.services_by_name["RndfService"]
    assert service.full_name == "rndf.v1.RndfService"
    methods = {m.name: m for m in service.methods}
    unary = ("ListModels", "GetModel", "Distance", "CheckCollision", "RegisterScene", "UpdateScene",
             "DeleteScene", "ForwardKinematics")
    assert set(methods) == {*unary, "StreamDistance"}
    assert methods["StreamDistance"].client_streaming and methods["StreamDistance"].server_streaming
    assert not any(methods[n].client_streaming or methods[n].server_streaming for n in unary)


def test_every_enum_starts_with_unspecified():
    # Proto3 reads an unset enum as 0; 0 must mean "not set", never a real choice.
    for module in (tensor_pb2, model_pb2, rndf_service_pb2):
        for enum in module.DESCRIPTOR.enum_types_by_name.values():
            assert enum.values_by_number[0].name.endswith("_UNSPECIFIED"), enum.full_name


def test_stream_messages_carry_a_request_id_and_one_query():
    request = rndf_service_pb2.StreamDistanceRequest(
        request_id="a-1", distance=rndf_service_pb2.DistanceRequest(model_id="iiwa")
    )
    wire = rndf_service_pb2.StreamDistanceRequest.FromString(request.SerializeToString())
    assert wire.request_id == "a-1"
    assert wire.WhichOneof("query") == "distance"
    wire.check_collision.safety_margin = 0.01  # setting another member clears `distance`
    assert wire.WhichOneof("query") == "check_collision"


# --- codec: round trips ------------------------------------------------------------------------

SHAPES = [(), (0,), (3,), (2, 7), (0, 3), (2, 0, 4), (4, 5, 8)]


@pytest.mark.parametrize("shape", SHAPES, ids=str)
@pytest.mark.parametrize(
    ("in_dtype", "wire", "out_dtype"),
    [
        (np.float32, F32, np.float32),
        (np.float64, F32, np.float32),
        (np.float16, F32, np.float32),
        (np.int32, I32, np.int32),
        (np.int64, I32, np.int32),
        (np.uint8, I32, np.int32),
        (np.bool_, BOOL, np.bool_),
    ],
    ids=lambda v: getattr(v, "__name__", str(v)),
)
def test_round_trip(shape, in_dtype, wire, out_dtype):
    rng = np.random.default_rng(0)
    array = (rng.standard_normal(shape) * 10).astype(in_dtype)
    tensor = encode(array)
    assert tensor.dtype == wire
    assert tuple(tensor.shape) == shape
    # Through the wire, as a server would see it.
    tensor = tensor_pb2.Tensor.FromString(tensor.SerializeToString())
    decoded = decode(tensor, expected_dtype=wire, name="x")
    assert decoded.dtype == out_dtype
    assert decoded.shape == shape
    np.testing.assert_array_equal(decoded, array.astype(out_dtype))


def test_wire_bytes_are_little_endian_row_major():
    tensor = encode(np.array([[1.0, 2.0], [3.0, 4.0]], dtype=np.float32))
    assert tensor.data[:4] == b"\x00\x00\x80\x3f"  # 1.0f, least significant byte first
    assert tensor.data == np.array([1, 2, 3, 4], dtype="<f4").tobytes()
    assert encode(np.array([1, -2])).data == b"\x01\x00\x00\x00\xfe\xff\xff\xff"
    assert encode(np.array([True, False])).data == b"\x01\x00"


@pytest.mark.parametrize("big_endian", [">f4", ">f8", ">i4", ">i8"])
def test_big_endian_input_is_converted(big_endian):
    array = np.arange(-3, 9).reshape(3, 4).astype(big_endian)
    tensor = encode(array)
    wire = "<f4" if array.dtype.kind == "f" else "<i4"
    assert tensor.data == array.astype(wire).tobytes()
    decoded = decode(tensor, expected_dtype=None)
    assert decoded.dtype.isnative
    np.testing.assert_array_equal(decoded, array)


def test_non_contiguous_input_is_packed_row_major():
    base = np.arange(24, dtype=np.float32).reshape(4, 6)
    view = base[::2, 1::2].T  # (3, 2), neither C nor F contiguous
    decoded = decode(encode(view), expected_shape=(3, 2))
    np.testing.assert_array_equal(decoded, view)


def test_decode_is_a_read_only_view_unless_copied():
    tensor = encode(np.ones((2, 3), dtype=np.float32))
    view = decode(tensor)
    assert not view.flags.writeable
    copied = decode(tensor, copy=True)
    assert copied.flags.writeable
    copied[0, 0] = 5.0
    assert decode(tensor)[0, 0] == 1.0


def test_expected_shape_accepts_named_free_and_fixed_dims():
    tensor = encode(np.zeros((5, 3)))
    for spec in [("N", 3), (None, 3), (5, "xyz"), (np.int64(5), 3)]:
        assert decode(tensor, expected_shape=spec).shape == (5, 3)


def test_explicit_encode_dtype():
    tensor = encode(np.array([1, 2]), dtype=F32)
    assert tensor.dtype == F32
    np.testing.assert_array_equal(decode(tensor), [1.0, 2.0])


# --- codec: rejections -------------------------------------------------------------------------


def _tensor(dtype=F32, shape=(2, 3), data=None):
    if data is None:
        data = bytes(4 * int(np.prod(shape)))
    return tensor_pb2.Tensor(dtype=dtype, shape=shape, data=data)


@pytest.mark.parametrize(
    ("tensor", "kwargs", "message"),
    [
        (tensor_pb2.Tensor(), {}, "q: missing, or its dtype is not set"),
        (_tensor(dtype=99), {}, "q: unsupported dtype (unknown DataType 99)"),
        (
            _tensor(dtype=I32),
            {},
            "q: expected dtype DATA_TYPE_FLOAT32, got DATA_TYPE_INT32",
        ),
        (_tensor(shape=(2, -3), data=b""), {}, "q: negative dimension in shape [2, -3]"),
        (
            _tensor(shape=(2, 3, 1)),
            {"expected_shape": ("B", 3)},
            "q: expected shape [B, 3], got [2, 3, 1]",
        ),
        (_tensor(shape=(6,)), {"expected_shape": ("B", 3)}, "q: expected shape [B, 3], got [6]"),
        (
            _tensor(shape=(5, 2)),
            {"expected_shape": (None, 3)},
            "q: expected shape [?, 3], got [5, 2]",
        ),
        (
            _tensor(data=bytes(20)),
            {},
            "q: shape [2, 3] of DATA_TYPE_FLOAT32 needs 24 bytes, got 20",
        ),
        (
            _tensor(data=bytes(28)),
            {},
            "q: shape [2, 3] of DATA_TYPE_FLOAT32 needs 24 bytes, got 28",
        ),
        (
            _tensor(shape=(), data=b""),
            {},
            "q: shape [] of DATA_TYPE_FLOAT32 needs 4 bytes, got 0",
        ),
        (
            # 2**62 * 2**2 elements * 4 bytes: must not overflow into a "match".
            _tensor(shape=(2**62, 4), data=b""),
            {},
            f"q: shape [{2**62}, 4] of DATA_TYPE_FLOAT32 needs {2**66} bytes, got 0",
        ),
        (
            _tensor(dtype=BOOL, shape=(3,), data=b"\x00\x01\x02"),
            {"expected_dtype": BOOL},
            "q: BOOL bytes must be 0 or 1",
        ),
    ],
    ids=[
        "unset",
        "unknown-dtype",
        "wrong-dtype",
        "negative-dim",
        "wrong-rank",
        "wrong-rank-flat",
        "wrong-dim",
        "short",
        "long",
        "scalar-without-data",
        "huge-shape",
        "bool-byte",
    ],
)
def test_decode_rejects(tensor, kwargs, message):
    with pytest.raises(ArrayDecodeError) as info:
        decode(tensor, name="q", **kwargs)
    assert str(info.value) == message
    assert info.value.name == "q"
    assert isinstance(info.value, ValueError)


def test_encode_rejects():
    with pytest.raises(ValueError, match=r"do not fit in int32"):
        encode(np.array([0, 2**31]))
    with pytest.raises(ValueError, match=r"do not fit in int32"):
        encode(np.array([-(2**31) - 1]))
    with pytest.raises(TypeError, match=r"refusing to cast a float64 array to DATA_TYPE_INT32"):
        encode(np.array([1.5]), dtype=I32)
    with pytest.raises(TypeError, match=r"cannot encode a complex128 array"):
        encode(np.array([1j]))
    with pytest.raises(ValueError, match=r"cannot encode as DATA_TYPE_UNSPECIFIED"):
        encode(np.array([1.0]), dtype=tensor_pb2.DATA_TYPE_UNSPECIFIED)
