"""Our frames over ZeroMQ: one machine (``ipc://``) or two (``tcp://``, with CURVE off loopback).

The plant binds a ROUTER socket (like a simulator that listens); the controller connects a DEALER.
A ROUTER lets the plant see who sent each message, so that the session keeps one peer and counts
everything else as ``foreign``.
"""

from __future__ import annotations

import select
import time
from collections import Counter

import zmq

from hil_bridge.core.constants import NS_PER_S
from hil_bridge.link import auth
from hil_bridge.link.base import WAIT_SLICE_S, EndpointError, PeerGone
from hil_bridge.link.endpoints import ensure_endpoint_free
from hil_bridge.link.settings import LinkSection

MAX_WIRE_BYTES = 16 * 1024 * 1024
"""What libzmq itself accepts in one message (ZMQ_MAXMSGSIZE): a bound on the memory one message
can claim. Messages between the codec's ``MAX_FRAME_BYTES`` and this are read and counted
``oversize``; a sender of anything larger has its connection cut by libzmq, which the plant
counts ``disconnected`` (a socket monitor's disconnect events)."""

_SEND, _RECV, _GET = zmq.backend.Socket.send, zmq.backend.Socket.recv, zmq.backend.Socket.get
"""pyzmq's compiled socket methods, called as functions on the tick path (its Python ``Socket``
subclass wraps ``send`` in a Python method with keyword arguments)."""
_SNDMORE, _NOBLOCK, _RCVMORE = int(zmq.SNDMORE), int(zmq.NOBLOCK), int(zmq.RCVMORE)
"""The flags as plain ints: or-ing pyzmq's enum members builds a new enum member each time."""


class ZmqTransport:
    """A ROUTER (the plant) or a DEALER (the controller), every wait one slice at most."""

    def __init__(self, role: str, endpoint: str, cfg: LinkSection, slice_ns: int,
                 counters: Counter[str]) -> None:
        self.role = role
        self.peer: bytes | None = None
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.ROUTER if role == "plant" else zmq.DEALER)
        self.monitor: zmq.Socket[bytes] | None = None
        """The plant's socket monitor (its disconnect events)."""
        slice_ms = max(1, slice_ns // 1_000_000)
        self.sock.setsockopt(zmq.LINGER, 500)
        self.sock.setsockopt(zmq.MAXMSGSIZE, MAX_WIRE_BYTES)
        self.sock.setsockopt(zmq.RCVTIMEO, slice_ms)
        self.sock.setsockopt(zmq.SNDTIMEO, slice_ms)
        try:
            problem = auth.endpoint_problem(cfg, endpoint)
            if problem is not None:
                raise EndpointError(f"endpoint {endpoint}: {problem}")
            self.gate = auth.apply_curve(self.sock, self.ctx, role, cfg, endpoint, counters)
            """The plant's ZAP handler with CURVE (kept alive as long as the socket), or None."""
            if role == "plant":
                self.sock.setsockopt(zmq.ROUTER_MANDATORY, 1)
                ensure_endpoint_free(endpoint)
                self.monitor = self.sock.get_monitor_socket(zmq.EVENT_DISCONNECTED)
                self.sock.bind(endpoint)
                if endpoint.startswith("ipc://"):
                    auth.private_socket_file(endpoint[len("ipc://"):])
            else:
                self.sock.connect(endpoint)
        except auth.KeyProblem as exc:
            self.close(linger_ms=0)
            raise EndpointError(str(exc)) from None
        except zmq.ZMQError as exc:
            self.close(linger_ms=0)
            verb = "bind" if role == "plant" else "connect"
            raise EndpointError(f"cannot {verb} {endpoint}: {exc.strerror}") from None
        except EndpointError:
            self.close(linger_ms=0)
            raise
        self._fd: int = int(self.sock.getsockopt(zmq.FD))

    def send(self, payload: bytes, block: bool) -> bool:
        sock, peer = self.sock, self.peer
        flags = 0 if block else _NOBLOCK
        try:
            # Plain sends with SNDMORE, straight to pyzmq's compiled method: its *_multipart
            # helpers cost ~4 us more per message, and even its Python-level send() and the
            # flags' enum arithmetic show in a lockstep tick. A ROUTER takes or refuses a message
            # at its first part, so nothing half-sent stays.
            if peer is not None:
                _SEND(sock, peer, _SNDMORE | flags)
            _SEND(sock, payload, flags)
        except zmq.Again:
            return False
        except zmq.ZMQError as exc:
            raise PeerGone(f"its connection closed ({exc.strerror})") from None
        return True

    def answer(self, ident: bytes, payload: bytes) -> bool:
        # Never blocks: a DEALER whose connection libzmq gave up (a CURVE key the plant refused, a
        # plain client at a CURVE plant) has nowhere to queue its hello, and would wait forever.
        try:
            if self.role == "plant":
                self.sock.send(ident, zmq.SNDMORE | zmq.NOBLOCK)
            self.sock.send(payload, zmq.NOBLOCK)
        except zmq.ZMQError:
            return False
        return True

    def recv(self, deadline_ns: int | None) -> tuple[bytes, bytes] | None:
        """Without a deadline this blocks for one wait slice at most (RCVTIMEO); with one it waits
        on the socket's file descriptor with microsecond resolution (real-time mode)."""
        sock = self.sock
        if deadline_ns is not None:
            while not (int(sock.getsockopt(zmq.EVENTS)) & zmq.POLLIN):
                remaining = (deadline_ns - time.monotonic_ns()) / NS_PER_S
                if remaining <= 0:
                    return None
                select.select([self._fd], [], [], min(remaining, WAIT_SLICE_S))
        try:
            # A ROUTER delivers the sender's identity, then its parts. The last part is taken as
            # a zmq.Frame for its ``more`` flag: cheaper than a getsockopt(RCVMORE), which pyzmq
            # maps through an enum lookup in Python on every call.
            ident = _RECV(sock) if self.role == "plant" else b""
            part: zmq.Frame = _RECV(sock, 0, False)
        except zmq.Again:
            return None
        if part.more:  # our peers send one part; anything else is someone else's protocol
            while _GET(sock, _RCVMORE):
                _RECV(sock)
            return ident, b""
        return ident, part.bytes

    def connected(self) -> bool:
        return self.peer is not None or self.role == "controller"

    def disconnects(self) -> int:
        n = 0
        while self.monitor is not None and self.monitor.poll(0):
            self.monitor.recv_multipart()
            n += 1
        return n

    def close(self, linger_ms: int) -> None:
        if self.monitor is not None:
            self.sock.disable_monitor()
            self.monitor.close(linger=0)
            self.monitor = None
        self.sock.close(linger=linger_ms)
        self.ctx.term()
