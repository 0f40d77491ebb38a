"""A client's addresses -> the target of its one gRPC channel, and the name TLS checks.

One address is any gRPC target and is passed on as it is (``host:port``,
``dns:///rndf:50051``, ``unix:/run/rndf.sock``, ``ipv4:10.0.0.1:1,10.0.0.2:1``).
Several are each ``host:port``; their host names are resolved to IP literals once,
here, and become one ``ipv4:`` (or ``ipv6:``) target list that gRPC's round_robin
balances over. Such a list is never re-resolved: ``dns:///name:port`` is the way to
follow a name whose addresses change.
"""

from __future__ import annotations

import ipaddress
import re
import socket
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["ChannelTarget", "channel_target", "split_host_port"]

_FAMILIES = ((socket.AF_INET, "ipv4"), (socket.AF_INET6, "ipv6"))  # the gRPC scheme of each
_HOST_PORT = re.compile(r"^(?:\[(?P<v6>[^\]]+)\]|(?P<host>[^:\[\]]+)):(?P<port>\d{1,5})$")


@dataclass(frozen=True)
class ChannelTarget:
    """What the channel is opened on.

    Attributes:
        target: the channel's gRPC target.
        authority: ``grpc.default_authority`` for a target list built here (gRPC's
            default would be the whole list), e.g. ``"localhost:50051"``; None: gRPC's.
        host_name: the one host name the addresses were given with, which TLS must
            verify the servers' certificates against now that the target holds IP
            literals; None for a target passed as is, or several different hosts.
    """

    target: str
    authority: str | None = None
    host_name: str | None = None


def split_host_port(address: str) -> tuple[str, int] | None:
    """``"host:port"`` or ``"[v6]:port"`` -> (host, port); None for anything else
    (a target with a scheme, no port, a port out of range)."""
    match = _HOST_PORT.match(address)
    if match is None or not 0 < int(match["port"]) < 65536:
        return None
    return match["v6"] or match["host"], int(match["port"])


def channel_target(addresses: Sequence[str]) -> ChannelTarget:
    """The one channel target for ``addresses`` (see the module's docstring).

    Raises:
        ValueError: several addresses where one is not ``host:port``, a host name
            that does not resolve, or hosts with no address family in common.
    """
    if len(addresses) == 1:
        return ChannelTarget(addresses[0])
    parsed = []
    for address in addresses:
        host_port = split_host_port(address)
        if host_port is None:
            raise ValueError(
                f"address: several addresses must each be 'host:port', got {address!r}; "
                "pass a single target for any other scheme (dns:///name:port, unix:path, ipv4:a:p,b:p)"
            )
        parsed.append(host_port)
    resolved = [_resolve(host, port) for host, port in parsed]
    # IPv4 where every host has an IPv4 address (localhost: 127.0.0.1), else IPv6
    common = [(f, scheme) for f, scheme in _FAMILIES if all(ips[f] for ips in resolved)]
    if not common:
        raise ValueError(f"address: {list(addresses)} have no address family (IPv4, IPv6) in common")
    family, scheme = common[0]
    endpoints = [
        _endpoint(ip, port) for ips, (_, port) in zip(resolved, parsed, strict=True) for ip in ips[family]
    ]
    hosts = {host for host, _ in parsed}
    first_host, first_port = parsed[0]
    return ChannelTarget(
        target=f"{scheme}:{','.join(dict.fromkeys(endpoints))}",
        authority=_endpoint(first_host, first_port),
        host_name=first_host if len(hosts) == 1 else None,
    )


def _resolve(host: str, port: int) -> dict[int, list[str]]:
    """The IPv4 and IPv6 addresses of ``host``, by family, in the resolver's order."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise ValueError(f"address: cannot resolve {host!r}: {exc}") from exc
    found: dict[int, list[str]] = {socket.AF_INET: [], socket.AF_INET6: []}
    for family, _, _, _, sockaddr in infos:
        ip = str(sockaddr[0]).split("%")[0]  # drop an IPv6 zone index
        if family in found and ip not in found[family]:
            found[family].append(ip)
    return found


def _endpoint(host: str, port: int) -> str:
    """``host:port``, with an IPv6 literal in brackets."""
    try:
        is_v6 = ipaddress.ip_address(host).version == 6
    except ValueError:  # a name
        is_v6 = False
    return f"[{host}]:{port}" if is_v6 else f"{host}:{port}"
