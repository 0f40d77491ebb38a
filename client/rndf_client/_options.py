"""Connection settings: retries, TLS, keepalive, and the gRPC channel arguments they become."""

from __future__ import annotations

import json
import random
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc

__all__ = ["DEFAULT_MAX_MESSAGE_BYTES", "Keepalive", "RetryPolicy", "TlsConfig", "parse_addresses"]

DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # matches the server's limit; gRPC's own default is 4 MiB

# Round-robin over every address a target resolves to (e.g. a Kubernetes headless
# Service behind `dns:///rndf:50051`) instead of gRPC's default pick_first.
_SERVICE_CONFIG = json.dumps({"loadBalancingConfig": [{"round_robin": {}}]})


@dataclass(frozen=True)
class RetryPolicy:
    """Retries of a unary call that failed with UNAVAILABLE (and only that code).

    The wait before retry n (n = 1, 2, ...) is drawn uniformly from
    ``[0, min(initial_backoff_s * backoff_multiplier**(n-1), max_backoff_s)]``
    ("full jitter", as in gRPC's own retry design, gRFC A6), so that many
    clients that lost the same server do not come back in lock step. Retries
    never outlive the call's deadline, and with several addresses each retry
    goes to the next one. Streams are not retried.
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
) -> list[tuple[str, Any]]:
    """The gRPC channel arguments for these settings; ``extra`` comes last and wins."""
    options: list[tuple[str, Any]] = [
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.service_config", _SERVICE_CONFIG),
    ]
    if keepalive is not None:
        options += keepalive.channel_options()
    if tls is not None and tls.server_name:
        options.append(("grpc.ssl_target_name_override", tls.server_name))
    options += list(extra)
    return options


def parse_addresses(address: str | Sequence[str]) -> list[str]:
    """``"a:1,b:2"`` or ``["a:1", "b:2"]`` -> ``["a:1", "b:2"]``; at least one, no blanks.

    Each entry is any gRPC target: ``host:port``, ``dns:///host:port``,
    ``unix:/path``, or ``ipv4:10.0.0.1:50051,10.0.0.2:50051`` (a string that
    starts with ``ipv4:`` or ``ipv6:`` is one target, commas and all: one
    channel that gRPC itself balances round-robin).
    """
    if isinstance(address, str):
        parts = [address] if address.startswith(("ipv4:", "ipv6:")) else address.split(",")
    else:
        parts = list(address)
    addresses = [a.strip() for a in parts if a.strip()]
    if not addresses:
        raise ValueError(f"address: expected 'host:port' or a list of them, got {address!r}")
    return addresses
