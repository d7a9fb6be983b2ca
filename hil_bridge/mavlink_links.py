"""Byte links for the MAVLink path, named by pymavlink's connection strings.

- ``tcp:HOST:PORT`` (or ``tcpin:HOST:PORT``): PX4 SITL's link. The simulator side (our plant)
  listens and accepts one connection; the autopilot side connects, retrying as PX4 does.
- ``udpin:HOST:PORT``: bind and listen. The peer is whoever sends first, and answers go back to
  it, so a simulator on ``udpin`` waits for the autopilot's first datagram (its heartbeat).
- ``udpout:HOST:PORT``: send to HOST:PORT from a free local port and read the answers there.
- ``DEVICE`` or ``DEVICE,BAUD`` (``/dev/ttyACM0,921600``): a serial port, for HITL with a flight
  controller on USB or a UART. The baud rate defaults to 921600, PX4's HITL rate over USB.

UDP and serial go through pymavlink's own ``mavudp`` and ``mavserial`` (with pyserial); framing,
checks and counting stay in :class:`hil_bridge.mavlink.MavlinkCodec`. Every link reads with a
timeout (``select`` on its descriptor) so that a stop request or a silent peer is noticed.
"""

from __future__ import annotations

import select
import socket
import time
from dataclasses import dataclass
from typing import Any

from hil_bridge.link import EndpointError, Interrupted, PeerLost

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


class ByteLink:
    """A bidirectional byte stream with a receive timeout."""

    def __init__(self, fd: int, send: Any, recv: Any, close: Any) -> None:
        self._fd, self._send, self._recv, self._close = fd, send, recv, close
        self._first = b""

    def unread(self, data: bytes) -> None:
        """Hand ``data`` out again as the next read."""
        self._first = data + self._first

    def send(self, data: bytes) -> None:
        self._send(data)

    def recv(self, timeout_s: float) -> bytes | None:
        """What arrived within ``timeout_s`` (None: nothing); b"" when the peer closed."""
        if self._first:
            first, self._first = self._first, b""
            return first
        ready, _, _ = select.select([self._fd], [], [], max(timeout_s, 0.0))
        if not ready:
            return None
        data: bytes | None = self._recv()
        return data

    def close(self) -> None:
        self._close()


def _tcp(sock: socket.socket, peer: str) -> ByteLink:
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def send(data: bytes) -> None:
        try:
            sock.sendall(data)
        except OSError as exc:
            raise PeerLost(f"the {peer} closed the connection ({exc.strerror})") from None

    def recv() -> bytes:
        try:
            return sock.recv(65536)
        except OSError as exc:
            raise PeerLost(f"the {peer} closed the connection ({exc.strerror})") from None

    return ByteLink(sock.fileno(), send, recv, sock.close)


def _mavfile(address: Address) -> Any:
    from pymavlink import mavutil
    try:
        if address.kind == "serial":
            return mavutil.mavserial(address.device, baud=address.baud)
        return mavutil.mavudp(f"{address.host}:{address.port}", input=address.kind == "udpin")
    except Exception as exc:  # pyserial's SerialException, OSError from bind: say which endpoint
        raise EndpointError(f"cannot open {address}: {exc}") from None


def _wrap(f: Any, address: Address, peer: str) -> ByteLink:
    def recv() -> bytes | None:
        try:
            data = f.recv(65536)
        except Exception as exc:  # pyserial: "device reports readiness to read but returned no data"
            raise PeerLost(f"the {peer} is gone from {address} ({exc})") from None
        if data:
            return bytes(data)
        # UDP: a datagram that was refused or not for us; serial: the device hung up.
        return None if address.kind != "serial" else b""

    return ByteLink(f.fd, lambda data: f.write(data), recv, f.close)


def open_link(endpoint: str, side: str, connect_timeout_s: float, stop: Any) -> ByteLink:
    """The link of ``side`` ("simulator": our plant; "autopilot": our controller, or PX4).

    TCP: the simulator listens, the autopilot connects. UDP on ``udpin``: the link is up with
    the peer's first datagram. Serial and ``udpout``: up at once. Gives up (PeerLost) after
    ``connect_timeout_s``, and stops (Interrupted) when ``stop.set`` is raised.
    """
    address = parse_address(endpoint)
    give_up = time.monotonic() + connect_timeout_s
    peer = "autopilot" if side == "simulator" else "simulator"

    def check(waiting_for: str) -> None:
        if stop.set:
            raise Interrupted(f"interrupted before the {waiting_for}")
        if time.monotonic() > give_up:
            raise PeerLost(f"no {waiting_for} on {endpoint} within {connect_timeout_s:g} s")

    if address.kind == "tcp" and side == "simulator":
        server = socket.socket()
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            server.bind((address.host, address.port))
        except OSError as exc:
            raise EndpointError(f"cannot listen on {endpoint}: {exc.strerror}") from None
        server.listen(1)
        server.settimeout(0.2)
        try:
            while True:
                check(f"{peer} connected")
                try:
                    conn, _ = server.accept()
                    return _tcp(conn, peer)
                except TimeoutError:
                    continue
        finally:
            server.close()
    if address.kind == "tcp":
        target = (address.host if address.host != "0.0.0.0" else "127.0.0.1", address.port)
        while True:  # PX4 retries its connection too
            try:
                return _tcp(socket.create_connection(target, timeout=1.0), peer)
            except OSError:
                check(f"{peer} listening")
                time.sleep(0.05)
    f = _mavfile(address)
    link = _wrap(f, address, peer)
    if address.kind != "udpin":
        return link
    try:
        while True:  # the first datagram names the peer that answers go to
            check(f"{peer} sent anything")
            data = link.recv(0.2)
            if data:
                link.unread(data)
                return link
    except BaseException:
        f.close()
        raise
