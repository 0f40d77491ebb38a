"""A free TCP port on loopback, for a server started on it next (tests, the benchmark)."""

from __future__ import annotations

import socket

__all__ = ["free_port"]


def free_port() -> int:
    """A port on 127.0.0.1 that nobody listens on now (the OS picks it; a race with another
    process binding it before the caller does is possible, and harmless in tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])
