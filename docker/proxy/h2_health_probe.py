"""The bytes of HAProxy's gRPC health check in docker/proxy/haproxy.cfg (its tcp-check).

HAProxy 2.6's http-check cannot send a body holding NUL bytes, and a gRPC request's body is
a length-prefixed message (an empty grpc.health.v1.HealthCheckRequest is 00 00000000), so the
check speaks HTTP/2 itself: the client preface, an empty SETTINGS frame, a HEADERS frame for
POST /grpc.health.v1.Health/Check (HPACK literals, no Huffman coding), and a DATA frame with
the empty request that ends the stream. The server's answer is SERVING only if its DATA frame
carries 00 00000002 0801 (field 1, status = 1); NOT_SERVING (0802), an error or no answer
fails the check.

    python docker/proxy/h2_health_probe.py             # the request's hex, for tcp-check send-binary
    python docker/proxy/h2_health_probe.py HOST:PORT   # send it and print the server's status
"""

from __future__ import annotations

import socket
import struct
import sys

SERVING_REPLY = bytes.fromhex("00000000020801")  # gRPC frame of HealthCheckResponse{status: SERVING}
NOT_SERVING_REPLY = bytes.fromhex("00000000020802")

_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
_SETTINGS, _HEADERS, _DATA = 4, 1, 0
_END_STREAM, _END_HEADERS = 0x1, 0x4


def frame(kind: int, flags: int, stream: int, payload: bytes) -> bytes:
    """One HTTP/2 frame: 24-bit length, type, flags, 31-bit stream id, payload."""
    return struct.pack(">I", len(payload))[1:] + bytes([kind, flags]) + struct.pack(">I", stream) + payload


def _literal(value: bytes) -> bytes:
    """An HPACK string literal without Huffman coding (values under 127 bytes)."""
    assert len(value) < 127
    return bytes([len(value)]) + value


def health_request(authority: bytes = b"localhost") -> bytes:
    """The whole client side of one health check on a fresh connection."""
    headers = (
        b"\x83"  # :method POST (static table 3)
        + b"\x86"  # :scheme http (static table 6)
        + b"\x44" + _literal(b"/grpc.health.v1.Health/Check")  # :path, literal with indexing (name 4)
        + b"\x01" + _literal(authority)  # :authority, literal without indexing (name 1); gRPC needs it
        + b"\x5f" + _literal(b"application/grpc")  # content-type (name 31)
        + b"\x00" + _literal(b"te") + _literal(b"trailers")  # a new name, without indexing
    )
    return (_PREFACE + frame(_SETTINGS, 0, 0, b"") + frame(_HEADERS, _END_HEADERS, 1, headers)
            + frame(_DATA, _END_STREAM, 1, b"\0" * 5))


def probe(address: str, timeout_s: float = 2.0) -> str:
    """SERVING, NOT_SERVING or UNKNOWN: what the server at ``address`` answers to the check."""
    host, port = address.rsplit(":", 1)
    received = b""
    with socket.create_connection((host, int(port)), timeout=timeout_s) as sock:
        sock.sendall(health_request())
        try:
            while SERVING_REPLY not in received and NOT_SERVING_REPLY not in received:
                chunk = sock.recv(65536)
                if not chunk:
                    break
                received += chunk
        except TimeoutError:
            pass
    if SERVING_REPLY in received:
        return "SERVING"
    return "NOT_SERVING" if NOT_SERVING_REPLY in received else "UNKNOWN"


if __name__ == "__main__":
    if len(sys.argv) > 1:
        print(probe(sys.argv[1]))
    else:
        print(health_request().hex())
