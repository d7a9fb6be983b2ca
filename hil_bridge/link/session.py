"""One end of our link between plant and controller: the handshake and the supervision, over one
transport interface (:class:`hil_bridge.link.base.Transport`): ZeroMQ or a Unix-domain socket.

After the handshake the plant keeps one peer and counts everything else as ``foreign``. Every
message that cannot be used is counted by reason and dropped.
"""

from __future__ import annotations

import contextlib
import time
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any

from hil_bridge.core.constants import NS_PER_S, SCHEMA_VERSION
from hil_bridge.core.signals import SignalTable
from hil_bridge.link import auth
from hil_bridge.link.base import (
    WAIT_SLICE_S,
    HandshakeError,
    Interrupted,
    LinkError,
    PeerCompleted,
    PeerGone,
    PeerLost,
    PeerStopped,
    Transport,
)
from hil_bridge.link.codec import MAX_FRAME_BYTES, Codec, Frame, FrameError, control
from hil_bridge.link.settings import LinkSection
from hil_bridge.link.unix_transport import UnixTransport
from hil_bridge.link.zmq_transport import ZmqTransport

TRANSPORTS: dict[str, Callable[..., Transport]] = {"zmq": ZmqTransport, "unix": UnixTransport}
"""``link.transport`` -> the transport our frames go over (MAVLink has its own loops)."""


def first_difference(mine: Any, theirs: Any, prefix: str = "") -> str | None:
    """The first key at which two plain config trees differ, as ``key: here X, peer Y``."""
    if isinstance(mine, dict) and isinstance(theirs, dict):
        for key in sorted(set(mine) | set(theirs), key=repr):  # a peer's keys may be bytes
            d = first_difference(mine.get(key), theirs.get(key), f"{prefix}{key}.")
            if d:
                return d
        return None
    if mine != theirs:
        return f"{prefix.rstrip('.')} is {mine!r} here but {theirs!r} at the peer"
    return None


class Link:
    """One end of our link, over the transport ``cfg.transport`` names.

    Sends and receives never wait longer than :data:`WAIT_SLICE_S` at a time, so a stop request,
    a silent peer (``timeout_s``, for sends as for receives) and the heartbeat are all looked at
    in between. With ``realtime`` a data frame the peer's buffer cannot take is dropped and
    counted (``send_full``) rather than waited for: the tick must not stall; in lockstep a send
    waits until the peer takes it, or ``timeout_s``.
    """

    def __init__(self, role: str, endpoint: str, cfg: LinkSection, rx: SignalTable,
                 tx: SignalTable, stop: Callable[[], bool] = lambda: False, realtime: bool = False) -> None:
        self.role, self.endpoint, self.cfg, self.stop = role, endpoint, cfg, stop
        self.realtime = realtime
        self.rx_table, self.tx_table = rx, tx
        self.rx, self.tx = Codec(len(rx)), Codec(len(tx))
        self.counters: Counter[str] = Counter()
        self.joined = False
        """True once the handshake is done (from then on, heartbeats when idle)."""
        self.heard = False
        """True once anything decodable came from the peer's side (a controller that never heard
        its plant has nobody to deliver a last bye to, and closes without lingering)."""
        self.peer_ended: int | None = None
        """The tick count of the peer's ``end`` message, once it came (the end-of-run agreement)."""
        self._slice_ns = int(min(cfg.heartbeat_s, WAIT_SLICE_S) * NS_PER_S)
        self.transport: Transport = TRANSPORTS[cfg.transport](role, endpoint, cfg, self._slice_ns,
                                                               self.counters)
        self.last_rx_ns = time.monotonic_ns()
        self.last_tx_ns = self.last_rx_ns

    @property
    def peer(self) -> bytes | None:
        """The plant's side: the identity of the controller it shook hands with (ZeroMQ's ROUTER
        identity, or the unix transport's connection)."""
        return self.transport.peer

    @peer.setter
    def peer(self, ident: bytes | None) -> None:
        self.transport.peer = ident

    # -- sending ---------------------------------------------------------------------------
    def _send(self, payload: bytes, wait: bool) -> None:
        """Send one message. ``wait``: until the peer takes it (``timeout_s`` at most, then
        PeerLost); otherwise a message the peer's buffer cannot take now is dropped and counted."""
        since = 0
        while True:
            try:
                if self.transport.send(payload, wait):
                    break
            except PeerGone as gone:
                raise self._gone(gone) from None
            if not wait:
                self.counters["send_full"] += 1  # the peer is not reading: dropped, never waited for
                return
            since = since or time.monotonic_ns()
            self._waiting_since(since, "took no message")
        self.last_tx_ns = time.monotonic_ns()

    def _gone(self, gone: PeerGone) -> PeerLost:
        return PeerLost(f"the {self.peer_role} is gone: {gone.why}")

    def _waiting_since(self, since_ns: int, what: str) -> None:
        """Between slices of a send the peer does not take: stop request, then the timeout."""
        if self.stop():
            raise Interrupted("interrupted (SIGINT/SIGTERM)")
        if time.monotonic_ns() - since_ns > self.cfg.timeout_s * NS_PER_S:
            raise PeerLost(f"the {self.peer_role} {what} for {self.cfg.timeout_s:g} s")

    def send(self, tick: int, due: int, values: list[float], echo_ns: int = 0) -> int:
        """Send one data frame; returns its send time (monotonic ns). The usual case, a peer that
        takes the frame at once, costs one transport call and one clock reading; anything else
        goes the way of :meth:`_send`."""
        now = time.monotonic_ns()
        payload = self.tx.encode(tick, due, now, echo_ns, values)
        wait = not self.realtime
        try:
            taken = self.transport.send(payload, wait)
        except PeerGone as gone:
            raise self._gone(gone) from None
        if taken:
            self.last_tx_ns = now
        elif wait:
            self._send(payload, wait)
        else:
            self.counters["send_full"] += 1  # as in _send: dropped, never waited for
        return now

    def send_control(self, kind: str, wait: bool = False, **fields: Any) -> None:
        """A control message; by default dropped if the peer cannot take it now (a heartbeat, a
        repeated hello, a bye to a peer that may be gone)."""
        self._send(control(kind, **fields), wait)

    @property
    def peer_role(self) -> str:
        return "controller" if self.role == "plant" else "plant"

    # -- receiving -------------------------------------------------------------------------
    def _recv_raw(self, deadline_ns: int | None) -> tuple[bytes, bytes] | None:
        """One raw message (identity, payload), or None when this wait slice (or ``deadline_ns``)
        ends first; the transport's closed connection is the peer lost."""
        try:
            return self.transport.recv(deadline_ns)
        except PeerGone as gone:
            raise self._gone(gone) from None

    def receive(self, deadline_ns: int | None = None) -> Frame | dict[str, Any] | None:
        """The next usable message from the peer, or None if the wait slice ended first."""
        try:
            got = self.transport.recv(deadline_ns)  # _recv_raw, one call less on every message
        except PeerGone as gone:
            raise self._gone(gone) from None
        if got is None:
            return None
        ident, payload = got
        if len(payload) > MAX_FRAME_BYTES:
            self.counters["oversize"] += 1
            return None
        try:
            msg = self.rx.decode(payload)
        except FrameError as exc:
            self.counters[exc.reason] += 1
            return None
        if self.role == "plant":
            peer = self.transport.peer
            if peer is not None and ident != peer:
                self.counters["foreign"] += 1
                return None
        self.last_rx_ns = time.monotonic_ns()
        return msg

    def _idle(self) -> None:
        """Between wait slices: heartbeat, peer timeout, interruption."""
        if self.stop():
            raise Interrupted("interrupted (SIGINT/SIGTERM)")
        now = time.monotonic_ns()
        if now - self.last_rx_ns > self.cfg.timeout_s * NS_PER_S:
            raise PeerLost(f"no message from the {self.peer_role} for {self.cfg.timeout_s:g} s")
        if self.joined and now - self.last_tx_ns > self.cfg.heartbeat_s * NS_PER_S:
            self.send_control("heartbeat")

    def hold(self) -> None:
        """One wait slice of a loop held between ticks (a paused lockstep clock): the peer's
        heartbeats and ours, its timeout and the stop request, as any wait looks at them."""
        msg = self.receive(time.monotonic_ns() + self._slice_ns)
        if msg is None:
            self._idle()
        elif isinstance(msg, dict):
            self._control(msg)
        else:
            self.counters["early"] += 1

    def _control(self, msg: Mapping[str, Any]) -> None:
        kind = msg["type"]
        if kind == "bye":
            raise PeerStopped(f"the {self.peer_role} stopped: {msg.get('reason', 'no reason given')}")
        if kind == "end" and type(msg.get("ticks")) is int:
            self.peer_ended = int(msg["ticks"])
            if self.role == "controller":
                raise PeerCompleted(self.peer_ended)
            return
        if kind not in ("heartbeat", "hello", "welcome"):  # repeated handshake lines are harmless
            self.counters["unexpected"] += 1

    def wait_data(self, tick: int, deadline_ns: int | None = None, newest: bool = False) -> Frame | None:
        """The data frame of ``tick``; None if ``deadline_ns`` passes first (realtime mode).

        Older frames are counted as ``stale``, newer ones as ``early``, and dropped. With
        ``newest`` (a real-time controller) any frame from ``tick`` on is taken, and then the
        newest of those already waiting: a frame the peer could not send, or ticks this node
        fell behind by, are jumped over and counted ``skipped``, so that it answers the present.
        A controller learns here that the plant has ended the run (:class:`PeerCompleted`); the
        ticks from ``tick`` to the end, never answered, count as ``skipped`` too.
        """
        receive = self.receive
        try:
            while True:
                msg = receive(deadline_ns)
                if isinstance(msg, Frame):
                    if msg.tick == tick and not newest:
                        return msg
                    if newest and msg.tick >= tick:
                        return self._newest(msg, tick)
                    self.counters["stale" if msg.tick < tick else "early"] += 1
                elif msg is None:
                    self._idle()
                    if deadline_ns is not None and time.monotonic_ns() >= deadline_ns:
                        return None
                else:
                    self._control(msg)
        except PeerCompleted as end:
            self.counters["skipped"] += max(0, end.ticks - tick)
            raise

    def _newest(self, frame: Frame, tick: int) -> Frame:
        """``frame``, or the newest data frame already waiting behind it."""
        while True:
            msg = self.receive(time.monotonic_ns())  # only what is there now
            if msg is None:
                break
            if isinstance(msg, dict):
                self._control(msg)
            elif msg.tick > frame.tick:
                frame = msg
            else:
                self.counters["stale"] += 1
        if frame.tick > tick:
            self.counters["skipped"] += frame.tick - tick
        return frame

    # -- the end of a run ------------------------------------------------------------------
    def finish(self, ticks: int) -> bool:
        """Agree the end of a completed run with the peer; True if the peer confirmed it.

        The plant, having run all its ticks, says ``end`` and waits for the controller's
        ``end`` (``timeout_s`` at most; answers still in flight are counted ``after_end``). The
        controller, having answered all its ticks or been told of the end, answers ``end``.
        Neither closes its socket before then, so a lagging peer never writes to a closed one.
        The plant's run is complete whatever the controller does now (False: it did not
        confirm); a controller whose plant never says ``end`` loses it (PeerLost) as in a run.
        """
        try:
            return self._agree_end(ticks)
        except (PeerLost, PeerStopped):
            if self.role == "plant":
                return False  # the controller left, fell silent or stopped before it confirmed
            raise

    def _agree_end(self, ticks: int) -> bool:
        if self.role == "plant":
            self._count_disconnects()
            self.send_control("end", wait=True, ticks=ticks)
        while self.peer_ended is None:
            msg = self.receive()
            if msg is None:
                self._idle()
            elif isinstance(msg, dict):
                with contextlib.suppress(PeerCompleted):
                    self._control(msg)
            else:
                self.counters["after_end" if self.role == "plant" else "stale"] += 1
        if self.role == "controller":
            self.send_control("end", wait=True, ticks=ticks)
        return True

    # -- handshake ---------------------------------------------------------------------------
    def _info(self, config: Mapping[str, Any], config_hash: str) -> dict[str, Any]:
        return {"role": self.role, "sends": self.tx_table.to_wire(),
                "expects": self.rx_table.to_wire(), "config_hash": config_hash, "config": config}

    def _mismatch(self, info: Mapping[str, Any], config: Mapping[str, Any], config_hash: str) -> str | None:
        if info.get("role") != self.peer_role:
            return f"the peer is a {info.get('role')!r}, expected a {self.peer_role}"
        diff = self.rx_table.difference(info.get("sends"))
        if diff:
            return f"what the {self.peer_role} sends does not match what the {self.role} expects: {diff}"
        diff = self.tx_table.difference(info.get("expects"))
        if diff:
            return f"what the {self.role} sends does not match what the {self.peer_role} expects: {diff}"
        if info.get("config_hash") != config_hash:
            d = first_difference(dict(config), info.get("config"))
            return f"the configurations differ: {d or 'hash ' + str(info.get('config_hash'))}"
        return None

    def handshake(self, config: Mapping[str, Any], config_hash: str) -> None:
        """Exchange role, schema, signal tables and config; raise HandshakeError on a mismatch."""
        give_up = time.monotonic_ns() + int(self.cfg.connect_timeout_s * NS_PER_S)
        mine = self._info(config, config_hash)
        guard = auth.Guard(self.role, auth.run_secret())
        # Whether a hello that gets this far comes from a proven peer (the run secret, or a CURVE
        # key on the allow-list): only then does a configuration mismatch stop the plant at once.
        authenticated = guard.secret is not None or auth.uses_curve(self.cfg, self.role, self.endpoint)
        refused: str | None = None
        next_hello = 0
        while time.monotonic_ns() < give_up:
            if self.stop():
                raise Interrupted("interrupted during the handshake")
            if self.role == "controller" and time.monotonic_ns() >= next_hello:
                self._hello({**mine, **guard.hello_fields()})
                next_hello = time.monotonic_ns() + int(self.cfg.heartbeat_s * NS_PER_S)
            got = self._recv_raw(None)
            if got is None:
                continue
            ident, payload = got
            try:
                msg = self.rx.decode(payload)
            except FrameError as exc:
                self.counters[exc.reason] += 1
                if exc.reason == "schema" and self.role == "controller":  # the plant's answer
                    raise HandshakeError(f"the peer speaks another schema version ({exc}); "
                                         f"this end speaks {SCHEMA_VERSION}") from None
                continue
            if not isinstance(msg, dict):
                self.counters["early"] += 1
                continue
            self.heard = True
            kind = msg["type"]
            if self.role == "plant" and kind == "hello":
                answer = guard.hello(ident, msg)
                if answer is not None:  # not authenticated: answered, and the wait goes on
                    if answer[0] == "reject":
                        self.counters["unauthenticated"] += 1
                    self._answer(ident, *answer)
                    continue
                problem = self._mismatch(msg, config, config_hash)
                if problem and not authenticated:
                    # Anyone may have sent it: refuse that sender, naming the difference, and
                    # wait on for a controller whose configuration agrees.
                    self.counters["rejected"] += 1
                    refused = problem
                    self._answer(ident, "reject", {"reason": problem})
                    continue
                self.peer = ident
                if problem:
                    self.send_control("reject", reason=problem)
                    raise HandshakeError(problem)
                self.send_control("welcome", **mine, **guard.welcome_fields(ident))
                self.joined = True
                self.last_rx_ns = time.monotonic_ns()
                return
            if self.role == "controller" and kind == "reject":
                raise HandshakeError(f"the plant refused: {msg.get('reason')}")
            if self.role == "controller" and kind == "challenge":
                if not guard.challenged(msg):
                    raise HandshakeError("the plant asks for a proof of the run secret "
                                         f"({auth.RUN_SECRET_ENV}), "
                                         "which this controller was not given: start both with hil run")
                next_hello = 0  # prove it at once
                continue
            if self.role == "controller" and kind == "welcome":
                if not guard.welcome_ok(msg):  # not our plant: it cannot prove the run secret
                    self.counters["unauthenticated"] += 1
                    continue
                problem = self._mismatch(msg, config, config_hash)
                if problem:
                    self.send_control("bye", reason=f"handshake: {problem}")
                    raise HandshakeError(problem)
                self.joined = True
                self.last_rx_ns = time.monotonic_ns()
                return
            if kind == "bye":
                if self.role == "plant":  # from a sender that never joined: not ours to obey
                    self.counters["unauthenticated"] += 1
                    continue
                raise HandshakeError(f"the {self.peer_role} stopped: {msg.get('reason')}")
            self.counters["unexpected"] += 1  # a control message that has no place in a handshake
        if refused is not None:
            raise HandshakeError(f"no {self.peer_role} with an agreeing configuration joined within "
                                 f"{self.cfg.connect_timeout_s:g} s (link.connect_timeout_s); "
                                 f"{self.counters['rejected']} refused, the last because {refused}")
        raise PeerLost(f"no {self.peer_role} answered on {self.endpoint} within "
                       f"{self.cfg.connect_timeout_s:g} s (link.connect_timeout_s){self._hint()}")

    def _hello(self, fields: Mapping[str, Any]) -> None:
        """The controller's hello, repeated every heartbeat until answered; it never blocks."""
        if self.transport.answer(b"", control("hello", **fields)):
            self.last_tx_ns = time.monotonic_ns()

    def _answer(self, ident: bytes, kind: str, fields: Mapping[str, Any]) -> None:
        """A handshake answer to a sender that has not joined: never blocks; dropped (and counted
        ``answer_dropped``) if it cannot be delivered."""
        if not self.transport.answer(ident, control(kind, **fields)):
            self.counters["answer_dropped"] += 1

    def _hint(self) -> str:
        """What the counters say about a handshake that never completed."""
        c = self.counters
        hints = [f"{c['curve_denied']} CURVE clients refused (their keys are not in link.curve_allowed_dir)"
                 if c["curve_denied"] else "",
                 f"{c['unauthenticated']} unauthenticated messages dropped" if c["unauthenticated"] else "",
                 f"{c['schema']} messages in another schema version dropped" if c["schema"] else ""]
        if self.role == "controller" and auth.uses_curve(self.cfg, self.role, self.endpoint):
            hints.append("CURVE is on: the plant must list this controller's public key in its "
                         "link.curve_allowed_dir, and link.curve_server_public_file must be the plant's key")
        text = "; ".join(h for h in hints if h)
        return f"; {text}" if text else ""

    def _count_disconnects(self) -> None:
        """Connections the plant's transport lost: a hostile or stray process that left, or one
        libzmq cut for a message over its size limit (counted ``disconnected``)."""
        lost = self.transport.disconnects()
        if lost:
            self.counters["disconnected"] += lost

    def close(self, reason: str | None = None, linger_ms: int = 500) -> None:
        """Close the transport; ``reason``: say bye with it first (a run that did not complete)."""
        if self.role == "controller" and not self.heard:
            reason, linger_ms = None, 0
        if reason is not None and self.transport.connected():
            with contextlib.suppress(LinkError):
                self.send_control("bye", reason=reason)
        if self.role == "plant" and self.peer_ended is None:  # after the end, the controller's
            self._count_disconnects()                         # own leaving is no news
        self.transport.close(linger_ms)


def open_link(role: str, endpoint: str, cfg: LinkSection, rx: SignalTable, tx: SignalTable,
              stop: Callable[[], bool] = lambda: False, realtime: bool = False) -> Link:
    """The link of ``cfg.transport``: ZeroMQ, or a Unix-domain socket."""
    return Link(role, endpoint, cfg, rx=rx, tx=tx, stop=stop, realtime=realtime)
