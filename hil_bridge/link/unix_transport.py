"""Our frames over a Unix-domain ``SOCK_SEQPACKET`` socket (``link.transport = "unix"``).

One machine only. libzmq hands every message to an I/O thread on each side, four thread wake-ups
per round trip; a Unix socket has none of them, and the kernel keeps each message whole and in
order. The plant listens on ``unix://PATH`` and accepts every connection from this user's processes
(SO_PEERCRED; others are counted ``other_uid``): the session takes the one that says hello first as
the peer and counts anything from another as ``foreign``, as with ZeroMQ's ROUTER. A peer that
closes its end is gone at once, without waiting for the timeout. With ``link.busy_poll`` a node
spins on its socket instead of sleeping in the kernel: no wake-up latency, at the price of a whole
CPU per node.
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import struct
import time
from collections import Counter

from hil_bridge.core.constants import NS_PER_S
from hil_bridge.link import auth
from hil_bridge.link.base import EndpointError, PeerGone
from hil_bridge.link.codec import MAX_FRAME_BYTES
from hil_bridge.link.endpoints import UNIX_SCHEME, ensure_endpoint_free, unix_path
from hil_bridge.link.settings import LinkSection

CLOSED = "it closed the connection"
NOWAIT = socket.MSG_DONTWAIT
"""Every call that must not wait says so itself: the connections are blocking sockets whose waits
the kernel ends after one slice (SO_RCVTIMEO, SO_SNDTIMEO), so that a lockstep receive is one
``recv`` call, not a ``poll`` and a ``recv``."""
RECHECK_EVERY = 32
"""A plant blocked on its peer's connection looks at the others (new connections, anything a
stranger sent, to count and drop it) once every this many receives, and at every slice that ends
with nothing from the peer."""


class UnixTransport:
    """The plant's listener and accepted connections, or the controller's one connection."""

    def __init__(self, role: str, endpoint: str, cfg: LinkSection, slice_ns: int,
                 counters: Counter[str]) -> None:
        path = unix_path(endpoint)
        if path is None:
            raise EndpointError(f"endpoint {endpoint}: expected {UNIX_SCHEME}PATH")
        self.role, self.counters, self.slice_ns, self.busy_poll = role, counters, slice_ns, cfg.busy_poll
        self.peer: bytes | None = None
        self.path = path
        self.listener: socket.socket | None = None
        self.conns: dict[bytes, socket.socket] = {}
        """Open connections by identity (the plant's accepted ones; the controller's one, b"")."""
        self._poller = select.poll()
        """What a lockstep receive waits on: the connections and the listener, registered as they
        come and go (one poll call, not a select over lists built on every receive)."""
        self._by_fd: dict[int, tuple[bytes, socket.socket]] = {}
        self._slice_ms = max(1, -(-slice_ns // 1_000_000))
        self._slice_tv = struct.pack("ll", self._slice_ms // 1000, self._slice_ms % 1000 * 1000)
        """The wait slice as the kernel's ``struct timeval`` (SO_RCVTIMEO, SO_SNDTIMEO)."""
        self._recheck = 0
        """Receives left before the plant looks at its other connections (0: at the next)."""
        if role == "plant":
            ensure_endpoint_free(endpoint)
            listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                if os.path.exists(self.path):
                    os.unlink(self.path)  # a stale socket file (ensure_endpoint_free found no listener)
                listener.bind(self.path)
                auth.private_socket_file(self.path)  # before listen: nobody can connect until then
                listener.listen(8)
            except OSError as exc:
                listener.close()
                raise EndpointError(f"cannot bind {endpoint}: {exc.strerror}") from None
            listener.setblocking(False)
            self.listener = listener
            self._poller.register(listener, select.POLLIN)

    def _add(self, ident: bytes, conn: socket.socket) -> None:
        conn.setblocking(True)  # (Python's own timeouts would poll before every call)
        conn.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, self._slice_tv)
        conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, self._slice_tv)
        self.conns[ident] = conn
        self._by_fd[conn.fileno()] = (ident, conn)
        self._poller.register(conn, select.POLLIN)

    def _forget(self, ident: bytes) -> None:
        conn = self.conns.pop(ident)
        fd = conn.fileno()
        if fd >= 0:
            self._poller.unregister(fd)
            del self._by_fd[fd]
        conn.close()

    def _connection(self, connect: bool = True) -> socket.socket | None:
        """The socket to the peer (the controller connects on first use, while the path exists)."""
        if self.role == "plant":
            return self.conns.get(self.peer) if self.peer is not None else None
        conn = self.conns.get(b"")
        if conn is None and connect:
            conn = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                conn.connect(self.path)
            except OSError:  # the plant is not listening yet: the handshake keeps trying
                conn.close()
                return None
            uid = auth.peer_uid(conn)
            if uid != os.getuid():
                conn.close()
                raise EndpointError(f"the plant listening on {self.path} runs as uid {uid}, not as this "
                                    f"user (uid {os.getuid()}): refused")
            self._add(b"", conn)
        return conn

    def _accept(self, listener: socket.socket) -> None:
        """Take a new connection, unless it comes from another user's process (``other_uid``)."""
        with contextlib.suppress(BlockingIOError):
            conn, _ = listener.accept()
            if auth.peer_uid(conn) != os.getuid():
                self.counters["other_uid"] += 1
                conn.close()
                return
            self._add(str(conn.fileno()).encode(), conn)

    def send(self, payload: bytes, block: bool) -> bool:
        conn = self._connection()
        if conn is None:
            raise PeerGone(CLOSED)  # the plant's peer connection was closed, and forgotten
        try:
            conn.send(payload, 0 if block else NOWAIT)  # blocking: one slice at most (SO_SNDTIMEO)
            return True
        except BlockingIOError:
            return False
        except OSError as exc:
            raise PeerGone(f"its connection closed ({exc.strerror})") from None

    def answer(self, ident: bytes, payload: bytes) -> bool:
        conn = self._connection() if self.role == "controller" else self.conns.get(ident)
        try:
            if conn is None:
                return False
            conn.send(payload, NOWAIT)
        except OSError:
            return False
        return True

    def recv(self, deadline_ns: int | None) -> tuple[bytes, bytes] | None:
        """A message longer than ``MAX_FRAME_BYTES`` comes out cut at one byte more (the session
        counts it ``oversize``)."""
        peer = self._connection()
        if deadline_ns is None and peer is not None and not self.busy_poll:  # lockstep, joined
            if self.role == "plant":
                if self._recheck <= 0:
                    got = self._others()
                    if got is None or got[0] == self.peer:
                        self._recheck = RECHECK_EVERY
                    if got is not None:
                        return got  # (a stranger's: a look again at the next receive)
                self._recheck -= 1
            try:
                return self._take(self.peer or b"", peer)  # one call: it waits one slice at most
            except BlockingIOError:
                self._recheck = 0  # a slice without the peer: a look at the others next
                return None
        end = time.monotonic_ns() + self.slice_ns
        if deadline_ns is not None:
            end = min(end, deadline_ns)
        if self.role == "controller" and peer is None:  # the plant is not listening yet
            time.sleep(min(0.02, max(0.0, (end - time.monotonic_ns()) / NS_PER_S)))
            return None
        if self.busy_poll and peer is not None:
            while True:
                try:
                    return self._take(self.peer or b"", peer, NOWAIT)
                except BlockingIOError:
                    if time.monotonic_ns() >= end:
                        return None
        listener = self.listener
        while True:
            if deadline_ns is None:  # lockstep: a wait slice, to the millisecond
                ready = self._poller.poll(self._slice_ms)
            else:  # a real-time deadline, to the microsecond
                remaining = max(0.0, (end - time.monotonic_ns()) / NS_PER_S)
                fds = [c.fileno() for c in self.conns.values()]
                if listener is not None:
                    fds.append(listener.fileno())
                ready = [(fd, 0) for fd in select.select(fds, [], [], remaining)[0]]
            for fd, _ in ready:
                if listener is not None and fd == listener.fileno():
                    self._accept(listener)
                    continue
                known = self._by_fd.get(fd)
                if known is None:  # closed and forgotten earlier in this round
                    continue
                with contextlib.suppress(BlockingIOError):
                    got = self._take(*known, NOWAIT)
                    if got is not None:
                        return got
            if deadline_ns is None or time.monotonic_ns() >= end:
                return None

    def _others(self) -> tuple[bytes, bytes] | None:
        """The plant's look, without waiting, at every connection and its listener: a new
        connection accepted, the first message a stranger left returned, else the peer's."""
        listener, peer = self.listener, None
        for fd, _ in self._poller.poll(0):
            if listener is not None and fd == listener.fileno():
                self._accept(listener)
                continue
            known = self._by_fd.get(fd)
            if known is None:
                continue
            if known[0] == self.peer:
                peer = known  # (after the strangers: the peer's frame is there on most looks)
                continue
            with contextlib.suppress(BlockingIOError):
                got = self._take(*known, NOWAIT)
                if got is not None:
                    return got
        if peer is not None:
            with contextlib.suppress(BlockingIOError):
                return self._take(*peer, NOWAIT)
        return None

    def _take(self, ident: bytes, sock: socket.socket, flags: int = 0) -> tuple[bytes, bytes] | None:
        """Read one message (``flags`` 0: waiting one slice at most, SO_RCVTIMEO); a closed
        connection is forgotten, or the peer gone if it was the peer."""
        try:
            payload = sock.recv(MAX_FRAME_BYTES + 1, flags)
        except ConnectionResetError:
            payload = b""
        if payload or not _hung_up(sock):
            return ident, payload  # an empty message (not the end of the connection): undecodable
        self._forget(ident)
        if self.role == "controller" or ident == self.peer:
            raise PeerGone(CLOSED)
        return None

    def connected(self) -> bool:
        return self._connection(connect=False) is not None

    def disconnects(self) -> int:
        return 0  # a closed connection is seen when it is read (the peer's: PeerGone at once)

    def close(self, linger_ms: int) -> None:
        for ident in list(self.conns):
            self._forget(ident)
        if self.listener is not None:
            self._poller.unregister(self.listener)
            self.listener.close()
            self.listener = None
            with contextlib.suppress(OSError):
                os.unlink(self.path)


def _hung_up(sock: socket.socket) -> bool:
    """Whether the peer of a packet socket has closed it: a read of 0 bytes is either that or an
    empty message, which only the hang-up flags tell apart."""
    poller = select.poll()
    poller.register(sock, select.POLLRDHUP | select.POLLHUP)
    return any(ev & (select.POLLRDHUP | select.POLLHUP | select.POLLERR) for _, ev in poller.poll(0))
