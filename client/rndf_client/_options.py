"""Connection settings: retries, TLS, keepalive, and the gRPC channel arguments they become."""

from __future__ import annotations

import json
import random
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc

from rndf_client._gen.rndf.v1 import rndf_service_pb2

__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES",
    "GRPC_MAX_ATTEMPTS",
    "GRPC_MIN_BACKOFF_S",
    "Keepalive",
    "RetryPolicy",
    "TlsConfig",
    "channel_options",
    "parse_addresses",
    "service_config",
]

DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # matches the server's limit; gRPC's own default is 4 MiB
GRPC_MAX_ATTEMPTS = 5  # gRPC caps a retryPolicy's maxAttempts at this (gRFC A6)
# The shortest backoff handed to gRPC: with 1 ms backoffs a retried call can hang until its
# deadline, or for ever without one (grpc/grpc#41036, open in grpcio 1.86; 2 ms and up were fine
# in tests/unit/test_client.py's retry loop). Shorter waits of a RetryPolicy become this.
GRPC_MIN_BACKOFF_S = 0.01

# UNAVAILABLE, and CANCELLED from the server: a server that stops cancels the calls that
# reached it while it shut its listener (grpc core's queue of calls not yet handed to a
# handler; 1 in ~4000 in tests/integration/test_failover.py). gRPC never retries a call the
# client cancelled itself, and every unary method is a pure read: a second try is harmless.
_RETRYABLE = ("UNAVAILABLE", "CANCELLED")
_SERVICE = rndf_service_pb2.DESCRIPTOR.services_by_name["RndfService"]
# gRPC retries these; StreamDistance reopens itself (a stream that has answered cannot be retried)
_UNARY_METHODS = tuple(m.name for m in _SERVICE.methods if not (m.client_streaming or m.server_streaming))


@dataclass(frozen=True)
class RetryPolicy:
    """Retries of a call that failed with UNAVAILABLE (and, for unary calls, with
    CANCELLED from a server that is stopping).

    The wait before retry n (n = 1, 2, ...) is capped at
    ``min(initial_backoff_s * backoff_multiplier**(n-1), max_backoff_s)``.
    Retries never outlive the call's deadline: ``timeout`` bounds the call, its
    retries included.

    Unary calls are retried by gRPC itself, from this policy as the channel's
    ``retryPolicy`` (`service_config`): its round_robin balancer sends a retry
    to a server that is up; gRPC caps ``max_attempts`` at 5 (`GRPC_MAX_ATTEMPTS`),
    waits the cap with +-20 % jitter (grpcio 1.86's core, not gRFC A6's full
    jitter), and gets backoffs of at least `GRPC_MIN_BACKOFF_S`. A stream that
    ends with UNAVAILABLE is reopened by the client under the same policy,
    ``max_attempts`` as given, counted since the stream's last answer, each wait
    drawn uniformly from ``[0, cap]`` (`backoff`: "full jitter", so that many
    clients that lost the same server do not come back in lock step).
    """

    max_attempts: int = 3  # tries in all, the first included; 1 turns retries off
    initial_backoff_s: float = 0.1  # cap of the first wait
    max_backoff_s: float = 2.0  # cap of any wait
    backoff_multiplier: float = 2.0  # growth of the cap per retry

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {self.max_attempts}")
        if not 0 <= self.initial_backoff_s <= self.max_backoff_s:
            raise ValueError("need 0 <= initial_backoff_s <= max_backoff_s")
        if self.backoff_multiplier < 1:
            raise ValueError(f"backoff_multiplier must be >= 1, got {self.backoff_multiplier}")

    def backoff(self, retry: int, rng: random.Random) -> float:
        """Seconds to wait before retry number ``retry`` (1 for the first retry)."""
        cap = min(self.initial_backoff_s * self.backoff_multiplier ** (retry - 1), self.max_backoff_s)
        return rng.uniform(0.0, cap)

    def grpc_retry_policy(self) -> dict[str, Any] | None:
        """This policy as a service config's ``retryPolicy``; None when it retries nothing
        (gRPC needs maxAttempts >= 2). maxAttempts is capped at 5 (gRPC would cap it
        itself), backoffs are at least `GRPC_MIN_BACKOFF_S`."""
        if self.max_attempts < 2:
            return None
        return {
            "maxAttempts": min(self.max_attempts, GRPC_MAX_ATTEMPTS),
            "initialBackoff": _duration(max(self.initial_backoff_s, GRPC_MIN_BACKOFF_S)),
            "maxBackoff": _duration(max(self.max_backoff_s, GRPC_MIN_BACKOFF_S)),
            "backoffMultiplier": self.backoff_multiplier,
            "retryableStatusCodes": list(_RETRYABLE),
        }


def _duration(seconds: float) -> str:
    """Seconds as a protobuf JSON Duration: ``"0.100000000s"``."""
    return f"{seconds:.9f}s"


def service_config(retry: RetryPolicy) -> str:
    """The channel's service config, JSON: round_robin over every address of its target
    (instead of gRPC's default pick_first), over the addresses whose ``grpc.health.v1``
    status for the service is SERVING (client-side health checking: a replica that starts
    draining says NOT_SERVING first, and gets no new calls from then on), and ``retry``
    for the unary methods."""
    config: dict[str, Any] = {
        "loadBalancingConfig": [{"round_robin": {}}],
        "healthCheckConfig": {"serviceName": _SERVICE.full_name},
    }
    policy = retry.grpc_retry_policy()
    if policy is not None:
        names = [{"service": _SERVICE.full_name, "method": method} for method in _UNARY_METHODS]
        config["methodConfig"] = [{"name": names, "retryPolicy": policy}]
    return json.dumps(config)


@dataclass(frozen=True)
class TlsConfig:
    """TLS, or mutual TLS when a client certificate and key are given. Bytes are PEM.

    ``root_certificates`` None trusts gRPC's bundled public roots;
    ``server_name`` overrides the name checked against the server's
    certificate (for a self-signed certificate reached by IP address).
    """

    root_certificates: bytes | None = None
    certificate_chain: bytes | None = None  # client certificate, for mTLS
    private_key: bytes | None = None  # its key, for mTLS
    server_name: str | None = None

    def __post_init__(self) -> None:
        if (self.certificate_chain is None) != (self.private_key is None):
            raise ValueError("mTLS needs both certificate_chain and private_key")

    @classmethod
    def from_files(
        cls,
        ca: str | Path | None = None,
        cert: str | Path | None = None,
        key: str | Path | None = None,
        server_name: str | None = None,
    ) -> TlsConfig:
        """Read PEM files: the CA bundle, and the client certificate and key for mTLS."""

        def read(path: str | Path | None) -> bytes | None:
            return None if path is None else Path(path).read_bytes()

        return cls(read(ca), read(cert), read(key), server_name)

    def credentials(self) -> grpc.ChannelCredentials:
        return grpc.ssl_channel_credentials(
            root_certificates=self.root_certificates,
            private_key=self.private_key,
            certificate_chain=self.certificate_chain,
        )


@dataclass(frozen=True)
class Keepalive:
    """HTTP/2 keepalive pings, which find dead connections behind NATs and proxies.

    The server must allow pings this often (its
    ``grpc.http2.min_ping_interval_without_data_ms`` and
    ``grpc.keepalive_permit_without_calls``), or it answers with GOAWAY
    ("too_many_pings"): gRPC servers allow one ping per 5 minutes by default.
    """

    time_s: float = 60.0  # ping after this long without activity
    timeout_s: float = 20.0  # close the connection if the ping is not acknowledged by then
    permit_without_calls: bool = False  # also ping while no call is in flight

    def channel_options(self) -> list[tuple[str, Any]]:
        return [
            ("grpc.keepalive_time_ms", int(self.time_s * 1000)),
            ("grpc.keepalive_timeout_ms", int(self.timeout_s * 1000)),
            ("grpc.keepalive_permit_without_calls", int(self.permit_without_calls)),
            ("grpc.http2.max_pings_without_data", 0),  # 0: no limit while a call is open
        ]


def channel_options(
    *,
    max_message_bytes: int,
    keepalive: Keepalive | None,
    tls: TlsConfig | None,
    extra: Sequence[tuple[str, Any]],
    retry: RetryPolicy | None = None,
    authority: str | None = None,
    host_name: str | None = None,
) -> list[tuple[str, Any]]:
    """The gRPC channel arguments for these settings; ``extra`` comes last and wins.

    ``retry`` (default `RetryPolicy()`) goes into the service config; ``authority``
    and ``host_name`` are a `ChannelTarget`'s: with TLS, the servers' certificates
    are checked against ``tls.server_name``, else ``host_name`` (the name an IP-literal
    target list was resolved from), else the target's own host.
    """
    options: list[tuple[str, Any]] = [
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.service_config", service_config(RetryPolicy() if retry is None else retry)),
        ("grpc.enable_retries", 1),
        # a call is retried only while its request fits this buffer (gRPC's default: 256 KiB)
        ("grpc.per_rpc_retry_buffer_size", max_message_bytes),
    ]
    if authority is not None:
        options.append(("grpc.default_authority", authority))
    if keepalive is not None:
        options += keepalive.channel_options()
    name = None if tls is None else (tls.server_name or host_name)
    if name:
        options.append(("grpc.ssl_target_name_override", name))
    options += list(extra)
    return options


def parse_addresses(address: str | Sequence[str]) -> list[str]:
    """``"a:1,b:2"`` or ``["a:1", "b:2"]`` -> ``["a:1", "b:2"]``; at least one, no blanks.

    A string that starts with ``ipv4:`` or ``ipv6:`` is one target, commas and
    all. `rndf_client._targets.channel_target` makes the channel's target of them.
    """
    if isinstance(address, str):
        parts = [address] if address.startswith(("ipv4:", "ipv6:")) else address.split(",")
    else:
        parts = list(address)
    addresses = [a.strip() for a in parts if a.strip()]
    if not addresses:
        raise ValueError(f"address: expected 'host:port' or a list of them, got {address!r}")
    return addresses
