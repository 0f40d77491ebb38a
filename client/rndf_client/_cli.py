"""What the two command-line tools share: connection flags and output helpers."""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from rndf_client._client import DistanceClient
from rndf_client._errors import RndfError
from rndf_client._options import RetryPolicy, TlsConfig

EXIT_OK, EXIT_SERVER_ERROR, EXIT_USAGE = 0, 1, 2


def add_connection_arguments(parser: argparse.ArgumentParser, *, default_attempts: int) -> None:
    """Flags that say how to reach the server; read back by `client_from_args`."""
    group = parser.add_argument_group("connection")
    group.add_argument(
        "--address",
        action="append",
        metavar="HOST:PORT",
        help="server address; repeat it or separate with commas for client-side round-robin "
        "(default: $RNDF_ADDRESS or localhost:50051)",
    )
    group.add_argument("--model", metavar="ID", help="model id (default: the server's default model)")
    group.add_argument(
        "--timeout", type=float, default=10.0, metavar="S", help="deadline per call (default 10)"
    )
    group.add_argument(
        "--attempts",
        type=int,
        default=default_attempts,
        metavar="N",
        help=f"tries per call, retrying UNAVAILABLE with backoff; at most 5 (default {default_attempts})",
    )
    group.add_argument("--token", help="bearer token (default: $RNDF_TOKEN; prefer it, argv is visible)")
    group.add_argument("--tls", action="store_true", help="use TLS (implied by the certificate flags)")
    group.add_argument("--ca-cert", metavar="PEM", help="CA bundle to trust instead of the public roots")
    group.add_argument("--client-cert", metavar="PEM", help="client certificate, for mTLS")
    group.add_argument("--client-key", metavar="PEM", help="client key, for mTLS")
    group.add_argument(
        "--tls-server-name", metavar="NAME", help="name to check the server certificate against"
    )


def client_from_args(args: argparse.Namespace) -> DistanceClient:
    """A `DistanceClient` from the flags of `add_connection_arguments`.

    Raises ValueError (bad flag values) or OSError (unreadable certificate files).
    """
    addresses = args.address or [os.environ.get("RNDF_ADDRESS", "localhost:50051")]
    tls: TlsConfig | bool | None = None
    if args.ca_cert or args.client_cert or args.client_key or args.tls_server_name:
        tls = TlsConfig.from_files(args.ca_cert, args.client_cert, args.client_key, args.tls_server_name)
    elif args.tls:
        tls = True
    return DistanceClient(
        [part for a in addresses for part in a.split(",")],
        timeout=args.timeout,
        retry=RetryPolicy(max_attempts=args.attempts),
        tls=tls,
        token=args.token or os.environ.get("RNDF_TOKEN") or None,
        model_id=args.model,
    )


def parse(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace | int:
    """Parse ``argv``; an int is the exit code when argparse stopped (``--help``, bad usage)."""
    try:
        return parser.parse_args(argv)
    except SystemExit as exc:  # argparse has printed the usage or help
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE


def report_server_error(prog: str, error: RndfError) -> int:
    print(f"{prog}: server error: {error.code.name}: {error.details}", file=sys.stderr)
    return EXIT_SERVER_ERROR


def report_usage_error(prog: str, error: Exception) -> int:
    print(f"{prog}: error: {error}", file=sys.stderr)
    return EXIT_USAGE


def jsonable(value: Any) -> Any:
    """numpy arrays and scalars as lists and numbers; non-finite floats as None (strict JSON)."""
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    return value


def jsonable_object(value: dict[str, Any]) -> dict[str, Any]:
    """`jsonable` of a dict, typed as the dict it returns."""
    converted: dict[str, Any] = jsonable(value)
    return converted


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]], indent: str = "") -> str:
    """Rows as aligned text columns: text left-aligned, numbers right-aligned."""
    cells = [list(headers)] + [[str(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    numeric = [all(_is_number(r[i]) for r in cells[1:]) and len(cells) > 1 for i in range(len(headers))]
    lines = []
    for row in cells:
        parts = [c.rjust(w) if num else c.ljust(w) for c, w, num in zip(row, widths, numeric, strict=True)]
        lines.append(indent + "  ".join(parts).rstrip())
    return "\n".join(lines)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return text in ("-", "")
    return True
