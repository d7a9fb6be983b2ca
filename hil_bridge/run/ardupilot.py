"""ArduPilot's JSON physics backend: the plant node serves it, and ``hil ardupilot`` flies an
ArduCopter SITL build against it (:mod:`hil_bridge.run.ardupilot_launch`).

ArduPilot drives time: each servo packet it sends (a frame, UDP) is answered with the plant's
state one step later, so lockstep goes by frame. A frame with a new count advances the plant one
control tick (``1 / run.control_rate_hz``, in ``plant.rate_hz / run.control_rate_hz`` sub-steps)
under the packet's PWM; a repeated count (ArduPilot resends after about 1 s without an answer)
is answered again with the same state, without a step; an older count is dropped. Lost frames
(a jump forward) and repeats are counted in ``plant.node.json`` and the summary. The first valid
sender is the peer: packets from any other address (``foreign``), and malformed ones
(``bad_length``, ``bad_magic``), are counted and dropped. ArduPilot follows the timestamps we
send (its time sync), so its frame rate (``SIM_RATE_HZ``) need not be ours: a difference is noted
in the events.

The bench acts on this path as on the others, in virtual time (by tick, seeded by ``run.seed``):
``[[faults]]`` of kind ``motor`` (:meth:`PlantCore.begin` each frame), the IMU's and the GPS's
faults on the state sent (:class:`~hil_bridge.board.faults.ArduPilotFaults`), ``link.down`` and
``down`` outages on the servo commands through the plant's command chain, and ``link.up`` and
``up`` outages on the state (:class:`StateLink`). The state answering frame k is that of tick
k + 1, stamped (k + 1) / control_rate_hz, and each fault acts on the states of its ticks.
"""

from __future__ import annotations

import errno
import socket
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hil_bridge.board.chains import Inbox
from hil_bridge.board.faults import ArduPilotFaults, FaultSchedule
from hil_bridge.board.impair import Impairment
from hil_bridge.config import Config
from hil_bridge.core.constants import NS_PER_S
from hil_bridge.core.exits import Exit
from hil_bridge.core.protocols import ArduPilotPlant, ArduPilotState, hook
from hil_bridge.link.ardupilot_json import FrameCounter, encode_state, parse_servo
from hil_bridge.link.base import WAIT_SLICE_S, EndpointError, Interrupted, PeerLost
from hil_bridge.link.endpoints import parse_address
from hil_bridge.run.cores import (
    PLANT_TIMING,
    Diverged,
    Outcome,
    PlantCore,
    node_recorder,
    start_node,
)
from hil_bridge.run.offline import CONTROLLER_BOARD, node_rngs

DEFAULT_PORT = 9002
"""ArduPilot's JSON port for instance 0 (9002 + 10 N for ``-I N``, or ``--sim-port-out``)."""
MAX_DATAGRAM = 2048


def bind_udp(endpoint: str) -> socket.socket:
    """The plant's UDP socket on ``udpin:HOST:PORT``; EndpointError (exit 5) if it is taken."""
    a = parse_address(endpoint)
    if a.kind != "udpin":
        raise EndpointError(f"endpoint {endpoint}: expected udpin:HOST:PORT for transport = \"ardupilot\"")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((a.host, a.port))
    except OSError as exc:
        sock.close()
        hint = " (another simulator, or a second plant, holds it)" if exc.errno == errno.EADDRINUSE else ""
        raise EndpointError(f"endpoint {endpoint} cannot be bound: {exc.strerror}{hint}") from None
    return sock


class StateLink:
    """The plant -> ArduPilot direction: each tick's state through ``link.up``
    (:class:`hil_bridge.board.impair.Impairment`, in virtual time, from the generator the up link
    draws from on our links) and the ``up`` link outages. ArduPilot is answered every frame (it
    waits for nothing else), with the newest state to have arrived (in arrival order) at the
    frame's own timestamp: a delay of n ticks shows it the vehicle n ticks late, and a tick at
    which none arrives (lost, late, an outage) repeats the last one, or, before the first, the
    state at rest it started from."""

    def __init__(self, cfg: Config, faults: FaultSchedule, initial: Callable[[], ArduPilotState]) -> None:
        self.substeps, self.faults = cfg.substeps, faults
        rng = node_rngs(cfg.run.seed)[CONTROLLER_BOARD]
        self.inbox: Inbox[ArduPilotState] = Inbox(Impairment(cfg.link.up, cfg.plant.rate_hz, rng))
        self.ideal = cfg.link.up.ideal and not faults.links
        # (made only where it may be sent: the plant's IMU noise draws from its generator)
        self.held = initial() if not self.ideal else None
        self.missing = self.superseded = 0

    def __call__(self, tick: int, state: ArduPilotState) -> ArduPilotState:
        """The state ArduPilot gets for ``tick``."""
        if self.ideal:
            return state
        if not (self.faults.links and self.faults.link_out(tick, "up")):
            self.inbox.push(tick * self.substeps, state)
        released = [s for _, s in self.inbox.release(tick * self.substeps)]
        if not released:
            self.missing += 1
            assert self.held is not None
            return self.held
        self.superseded += len(released) - 1
        self.held = newest = released[-1]
        return newest

    def stats(self) -> dict[str, Any]:
        return {"up": self.inbox.impairment.stats(), "up_missing": self.missing,
                "up_superseded": self.superseded}


def run_plant(cfg: Config, endpoint: str, out_dir: Path, cpu: int) -> Outcome:
    """Serve ArduPilot's JSON backend with the configured plant (an
    :class:`~hil_bridge.core.protocols.ArduPilotPlant`) for ``run.ticks`` frames."""
    core = PlantCore(cfg)
    model = core.model
    ap = hook(model, ArduPilotPlant)
    if ap is None:
        raise EndpointError(f"plant.model {cfg.plant.model!r} cannot serve ArduPilot (it has no "
                            "ardupilot_state); use multirotor")
    rec = node_recorder(cfg, out_dir / "plant", core.columns, PLANT_TIMING, core.groups)
    rate = cfg.run.control_rate_hz
    state: dict[str, Any] = {"x": model.initial_state(), "tick": 0}
    counters: Counter[str] = Counter()
    up = StateLink(cfg, core.faults, lambda: ap.ardupilot_state(state["x"], model.safe_input()))
    ap_faults = ArduPilotFaults(core.faults, cfg.run.seed) if core.faults.sensing else None
    events, out, stop = start_node("plant", cfg, out_dir, cpu)
    if out.code == int(Exit.CONFIG):
        rec.close()
        out.write(out_dir)
        return out

    def loop(sock: socket.socket) -> None:
        frames = FrameCounter(counters)
        peer: Any = None
        reply = b""
        frame_rate = 0
        x, u = state["x"], model.safe_input()
        faults = bool(core.faults)
        row: list[float] | None = None  # this frame's record row, written once the reply is sent
        sent = 0
        t0 = time.perf_counter()
        begin = time.monotonic_ns()
        try:
            k = 0
            while k < cfg.run.ticks:
                wait_s = cfg.link.timeout_s if peer is not None else cfg.link.connect_timeout_s
                since = sent if peer is not None else begin
                while True:
                    if stop.set:
                        raise Interrupted(f"interrupted by {stop.signal}")
                    left = since + int(wait_s * NS_PER_S) - time.monotonic_ns()
                    if left <= 0:
                        if peer is None:
                            raise PeerLost(f"no servo packet from ArduPilot within {wait_s:g} s on {endpoint}"
                                           f"{_dropped(counters)}: is arducopter running with --model "
                                           "JSON and this port (--sim-port-out, or 9002 + 10 x its -I)?")
                        raise PeerLost(f"no servo packet for frame {k} within {wait_s:g} s")
                    sock.settimeout(min(left / NS_PER_S, WAIT_SLICE_S))
                    try:
                        data, addr = sock.recvfrom(MAX_DATAGRAM)
                    except (TimeoutError, BlockingIOError, InterruptedError):
                        continue
                    if peer is not None and addr != peer:
                        counters["foreign"] += 1
                        continue
                    pkt = parse_servo(data, counters)
                    if pkt is None:
                        continue
                    break
                arrived = time.monotonic_ns()
                if peer is None:
                    peer = addr
                    events.emit("connected", peer=f"{addr[0]}:{addr[1]}", frame_count=pkt.frame_count)
                kind = frames.classify(pkt.frame_count)
                if kind == "stale":
                    continue
                if kind == "repeat":  # our answer was lost or late: the same state again, no step
                    sock.sendto(reply, peer)
                    sent = time.monotonic_ns()
                    continue
                if pkt.frame_rate_hz != frame_rate:
                    frame_rate = pkt.frame_rate_hz
                    events.emit("frame_rate", tick=k, ardupilot_hz=frame_rate, plant_hz=rate)
                if faults:  # (a run without faults makes no call for them)
                    for e in core.begin(k):
                        events.emit(**e)
                u = ap.from_ardupilot(pkt.pwm_us)
                core.inbound(k, u)  # (the down link's impairments, outages and chain, as on our links)
                timeline = core.timeline(k)
                rtt = arrived - sent if k > 0 else -1  # ArduPilot's turn: our answer to its next frame
                row = core.row(k, x, timeline[0][1], 0, rtt, 0)
                x = core.advance(x, timeline, k)
                k += 1
                state["x"], state["tick"] = x, k
                sent_state = ap.ardupilot_state(x, timeline[-1][1])
                if ap_faults is not None:
                    sent_state = ap_faults(k, sent_state)
                reply = encode_state(k / rate, up(k, sent_state))
                sock.sendto(reply, peer)
                sent = time.monotonic_ns()
                rec.write(row)  # while ArduPilot computes its answer, not before the state is sent
                row = None
                out.ticks = k
        finally:
            if row is not None:  # a frame cut short (a diverged step, a failed send) is recorded too
                rec.write(row)
            out.wall_s = time.perf_counter() - t0
            out.frames = dict(counters)
            out.extra["chains"] = {**core.chain_stats(), **up.stats()}

    def safe_state(reason: str) -> None:
        safe = model.safe_input()
        rec.write(core.row(state["tick"], state["x"], safe))
        events.emit("safe_state", reason=reason, inputs=dict(zip(model.inputs.names, safe)))

    sock = None
    try:
        sock = bind_udp(endpoint)
        events.emit("started", transport="ardupilot", endpoint=endpoint)
        loop(sock)
        out.completed()
    except (PeerLost, Interrupted, EndpointError, Diverged) as exc:
        out.code, out.reason = exc.exit_code, str(exc)
        safe_state(out.reason)
        events.emit("stopped", reason=out.reason, tick=out.ticks)
    except Exception as exc:  # a crash is recorded as one, with the motors made safe
        events.emit("crashed", reason=out.crashed(exc), tick=out.ticks)
        safe_state(out.reason)
    finally:
        if sock is not None:
            sock.close()  # ArduPilot then resends its last frame, unanswered, until it is stopped
        rec.close()
        out.frames = dict(counters)
        out.write(out_dir)
        events.emit("exit", code=out.code, reason=out.reason, ticks=out.ticks, wall_s=out.wall_s)
    return out


def _dropped(counters: Counter[str]) -> str:
    bad = {k: v for k, v in counters.items() if v}
    return f" ({', '.join(f'{k} {v}' for k, v in sorted(bad.items()))} dropped)" if bad else ""

