"""PX4's simulator interface over MAVLink: the plant node serves it; our controller can play the
autopilot's side, so the path PX4 takes is flown end to end without PX4.

The plant listens on TCP (PX4 connects as the client, to port 4560 + instance), or serves the
link over UDP or a serial port (HITL; see :mod:`hil_bridge.link.mavlink_transport`). Each step it
sends HIL_STATE_QUATERNION, HIL_GPS (at ``gps_rate_hz``) and HIL_SENSOR, the trigger. Until the
first valid HIL_ACTUATOR_CONTROLS it free-runs, paced at real time, for at most
``link.connect_timeout_s``; a run that never reaches lockstep fails (exit 3). From then on it
is in lockstep: it waits for the answer whose ``time_usec`` equals the step's, then advances
one step. Our controller, in turn, answers only the next step's HIL_SENSOR: the message's time
is the peer's word, the lockstep step is ours. Every
message both ways goes into ``mavlink.tlog`` (pymavlink's log format: a big-endian microsecond
timestamp, then the message), which ``mavlogdump.py`` reads.
"""

from __future__ import annotations

import math
import struct
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

from hil_bridge.board.chains import Inbox
from hil_bridge.board.faults import FaultSchedule, Px4Faults
from hil_bridge.board.impair import Impairment
from hil_bridge.config import Config
from hil_bridge.core.airframes import GeoOrigin
from hil_bridge.core.constants import MAVLINK_DEG_SCALE, NS_PER_S
from hil_bridge.core.coordinates import (
    ENU_TO_NED,
    FLU_TO_FRD,
    euler_zyx,
    frd_to_flu,
    rotation_from_quaternion,
)
from hil_bridge.core.exits import Exit
from hil_bridge.core.protocols import Px4Law, Px4Plant, Px4Sample, VehicleTruth, hook
from hil_bridge.core.records import EventLog, Recorder
from hil_bridge.link.base import WAIT_SLICE_S, EndpointError, Interrupted, PeerLost
from hil_bridge.link.endpoints import parse_address
from hil_bridge.link.mavlink_codec import (
    ACCEL_BITS,
    ALL_SENSOR_BITS,
    BARO_BITS,
    GYRO_BITS,
    MAG_BITS,
    MavlinkCodec,
    load_signing_key,
)
from hil_bridge.link.mavlink_transport import ByteLink, open_link
from hil_bridge.run.clock import wait_until
from hil_bridge.run.cores import (
    CONTROLLER_TIMING,
    PLANT_TIMING,
    ControllerCore,
    Diverged,
    Outcome,
    PlantCore,
    StopFlag,
    node_recorder,
    start_node,
)
from hil_bridge.run.offline import CONTROLLER_BOARD, node_rngs

EARTH_RADIUS_M = 6_378_137.0
SIM_COMPONENT = 51
HELLO_INTERVAL_NS = 200_000_000
"""Our controller's heartbeat interval (0.2 s) until a simulator on UDP or serial answers: often
enough that start-up waits at most that long once its socket is open, far below its timeouts."""


def signing_key(cfg: Config) -> bytes | None:
    return load_signing_key(cfg.link.signing_key_file) if cfg.link.signing_key_file else None


class Tlog:
    def __init__(self, path: Path) -> None:
        self.file: BinaryIO = open(path, "wb")

    def write(self, message: bytes) -> None:
        self.file.write(struct.pack(">Q", int(time.time() * 1e6)) + message)

    def close(self) -> None:
        self.file.close()


class MavStream:
    """One MAVLink link (TCP, UDP or serial), every message both ways logged."""

    LATE_READS = 64
    """Reads still made once the deadline has passed, while data is waiting (a flood cannot keep
    a caller past its deadline for longer)."""

    def __init__(self, link: ByteLink, codec: MavlinkCodec, tlog: Tlog, stop: StopFlag, peer: str) -> None:
        self.link, self.codec, self.tlog, self.stop, self.peer = link, codec, tlog, stop, peer
        self.pending: list[Any] = []

    def send(self, *messages: bytes) -> None:
        self.link.send(b"".join(messages))
        for m in messages:
            self.tlog.write(m)

    def next(self, deadline_ns: int) -> Any | None:
        """The next message, or None when the deadline has passed and nothing more is waiting
        (what had already arrived is still read: a loop that runs late does not skip it)."""
        late = 0
        while not self.pending:
            if self.stop.set:
                raise Interrupted("interrupted")
            remaining = (deadline_ns - time.monotonic_ns()) / NS_PER_S
            if remaining <= 0:
                late += 1
                if late > self.LATE_READS:
                    return None
            data = self.link.recv(min(max(remaining, 0.0), WAIT_SLICE_S))
            if data is None:
                if remaining <= 0:
                    return None
                continue
            if not data:
                raise PeerLost(f"the {self.peer} closed the connection")
            msgs = self.codec.parse(data, datagram=self.link.datagrams)
            if msgs:
                self.link.bind()  # UDP: the first sender of a valid message is the peer
            for m in msgs:
                self.tlog.write(bytes(m.get_msgbuf()))
                self.pending.append(m)
        return self.pending.pop(0)

    def counters(self) -> dict[str, int]:
        """Everything dropped, by the link and by the codec, each message once."""
        return dict(self.codec.counters + self.link.counters)


def signing_hint(counters: Counter[str]) -> str:
    """Why no message was valid, when the counters tell."""
    if counters["bad_signature"]:
        return (f"; {counters['bad_signature']} messages had a bad signature (do both ends read the "
                "same key from link.signing_key_file?)")
    return ""


def _shell(role: str, cfg: Config, out_dir: Path, cpu: int,
           loop: Callable[[Outcome, StopFlag, Tlog, EventLog], None], rec: Recorder,
           on_fault: Callable[[str], dict[str, Any]]) -> Outcome:
    """Start-up, the loop, and its end: every end recorded in events and node.json. A fault
    (``on_fault`` returns what the safe state is, for the ``safe_state`` event) or any other
    exception (``crashed``, exit 1) also puts the node in its safe state."""
    events, out, stop = start_node(role, cfg, out_dir, cpu)
    if out.code == int(Exit.CONFIG):
        rec.close()
        out.write(out_dir)
        return out
    tlog = Tlog(out_dir / f"{role}.tlog")
    events.emit("started", transport="mavlink")
    try:
        loop(out, stop, tlog, events)
        out.completed()
    except (PeerLost, Interrupted, EndpointError, Diverged) as exc:
        out.code, out.reason = exc.exit_code, str(exc)
        events.emit("safe_state", reason=out.reason, **on_fault(out.reason))
        events.emit("stopped", reason=out.reason, tick=out.ticks)
    except Exception as exc:  # a crash is recorded as one, with the actuators made safe
        events.emit("crashed", reason=out.crashed(exc), tick=out.ticks)
        events.emit("safe_state", reason=out.reason, **on_fault(out.reason))
    finally:
        tlog.close()
        rec.close()
        out.write(out_dir)
        events.emit("exit", code=out.code, reason=out.reason, ticks=out.ticks, wall_s=out.wall_s)
    return out


SENSOR_BITS = {"imu": ACCEL_BITS | GYRO_BITS, "mag": MAG_BITS, "baro": BARO_BITS}
"""HIL_SENSOR's fields_updated bits of each sensor: a sensor that drops out has its bits cleared."""


class UpFrame:
    """What the plant sends for one step, once its sensors' faults are applied: PX4's sample,
    the fields_updated of HIL_SENSOR, and whether the GPS sends."""

    __slots__ = ("fields_updated", "gps", "sample")

    def __init__(self, sample: Px4Sample, fields_updated: int, gps: bool) -> None:
        self.sample, self.fields_updated, self.gps = sample, fields_updated, gps


class UpLink:
    """The plant -> autopilot direction of the MAVLink path: each step's frame through
    ``link.up`` (:class:`hil_bridge.board.impair.Impairment`, in virtual time, seeded) and the
    ``up`` link outages. The step then sends the last frame to arrive (in arrival order, as on
    our links: with ``reorder`` an older one may come last), its values at the step's own time.
    A step at which none has arrived sends HIL_SENSOR with ``fields_updated`` 0 (PX4's clock
    moves on, no sensor is updated), the last ground truth again, and no HIL_GPS; so a delay
    of n ticks delays every sensor by n steps."""

    def __init__(self, cfg: Config, faults: FaultSchedule) -> None:
        self.substeps, self.faults = cfg.substeps, faults
        rng = node_rngs(cfg.run.seed)[CONTROLLER_BOARD]  # what the up link draws from on our links
        self.inbox: Inbox[UpFrame] = Inbox(Impairment(cfg.link.up, cfg.plant.rate_hz, rng))
        self.ideal = cfg.link.up.ideal and not faults.links
        self.held: UpFrame | None = None
        self.missing = self.superseded = 0

    def __call__(self, tick: int, frame: UpFrame) -> tuple[UpFrame, bool]:
        """(the frame to send at ``tick``, whether it is new)."""
        if self.ideal:
            return frame, True
        if not (self.faults.links and self.faults.link_out(tick, "up")):
            self.inbox.push(tick * self.substeps, frame)
        released = [f for _, f in self.inbox.release(tick * self.substeps)]
        if not released:
            self.missing += 1
            held = self.held if self.held is not None else frame
            return UpFrame(held.sample, 0, False), False
        self.superseded += len(released) - 1
        self.held = newest = released[-1]  # in arrival order, as on our links
        return UpFrame(newest.sample, newest.fields_updated, any(f.gps for f in released)), True

    def stats(self) -> dict[str, Any]:
        return {"up": self.inbox.impairment.stats(), "up_missing": self.missing,
                "up_superseded": self.superseded}


def run_plant(cfg: Config, endpoint: str, out_dir: Path, cpu: int) -> Outcome:
    """Serve PX4's simulator interface with the configured plant (a
    :class:`~hil_bridge.core.protocols.Px4Plant`): as fast as the autopilot answers (lockstep
    mode), or each step paced at its wall-clock time (realtime mode), the lateness recorded."""
    core = PlantCore(cfg)
    model = core.model
    px4 = hook(model, Px4Plant)
    if px4 is None:
        raise EndpointError(f"plant.model {cfg.plant.model!r} cannot serve PX4 (it has no px4_sample); "
                            "use multirotor")
    rec = node_recorder(cfg, out_dir / "plant", core.columns, PLANT_TIMING, core.groups)
    rate = cfg.run.control_rate_hz
    gps_every = max(1, round(rate / px4.px4_gps_rate_hz))
    state: dict[str, Any] = {"x": model.initial_state(), "tick": 0}
    up = UpLink(cfg, core.faults)
    px4_faults = Px4Faults(core.faults, cfg.run.seed) if core.faults.sensing else None

    def loop(out: Outcome, stop: StopFlag, tlog: Tlog, events: EventLog) -> None:
        conn = open_link(endpoint, "simulator", cfg.link.connect_timeout_s, stop)
        events.emit("connected", peer="autopilot")
        stream = MavStream(conn, MavlinkCodec(1, SIM_COMPONENT, peer_system_id=cfg.link.autopilot_system_id,
                                              signing_key=signing_key(cfg)), tlog, stop, "autopilot")
        x, u = state["x"], model.safe_input()
        faults = bool(core.faults)
        codec = stream.codec
        lockstep_from: int | None = None  # the step lockstep began at
        t0 = t_lock = time.perf_counter()  # (t_lock: when the first answer came)
        wall_lock = time.time()
        start_ns = time.monotonic_ns()
        free_run_ns = int(cfg.link.connect_timeout_s * NS_PER_S)  # PX4 boots before it answers
        row: list[float] | None = None  # the last step's record row, written once the next step is sent
        try:
            paced = cfg.run.mode == "realtime"
            for k in range(cfg.run.ticks):
                t_usec = k * 1_000_000 // rate
                lateness = wait_until(start_ns + k * NS_PER_S // rate, cfg.run.spin_us * 1000) if paced else 0
                if faults:  # (a run without faults makes no call for them)
                    for e in core.begin(k):
                        events.emit(**e)
                sampled = px4.px4_sample(x, u)
                gps_due = k % gps_every == 0
                dropped: set[str] = set()
                if px4_faults is not None:
                    sampled, dropped = px4_faults(k, sampled)
                bits = ALL_SENSOR_BITS
                for name in dropped:  # a sensor that drops out updates nothing (the GPS: no HIL_GPS)
                    bits &= ~SENSOR_BITS.get(name, 0)
                frame = UpFrame(sampled, bits, gps_due and "gps" not in dropped)
                frame, fresh = up(k, frame)
                s, sensor = frame.sample, frame.sample["sensor"]
                msgs = [codec.hil_state_quaternion(t_usec, s["quaternion"], s["rates_frd"], s["truth"],
                                                   s["accel_frd_mg"])]
                if frame.gps:
                    msgs.append(codec.hil_gps(t_usec, s["gps"]))
                msgs.append(codec.hil_sensor(t_usec, sensor["accel_frd"], sensor["gyro_frd"],
                                             sensor["mag_frd_gauss"], sensor["abs_pressure_hpa"],
                                             sensor["pressure_alt_m"], sensor["temperature_c"],
                                             frame.fields_updated))
                # A step without a new IMU sample may go unanswered (PX4's controllers run on the
                # gyro): it is not waited for, and its command holds.
                expect = fresh and frame.fields_updated & SENSOR_BITS["imu"] == SENSOR_BITS["imu"]
                sent = time.monotonic_ns()
                if lockstep_from is None and sent - start_ns > free_run_ns:
                    raise PeerLost(f"no HIL_ACTUATOR_CONTROLS within {cfg.link.connect_timeout_s:g} s of "
                                   f"free-running: lockstep never reached{signing_hint(codec.counters)}")
                stream.send(*msgs)
                if row is not None:  # (while PX4 computes its answer, not before the step is sent)
                    rec.write(row)
                    row = None
                # Free-run: wait at most until the next step's wall time. Lockstep: for this answer.
                if lockstep_from is not None:
                    deadline = sent + int(cfg.link.timeout_s * NS_PER_S) if expect else sent
                else:
                    deadline = start_ns + (k + 1) * NS_PER_S // rate
                answer = None
                while answer is None and (expect or lockstep_from is None):
                    m = stream.next(deadline)
                    if m is None:
                        if lockstep_from is not None and expect:
                            raise PeerLost(f"no HIL_ACTUATOR_CONTROLS for step {k} within "
                                           f"{cfg.link.timeout_s:g} s{signing_hint(codec.counters)}")
                        break
                    if m.get_type() != "HIL_ACTUATOR_CONTROLS":
                        continue
                    if m.time_usec > t_usec:  # the answer to a step not sent yet
                        codec.counters["early"] += 1
                        continue
                    if lockstep_from is not None and m.time_usec < t_usec:
                        # Answers to steps sent while free-running, after the first one took us
                        # into lockstep, are expected; an older lockstep step's answer is stale.
                        lockstep_usec = lockstep_from * 1_000_000 // rate
                        codec.counters["free_run" if m.time_usec <= lockstep_usec else "stale"] += 1
                        continue
                    answer = m
                if answer is not None:  # (in lockstep there always is one, or we raised)
                    if lockstep_from is None:
                        t_lock, wall_lock = time.perf_counter(), time.time()
                        events.emit("lockstep", tick=k)
                        lockstep_from = k
                    u = px4.from_px4(list(answer.controls))
                core.inbound(k, u)  # free-running without an answer: the last command holds
                # (core.inbound: the down link's impairments, faults and chain, as on our links)
                rtt = time.monotonic_ns() - sent if answer is not None else -1
                timeline = core.timeline(k)
                # A step sent while free-running is not a miss: no answer was due (PX4 is booting).
                row = core.row(k, x, timeline[0][1], lateness, rtt, 0)
                x = core.advance(x, timeline, k)
                state["x"], state["tick"] = x, k + 1
                out.ticks = k + 1
            if lockstep_from is None:  # every step ran and none was answered: not a completed run
                raise PeerLost(f"lockstep never reached: no valid HIL_ACTUATOR_CONTROLS in {cfg.run.ticks} "
                               f"steps{signing_hint(codec.counters)}")
        finally:
            end = time.perf_counter()
            if row is not None:
                rec.write(row)
            out.wall_s = end - t0
            out.frames = stream.counters()
            out.extra["chains"] = {**core.chain_stats(), **up.stats()}
            if lockstep_from is not None:  # the lockstep's own span, before anything is closed
                out.extra["lockstep"] = {"tick": lockstep_from, "steps": out.ticks - lockstep_from,
                                         "wall_s": end - t_lock, "began_unix_s": wall_lock,
                                         "ended_unix_s": time.time()}
            # PX4's clock is ours: closing is how it learns we stopped. (PX4 v1.16's simulator
            # thread then spins on the closed socket, a CPU's worth, until PX4 is stopped.)
            conn.close()

    def on_fault(reason: str) -> dict[str, Any]:
        safe = model.safe_input()
        rec.write(core.row(state["tick"], state["x"], safe))
        return {"inputs": dict(zip(model.inputs.names, safe))}

    return _shell("plant", cfg, out_dir, cpu, loop, rec, on_fault)


def truth_from_state(msg: Any, origin: GeoOrigin) -> VehicleTruth:
    """The vehicle's ground truth, in our frames (ENU/FLU), from HIL_STATE_QUATERNION (position
    in degE7 and mm around ``origin``, velocity in cm/s NED, attitude and rates in NED/FRD)."""
    r_ned_frd = rotation_from_quaternion(*msg.attitude_quaternion)
    phi, theta, psi = euler_zyx(ENU_TO_NED @ r_ned_frd @ FLU_TO_FRD)
    p, q, r = frd_to_flu((msg.rollspeed, msg.pitchspeed, msg.yawspeed))
    lat0 = math.radians(origin.lat_deg)
    north = math.radians(msg.lat / MAVLINK_DEG_SCALE - origin.lat_deg) * EARTH_RADIUS_M
    east = math.radians(msg.lon / MAVLINK_DEG_SCALE - origin.lon_deg) * EARTH_RADIUS_M * math.cos(lat0)
    up = msg.alt / 1000 - origin.alt_m
    return VehicleTruth((east, north, up), (phi, theta, psi), (msg.vy / 100, msg.vx / 100, -msg.vz / 100),
                        (p, q, r))


def run_controller(cfg: Config, endpoint: str, out_dir: Path, cpu: int) -> Outcome:
    """Our controller as the autopilot: answer each HIL_SENSOR with one HIL_ACTUATOR_CONTROLS.

    The law (a :class:`~hil_bridge.core.protocols.Px4Law`) reads its measurement from the ground
    truth and gives its command as a body wrench; the plant's class says where its origin is and
    how a wrench becomes PX4's motor outputs (:meth:`~hil_bridge.core.protocols.Px4Plant.px4_vehicle`)."""
    core = ControllerCore(cfg)
    law, plant_px4 = hook(core.law, Px4Law), hook(cfg.plant.cls, Px4Plant)
    if law is None or plant_px4 is None:  # (config.load refuses such a pair: this is a direct call)
        raise EndpointError(f"controller.law {cfg.controller.law!r} with plant.model {cfg.plant.model!r} "
                            "cannot play PX4's part (hil_bridge.core.protocols.Px4Law, Px4Plant)")
    rec = node_recorder(cfg, out_dir / "controller", core.columns, CONTROLLER_TIMING, core.groups)
    vehicle = plant_px4.px4_vehicle(cfg.plant.parts)
    rate = cfg.run.control_rate_hz

    def loop(out: Outcome, stop: StopFlag, tlog: Tlog, events: EventLog) -> None:
        link = open_link(endpoint, "autopilot", cfg.link.connect_timeout_s, stop)
        codec = MavlinkCodec(cfg.link.autopilot_system_id, 1, peer_system_id=1, signing_key=signing_key(cfg))
        stream = MavStream(link, codec, tlog, stop, "simulator")
        stream.send(stream.codec.heartbeat())  # once over TCP, as PX4 does
        # A datagram sent before the simulator's UDP socket or serial port is open is lost, and a
        # simulator on udpin learns its peer from the first valid one: repeat the heartbeat every
        # HELLO_INTERVAL_NS until the simulator speaks.
        hello = parse_address(endpoint).kind != "tcp"
        latest = None
        expected: int | None = None  # the step we answer next; None until the first one

        def step_of(time_usec: int) -> int | None:
            """The step a message's time names, if it names one of this run's steps, and it is
            the next one: lockstep advances one step per answer (before the first answer, the
            simulator may be free-running at any step)."""
            k = round(time_usec * rate / 1_000_000)
            on_grid = k * 1_000_000 // rate == time_usec and 0 <= k < cfg.run.ticks
            return k if on_grid and (expected is None or k == expected) else None

        t0 = time.perf_counter()
        try:
            while out.ticks < cfg.run.ticks:
                wait_s = cfg.link.connect_timeout_s if hello else cfg.link.timeout_s  # the first: start-up
                deadline = time.monotonic_ns() + int(wait_s * NS_PER_S)
                m = None
                while m is None and time.monotonic_ns() < deadline:
                    until = min(deadline, time.monotonic_ns() + HELLO_INTERVAL_NS) if hello else deadline
                    m = stream.next(until)
                    if m is None and hello:
                        stream.send(stream.codec.heartbeat())
                if m is None:
                    raise PeerLost(f"no HIL_SENSOR within {wait_s:g} s{signing_hint(codec.counters)}")
                hello = False
                kind = m.get_type()
                if kind not in ("HIL_STATE_QUATERNION", "HIL_SENSOR"):
                    continue
                tick = step_of(m.time_usec)
                if tick is None:  # HIL_SENSOR's time is untrusted: it would set our tick count
                    codec.counters["bad_time"] += 1
                    continue
                if kind == "HIL_STATE_QUATERNION":
                    latest = m
                    continue
                if latest is None or latest.time_usec != m.time_usec:
                    codec.counters["no_state"] += 1  # the simulator sends the step's state first
                    continue
                begin = time.monotonic_ns()
                u, row = core.step(tick, law.from_truth(truth_from_state(latest, vehicle.origin)))
                controls = vehicle.mix(law.wrench(u))
                stream.send(stream.codec.hil_actuator_controls(m.time_usec, controls, armed=True))
                row[2] = time.monotonic_ns() - begin
                rec.write(row)
                expected = tick + 1
                out.ticks = tick + 1
        finally:
            out.wall_s = time.perf_counter() - t0
            out.frames = stream.counters()
            link.close()

    def on_fault(reason: str) -> dict[str, Any]:
        return {"outputs": "no further commands"}

    return _shell("controller", cfg, out_dir, cpu, loop, rec, on_fault)


