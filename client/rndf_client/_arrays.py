"""numpy arrays to and from ``rndf.v1.Tensor`` messages.

A Tensor is ``dtype`` + ``shape`` + ``data``: the elements in row-major order,
little-endian whatever the host (see proto/rndf/v1/tensor.proto). Decoding adds
no copy on little-endian hosts: the array is a read-only view
(``numpy.frombuffer``) of the ``bytes`` object that protobuf hands out for
``data`` (the upb backend builds that object on each access, so ``data`` is
read once). Encoding copies once, into the ``bytes`` that protobuf requires.

    >>> t = encode(np.zeros((2, 7)))          # float64 in, float32 on the wire
    >>> decode(t, name="q", expected_shape=("B", 7)).shape
    (2, 7)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from rndf_client._gen.rndf.v1 import tensor_pb2

__all__ = ["ArrayDecodeError", "ShapeSpec", "decode", "encode"]

# Wire element type -> numpy dtype with explicit little-endian byte order.
_WIRE_DTYPES: dict[int, np.dtype] = {
    tensor_pb2.DATA_TYPE_FLOAT32: np.dtype("<f4"),
    tensor_pb2.DATA_TYPE_INT32: np.dtype("<i4"),
    tensor_pb2.DATA_TYPE_BOOL: np.dtype("|b1"),  # one byte, 0 or 1; byte order moot
}
_INT32 = np.iinfo(np.int32)

# One entry per dimension: an int is a required size, a str a free size named in
# error messages ("B", "N"), None a free unnamed size.
ShapeSpec = Sequence[int | str | None]


class ArrayDecodeError(ValueError):
    """A Tensor that does not hold the array its field promises.

    The message names the field and says what was expected and what arrived,
    e.g. ``points: expected shape [N, 3], got [5, 2]``.
    """

    def __init__(self, name: str, problem: str) -> None:
        super().__init__(f"{name}: {problem}")
        self.name = name  # the field, e.g. "points" or "request.q"
        self.problem = problem


def _dtype_name(dtype: int) -> str:
    try:
        return str(tensor_pb2.DataType.Name(dtype))  # typed Any by the stubs
    except ValueError:  # a value from a newer version of the contract
        return f"unknown DataType {dtype}"


def _format_shape(shape: Sequence[int | str | None]) -> str:
    return "[" + ", ".join("?" if d is None else str(d) for d in shape) + "]"


def _wire_dtype_for(array: np.ndarray) -> tensor_pb2.DataType:
    kind = array.dtype.kind
    if kind == "b":
        return tensor_pb2.DATA_TYPE_BOOL
    if kind in "iu":
        return tensor_pb2.DATA_TYPE_INT32
    if kind == "f":
        return tensor_pb2.DATA_TYPE_FLOAT32
    raise TypeError(f"cannot encode a {array.dtype} array: expected bool, integer or float")


def encode(array: npt.ArrayLike, *, dtype: tensor_pb2.DataType | None = None) -> tensor_pb2.Tensor:
    """Encode ``array`` (any shape, any byte order, any memory layout) as a Tensor.

    ``dtype`` is a ``tensor_pb2.DataType``; by default it follows the array:
    floats become FLOAT32 (float64 is rounded), integers INT32 and booleans
    BOOL. Casts must stay within a kind (no float -> int): a TypeError
    otherwise. Integers outside the int32 range raise ValueError.
    """
    arr = np.asarray(array)
    wire = _wire_dtype_for(arr) if dtype is None else dtype
    if wire not in _WIRE_DTYPES:
        raise ValueError(f"cannot encode as {_dtype_name(wire)}")
    target = _WIRE_DTYPES[wire]
    if not np.can_cast(arr.dtype, target, casting="same_kind"):
        raise TypeError(f"refusing to cast a {arr.dtype} array to {_dtype_name(wire)}")
    if wire == tensor_pb2.DATA_TYPE_INT32 and arr.dtype.kind in "iu" and arr.size:
        lo, hi = int(arr.min()), int(arr.max())
        if lo < _INT32.min or hi > _INT32.max:
            raise ValueError(f"integer values [{lo}, {hi}] do not fit in int32")
    # astype to an explicit '<' dtype swaps bytes of big-endian input; order="C"
    # makes the bytes row-major whatever the input's strides.
    data = arr.astype(target, order="C", copy=False).tobytes(order="C")
    return tensor_pb2.Tensor(dtype=wire, shape=arr.shape, data=data)


def decode(
    tensor: tensor_pb2.Tensor,
    *,
    expected_dtype: int | None = tensor_pb2.DATA_TYPE_FLOAT32,
    expected_shape: ShapeSpec | None = None,
    name: str = "tensor",
    copy: bool = False,
) -> np.ndarray:
    """Decode ``tensor`` into a numpy array of its shape, checking it first.

    Args:
        tensor: the message.
        expected_dtype: the ``tensor_pb2.DataType`` the field must hold, or
            None to accept any known one.
        expected_shape: the shape the field must have, one entry per
            dimension (see ``ShapeSpec``), e.g. ``("B", 3)``; None accepts
            any rank.
        name: the field, for error messages.
        copy: return a writable copy instead of a read-only view of the
            message's bytes (torch.from_numpy warns on read-only arrays).

    Returns:
        An array of ``tensor.shape`` with dtype float32, int32 or bool, in
        native byte order.

    Raises:
        ArrayDecodeError: unset, unknown or unexpected dtype; negative
            dimension; wrong rank or size; byte length not equal to
            product(shape) * itemsize; a BOOL byte other than 0 or 1.
    """
    wire = tensor.dtype
    if wire == tensor_pb2.DATA_TYPE_UNSPECIFIED:
        raise ArrayDecodeError(name, "missing, or its dtype is not set")
    if wire not in _WIRE_DTYPES:
        raise ArrayDecodeError(name, f"unsupported dtype ({_dtype_name(wire)})")
    if expected_dtype is not None and wire != expected_dtype:
        raise ArrayDecodeError(
            name, f"expected dtype {_dtype_name(expected_dtype)}, got {_dtype_name(wire)}"
        )

    shape = tuple(tensor.shape)
    if any(d < 0 for d in shape):
        raise ArrayDecodeError(name, f"negative dimension in shape {_format_shape(shape)}")
    if expected_shape is not None:
        fits = len(shape) == len(expected_shape) and all(
            want is None or isinstance(want, str) or got == want
            for got, want in zip(shape, expected_shape, strict=True)
        )
        if not fits:
            raise ArrayDecodeError(
                name,
                f"expected shape {_format_shape(expected_shape)}, got {_format_shape(shape)}",
            )

    dtype = _WIRE_DTYPES[wire]
    data = tensor.data  # read once: each access may copy the bytes out of the message
    want_bytes = math.prod(shape) * dtype.itemsize  # exact: Python ints cannot overflow
    if len(data) != want_bytes:
        raise ArrayDecodeError(
            name,
            f"shape {_format_shape(shape)} of {_dtype_name(wire)} needs {want_bytes} bytes, "
            f"got {len(data)}",
        )

    if wire == tensor_pb2.DATA_TYPE_BOOL:
        raw = np.frombuffer(data, dtype=np.uint8)
        if raw.size and raw.max() > 1:
            raise ArrayDecodeError(name, "BOOL bytes must be 0 or 1")
        array = raw.view(np.bool_)
    else:
        array = np.frombuffer(data, dtype=dtype)
        if not dtype.isnative:  # big-endian host: one swap into native order
            array = array.astype(dtype.newbyteorder("="))
    array = array.reshape(shape)
    if copy and not array.flags.writeable:  # a view of the message's bytes
        array = array.copy()
    return array
