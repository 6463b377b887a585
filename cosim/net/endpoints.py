"""zenoh endpoints as a user writes them (``tcp/0.0.0.0:7447``), read without zenoh.

zenoh itself reports a malformed endpoint only when a session opens, as an internal error from
deep inside the run; :func:`endpoint_problem` says what is wrong with one before anything runs,
and :func:`is_loopback` tells the endpoints that stay on this machine. A ``tls/`` endpoint takes
its certificate files in its ``#config`` part (:func:`with_config`; cosim.net.auth.TlsFiles).
"""

from __future__ import annotations

import ipaddress
import socket

__all__ = ["HOST_PORT_PROTOCOLS", "endpoint_host", "endpoint_problem", "is_loopback", "is_tls",
           "with_config", "without_config"]

# the link protocols this tool can listen on (tls with the certificate files of --tls-cert and
# --tls-key; quic, which needs them too, is not set up); unixsock-stream takes a socket path
HOST_PORT_PROTOCOLS = ("tcp", "udp", "ws", "tls")
PATH_PROTOCOLS = ("unixsock-stream",)
_LOOPBACK_NAMES = {"localhost", "localhost.localdomain"}
_FORM = "<protocol>/<host>:<port>, e.g. tcp/0.0.0.0:7447"


def _address(endpoint: str) -> str:
    # "tcp/127.0.0.1:7447", "tcp/[::1]:0", "tcp/localhost:7447#iface=lo", "udp/...?rel=0"
    addr = endpoint.split("/", 1)[1] if "/" in endpoint else endpoint
    return addr.split("?", 1)[0].split("#", 1)[0]


def is_tls(endpoint: str) -> bool:
    return endpoint.partition("/")[0] == "tls"


def with_config(endpoint: str, config: str) -> str:
    """``endpoint#config``; an endpoint that has a ``#config`` part already is kept as is."""
    return endpoint if "#" in endpoint else f"{endpoint}#{config}"


def without_config(endpoint: str) -> str:
    """``endpoint`` without its ``#config`` part (the locator a session reports)."""
    return endpoint.split("#", 1)[0]


def endpoint_host(endpoint: str) -> str:
    """The host part of ``endpoint`` (an IPv6 address without its brackets)."""
    addr = _address(endpoint)
    if addr.startswith("["):
        return addr[1: addr.index("]")] if "]" in addr else addr[1:]
    return addr.rsplit(":", 1)[0]


def is_loopback(endpoint: str) -> bool:
    host = endpoint_host(endpoint)
    if host.lower() in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def endpoint_problem(endpoint: str) -> str | None:
    """What is wrong with ``endpoint`` as a listening endpoint, in a few words; None when it
    is well formed and its host resolves (whether the port is free shows when it opens)."""
    protocol, sep, _ = endpoint.partition("/")
    if not sep or not protocol:
        return f"must be {_FORM}"
    if protocol in PATH_PROTOCOLS:
        return None if _address(endpoint) else f"{protocol} needs a socket path"
    if protocol not in HOST_PORT_PROTOCOLS:
        known = ", ".join((*HOST_PORT_PROTOCOLS, *PATH_PROTOCOLS))
        return f"protocol {protocol!r} is not one of {known}"
    addr = _address(endpoint)
    host, colon, port = addr.rpartition(":")
    if not colon or not host or (host.startswith("[") != host.endswith("]")):
        return f"has no port; must be {_FORM}"
    if not (port.isdigit() and 0 <= int(port) <= 65535):
        return f"port {port!r} is not a number from 0 to 65535"
    try:
        socket.getaddrinfo(host.strip("[]"), int(port))
    except (socket.gaierror, UnicodeError):
        return f"host {host!r} does not resolve"
    return None
