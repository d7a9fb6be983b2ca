"""The link's own behaviour, with two real Link ends over a loopback socket (ZeroMQ's ipc:// and
the unix transport's packet socket)."""

from __future__ import annotations

import socket
import threading
import time
import uuid
from typing import Any

import pytest

from conftest import QUAD
from hil_bridge import config
from hil_bridge.core.signals import SignalTable
from hil_bridge.link.base import HandshakeError, PeerLost
from hil_bridge.link.session import Link, open_link
from hil_bridge.link.unix_transport import RECHECK_EVERY, UnixTransport

Y = SignalTable.of(("a", "m"), ("b", "m/s"))
U = SignalTable.of(("f", "N"))


TRANSPORTS = pytest.mark.parametrize("transport", ["zmq", "unix"])


def pair(transport: str, timeout_s: float = 0.6, connect_timeout_s: float = 5.0,
         **shared: Any) -> tuple[Link, Link]:
    """A plant end and a controller end, shaken hands (the plant's side in a thread); the
    timeouts in seconds."""
    cfg = config.load(QUAD, [f"link.timeout_s={timeout_s}", "link.heartbeat_s=0.1",
                             f"link.connect_timeout_s={connect_timeout_s}",
                             f"link.transport={transport!r}"]).link
    scheme = "unix" if transport == "unix" else "ipc"
    endpoint = f"{scheme}:///tmp/hil-test-{uuid.uuid4().hex[:12]}.sock"
    plant = open_link("plant", endpoint, cfg, rx=U, tx=Y)
    ctrl = open_link("controller", endpoint, cfg, rx=Y, tx=U)
    errors: list[Exception] = []

    def plant_side() -> None:
        try:
            plant.handshake(shared.get("plant_config", {"k": 1}), "h1")
        except Exception as exc:
            errors.append(exc)

    t = threading.Thread(target=plant_side)
    t.start()
    try:
        try:
            ctrl.handshake(shared.get("controller_config", {"k": 1}), shared.get("controller_hash", "h1"))
        finally:
            t.join(timeout=10)
        if errors:
            raise errors[0]
    except BaseException:
        plant.close(linger_ms=0)
        ctrl.close(linger_ms=0)
        raise
    return plant, ctrl


@TRANSPORTS
def test_frames_pass_both_ways_in_order(transport: str) -> None:
    plant, ctrl = pair(transport)
    try:
        for k in range(50):
            plant.send(k, 10 * k, [k * 1.0, -k * 0.5])
            frame = ctrl.wait_data(k)
            assert frame is not None and frame.values == (k * 1.0, -k * 0.5) and frame.due == 10 * k
            ctrl.send(k, frame.due, [k * 2.0], echo_ns=frame.send_ns)
            back = plant.wait_data(k)
            assert back is not None and back.values == (k * 2.0,)
    finally:
        plant.close()
        ctrl.close()


@TRANSPORTS
def test_an_idle_controller_sends_heartbeats_then_declares_the_plant_lost(transport: str) -> None:
    plant, ctrl = pair(transport, timeout_s=0.6)
    heartbeats = 0
    try:
        with pytest.raises(PeerLost, match=r"no message from the plant for 0\.6 s"):
            # The plant stays silent; the controller waits for tick 0 and heartbeats meanwhile.
            done = threading.Event()

            def count() -> None:
                nonlocal heartbeats
                while not done.is_set():
                    msg = plant.receive()
                    if isinstance(msg, dict) and msg["type"] == "heartbeat":
                        heartbeats += 1

            counter = threading.Thread(target=count)
            counter.start()
            try:
                ctrl.wait_data(0)
            finally:
                done.set()
                counter.join(timeout=5)
    finally:
        plant.close()
        ctrl.close()
    # 0.6 s of silence at one heartbeat per 0.1 s: about five, at least three allowing for slack.
    assert heartbeats >= 3


@TRANSPORTS
def test_a_mismatched_config_is_named_at_both_ends(transport: str) -> None:
    # The controller is refused at once; the plant waits on for an agreeing controller until its
    # connect timeout (1 s: the controller's hello comes from this process, right after it starts).
    with pytest.raises(HandshakeError, match=r"run\.seed is 2 here but 1 at the peer|refused"):
        pair(transport, connect_timeout_s=1.0, plant_config={"run": {"seed": 1}},
             controller_config={"run": {"seed": 2}}, controller_hash="other")


def test_unix_connections_that_come_and_go_mid_run_are_read_and_forgotten() -> None:
    """The unix transport waits on the connections it has registered: one that closes is
    forgotten (a new one may get its descriptor number), and each newcomer's message is still
    read and counted while the peer's frames pass."""
    plant, ctrl = pair("unix")
    path = plant.endpoint[len("unix://"):]
    try:
        for k in range(6):
            stray = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            stray.connect(path)
            stray.send(b"\xc1 not msgpack")
            if k % 2:
                stray.close()  # gone before the plant reads it
            plant.send(k, k, [1.0, 2.0])
            frame = ctrl.wait_data(k)
            assert frame is not None
            ctrl.send(k, frame.due, [3.0], echo_ns=frame.send_ns)
            back = plant.wait_data(k)
            assert back is not None and back.values == (3.0,)
            if not k % 2:
                stray.close()
        transport = plant.transport
        assert isinstance(transport, UnixTransport)
        deadline = time.monotonic() + 5
        while (len(transport.conns) > 1 or plant.counters["undecodable"] < 6) and time.monotonic() < deadline:
            plant.receive(time.monotonic_ns() + 10_000_000)  # what the strays left: messages, hang-ups
        assert plant.counters["undecodable"] == 6, plant.counters
        assert list(transport.conns) == [plant.peer]  # every stray forgotten once read and closed
    finally:
        plant.close()
        ctrl.close()


def test_a_lockstep_unix_receive_is_one_call_and_strangers_are_still_counted() -> None:
    """Joined, a lockstep receive waits in the peer connection's own recv (the kernel ends it after
    a slice), not in a poll before it: the plant looks at its other connections once every
    RECHECK_EVERY receives, and what a stranger sent mid-run is still read and counted."""
    plant, ctrl = pair("unix")
    polls = {"plant": 0, "controller": 0}

    class Counting:
        """A poll object that counts its polls."""

        def __init__(self, role: str, real: Any) -> None:
            self.role, self.real = role, real

        def poll(self, *args: Any) -> Any:
            polls[self.role] += 1
            return self.real.poll(*args)

        def register(self, *args: Any) -> None:
            self.real.register(*args)

        def unregister(self, *args: Any) -> None:
            self.real.unregister(*args)

    for end in (plant, ctrl):
        transport = end.transport
        assert isinstance(transport, UnixTransport)
        transport._poller = Counting(end.role, transport._poller)  # type: ignore[assignment]
    ticks = 10 * RECHECK_EVERY
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET) as stranger:
            stranger.connect(plant.endpoint[len("unix://"):])
            stranger.send(b"\xc1 not msgpack")
            for k in range(ticks):
                plant.send(k, k, [1.0, 2.0])
                frame = ctrl.wait_data(k)
                assert frame is not None
                ctrl.send(k, frame.due, [3.0], echo_ns=frame.send_ns)
                back = plant.wait_data(k)
                assert back is not None and back.values == (3.0,)
        assert polls["controller"] == 0
        assert polls["plant"] <= ticks // RECHECK_EVERY + 2, polls
        assert plant.counters["undecodable"] == 1, plant.counters  # read and dropped during the ticks
    finally:
        plant.close()
        ctrl.close()
