"""The server image's HEALTHCHECK: asks the server in this container for grpc.health.v1
and exits 0 only if it answers SERVING (1 otherwise: starting, draining, down).

    python healthcheck.py            # the port from RNDF_ADDRESS (default 50051), on loopback
    python healthcheck.py HOST:PORT  # another address

Plaintext only: a server started with RNDF_TLS_CERT needs a probe that speaks TLS.
Health stays open when bearer tokens are required (rndf_server.auth.OPEN_SERVICES).
"""

from __future__ import annotations

import os
import sys

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

TIMEOUT_S = 2.0


def probe_address(listen: str) -> str:
    """The loopback address of a server listening on ``listen`` (host:port; a wildcard or
    any host is probed on 127.0.0.1, since the probe runs in the server's container)."""
    port = listen.rsplit(":", 1)[-1]
    return f"127.0.0.1:{port}"


def main(argv: list[str]) -> int:
    target = argv[1] if len(argv) > 1 else probe_address(os.environ.get("RNDF_ADDRESS", "0.0.0.0:50051"))
    with grpc.insecure_channel(target) as channel:
        try:
            stub = health_pb2_grpc.HealthStub(channel)
            reply = stub.Check(health_pb2.HealthCheckRequest(), timeout=TIMEOUT_S)
        except grpc.RpcError as e:
            print(f"{target}: {e.code().name}", file=sys.stderr)
            return 1
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
    print(f"{target}: {status}")
    return 0 if reply.status == health_pb2.HealthCheckResponse.SERVING else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))
