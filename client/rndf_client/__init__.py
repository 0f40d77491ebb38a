"""Python client of the rndf server: learned robot signed distances, numpy in, numpy out.

    >>> from rndf_client import DistanceClient
    >>> with DistanceClient("localhost:50051") as client:            # doctest: +SKIP
    ...     model = client.get_model()                                 # joint and link names
    ...     result = client.distance(q, points, mode="paired")         # q (B, m), points (B, 3)
    ...     result.d                                                   # (B, L) metres

`AsyncDistanceClient` is the same for asyncio. Every failed call raises a
subclass of `RndfError` chosen by its gRPC status code. Depends only on grpcio,
protobuf and numpy. ``rndf_client.testing`` holds an in-process fake server.
"""

from rndf_client._async_client import AsyncDistanceClient, AsyncDistanceStream
from rndf_client._client import DistanceClient, DistanceStream
from rndf_client._errors import (
    Aborted,
    AlreadyExists,
    Cancelled,
    DataLoss,
    DeadlineExceeded,
    FailedPrecondition,
    Internal,
    InvalidArgument,
    NotFound,
    OutOfRange,
    PermissionDenied,
    ProtocolError,
    ResourceExhausted,
    RndfError,
    Unauthenticated,
    Unavailable,
    Unimplemented,
    Unknown,
)
from rndf_client._options import Keepalive, RetryPolicy, TlsConfig
from rndf_client._results import (
    Accuracy,
    CollisionResult,
    DistanceResult,
    JointInfo,
    ModelInfo,
    ModelList,
    PointMode,
)

__all__ = [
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
