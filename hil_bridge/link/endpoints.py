"""One endpoint grammar for every transport, and the check that an endpoint is free.

- ``zmq``: ``ipc://PATH`` or ``tcp://HOST:PORT``;
- ``unix``: ``unix://PATH`` (a packet socket);
- ``mavlink``: pymavlink's connection strings, :data:`GRAMMAR`;
- ``ardupilot``: ``udpin:HOST:PORT`` (ArduPilot's JSON backend sends to it).
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass

from hil_bridge.link.base import EndpointError

UNIX_SCHEME = "unix://"

GRAMMAR = ("tcp:HOST:PORT, tcpin:HOST:PORT, udpin:HOST:PORT, udpout:HOST:PORT, or a serial device "
           "DEVICE[,BAUD] such as /dev/ttyACM0,921600")
DEFAULT_BAUD = 921600


@dataclass(frozen=True)
class Address:
    kind: str
    """``tcp``, ``udpin``, ``udpout`` or ``serial``."""
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def parse_address(endpoint: str) -> Address:
    """An endpoint string in pymavlink's grammar; EndpointError naming the grammar otherwise."""
    kind, sep, rest = endpoint.partition(":")
    if sep and kind in ("tcp", "tcpin", "udpin", "udpout"):
        host, _, port = rest.rpartition(":")
        if not port.isdigit() or not 0 < int(port) < 65536:
            raise EndpointError(f"endpoint {endpoint}: expected {kind}:HOST:PORT with a port in 1-65535")
        return Address("tcp" if kind.startswith("tcp") else kind, host or "0.0.0.0", int(port))
    if endpoint.startswith("/") or endpoint.upper().startswith("COM"):
        device, _, baud = endpoint.partition(",")
        if baud and not baud.isdigit():
            raise EndpointError(f"endpoint {endpoint}: expected DEVICE,BAUD with a whole baud rate")
        return Address("serial", device=device, baud=int(baud) if baud else DEFAULT_BAUD)
    raise EndpointError(f"endpoint {endpoint}: expected {GRAMMAR}")


def peer_endpoint(endpoint: str) -> str:
    """The endpoint the other node of ``hil run`` takes on one machine: the same TCP address,
    the other end of a UDP pair. A serial port joins two machines, so it has none here."""
    a = parse_address(endpoint)
    host = "127.0.0.1" if a.host in ("0.0.0.0", "") else a.host
    if a.kind == "udpin":
        return f"udpout:{host}:{a.port}"
    if a.kind == "udpout":
        return f"udpin:{host}:{a.port}"
    if a.kind == "serial":
        raise EndpointError(f"endpoint {endpoint}: a serial port joins two machines; start "
                            "`hil plant` and `hil controller` (or PX4) on either end instead of `hil run`")
    return endpoint


def tcp_parts(endpoint: str) -> tuple[str, str] | None:
    """(host, port) as written in a ``tcp://HOST:PORT`` endpoint (either may be empty or not a
    number: the callers judge), or None for another scheme."""
    if not endpoint.startswith("tcp://"):
        return None
    host, _, port = endpoint[len("tcp://"):].rpartition(":")
    return host, port


def unix_path(endpoint: str) -> str | None:
    """The socket file of a ``unix://PATH`` endpoint, or None if it is not one."""
    if not endpoint.startswith(UNIX_SCHEME):
        return None
    return endpoint[len(UNIX_SCHEME):] or None


def endpoint_problem(transport: str, endpoint: str) -> str | None:
    """What ``endpoint`` should look like for ``transport``, or None if it does.

    zmq: ``ipc://PATH`` or ``tcp://HOST:PORT``; unix: ``unix://PATH``; mavlink: pymavlink's
    strings (:data:`hil_bridge.link.mavlink_transport.GRAMMAR`). Only the form is checked here; whether
    the address can be bound is found out when a node starts (exit 5)."""
    if transport == "mavlink":
        try:
            parse_address(endpoint)
        except EndpointError:
            return GRAMMAR
        return None
    if transport == "ardupilot":
        try:
            kind = parse_address(endpoint).kind
        except EndpointError:
            kind = ""
        return None if kind == "udpin" else 'udpin:HOST:PORT (a port in 1-65535) for transport = "ardupilot"'

    if transport == "unix":
        return None if unix_path(endpoint) else 'unix://PATH for transport = "unix"'
    if endpoint.startswith("ipc://") and len(endpoint) > len("ipc://"):
        return None
    tcp = tcp_parts(endpoint)
    if tcp is not None and tcp[0] and tcp[1].isdigit() and 0 < int(tcp[1]) < 65536:
        return None
    return 'ipc://PATH or tcp://HOST:PORT (a port in 1-65535) for transport = "zmq"'


def ensure_endpoint_free(endpoint: str) -> None:
    """Refuse an endpoint another live process listens on.

    An ``ipc://`` or ``unix://`` path is probed with a connect, since libzmq (or our unlink of a
    stale file) would silently take it over; a ``tcp://`` address is tried with a bind of a plain
    socket.
    """
    tcp = tcp_parts(endpoint)
    if tcp is not None:
        host, port = tcp
        if not port.isdigit():
            raise EndpointError(f"endpoint {endpoint}: expected tcp://HOST:PORT")
        host = "0.0.0.0" if host in ("*", "") else host.strip("[]")
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as libzmq does
            try:
                probe.bind((host, int(port)))
            except OSError as exc:
                raise EndpointError(f"endpoint {endpoint} cannot be bound: {exc.strerror}") from None
        return
    scheme = next((p for p in ("ipc://", "unix://") if endpoint.startswith(p)), None)
    if scheme is None:
        return
    path = endpoint[len(scheme):]
    if not os.path.exists(path):
        return
    # libzmq's ipc:// listens on a stream socket, the unix transport on a packet socket
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM if scheme == "ipc://" else socket.SOCK_SEQPACKET)
    try:
        probe.connect(path)
    except OSError:
        return  # a stale socket file: libzmq replaces it
    finally:
        probe.close()
    raise EndpointError(f"endpoint {endpoint} is in use by another process; "
                        "choose another with --endpoint or link.endpoint")
