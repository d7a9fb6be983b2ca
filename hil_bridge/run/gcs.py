"""A ground-station script over MAVLink (pymavlink): wait for the pre-flight checks, arm, take
off, hold, land and wait for the disarm; or upload a mission over the mission protocol and fly it.

It speaks only the common dialect's messages and commands, so any MAVLink autopilot can be
flown; what differs between autopilots (a mode to set before take-off, how the take-off
altitude is given) is a :class:`Profile`. Time is the autopilot's own (``time_boot_ms`` of its
messages): in lockstep that is the simulator's virtual time, so a hold of N seconds lasts N
seconds of simulated flight whatever the wall clock does. Each phase is stamped with both.
Every message both ways goes into a tlog (pymavlink's format).
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink import mavutil

from hil_bridge.core.constants import MAVLINK_DEG_SCALE
from hil_bridge.run.px4 import EARTH_RADIUS_M, Tlog

mav = mavutil.mavlink
GCS_SYSTEM, GCS_COMPONENT = 255, 190
PREARM_BIT = mav.MAV_SYS_STATUS_PREARM_CHECK
"""SYS_STATUS health bit the autopilot sets while its pre-arm checks pass (PX4 and ArduPilot)."""
ARMED_BIT = mav.MAV_MODE_FLAG_SAFETY_ARMED
ON_GROUND = mav.MAV_LANDED_STATE_ON_GROUND
SCRIPTS = ("takeoff-hold-land", "mission")
INT_PARAM_TYPES = (mav.MAV_PARAM_TYPE_INT8, mav.MAV_PARAM_TYPE_INT16, mav.MAV_PARAM_TYPE_INT32,
                   mav.MAV_PARAM_TYPE_UINT8, mav.MAV_PARAM_TYPE_UINT16, mav.MAV_PARAM_TYPE_UINT32)


class FlightError(Exception):
    """The flight could not go on: the reason names the phase and what was missing."""


@dataclass(frozen=True)
class Profile:
    """What differs between autopilots for this script."""

    name: str = "px4"
    takeoff_mode: str | None = None
    """A flight mode to set before arming for a take-off (ArduCopter: ``GUIDED``); PX4 needs none."""
    mission_mode: str | None = None
    """A mode that flies the mission (ArduCopter: ``AUTO``); None: MAV_CMD_MISSION_START."""
    takeoff_param7_amsl: bool = True
    """PX4 reads MAV_CMD_NAV_TAKEOFF's altitude above mean sea level; ArduCopter above home."""
    takeoff_alt_param: str | None = "MIS_TAKEOFF_ALT"
    """The autopilot's parameter holding its default take-off altitude above home (m)."""
    params_bytewise: bool = True
    """PX4 sends an integer parameter's bits in PARAM_VALUE's float; ArduPilot casts it."""


PX4 = Profile()


@dataclass(frozen=True)
class Waypoint:
    """A mission waypoint, relative to home: metres north, east and up."""

    north_m: float
    east_m: float
    up_m: float


@dataclass
class Phase:
    name: str
    virtual_s: float
    """The autopilot's boot time when it happened (s; the simulator's time in lockstep)."""
    wall_s: float
    """Since the ground station started (s)."""
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass
class Flight:
    """What the script did: its phases, the home it flew from, and whether it finished."""

    script: str
    phases: list[Phase] = field(default_factory=list)
    home: tuple[float, float, float] | None = None
    """lat (deg), lon (deg), alt (m AMSL) of the autopilot's home."""
    takeoff_alt_m: float | None = None
    hold_s: float = 0.0
    waypoints: list[Waypoint] = field(default_factory=list)
    reached: list[int] = field(default_factory=list)
    completed: bool = False
    reason: str = ""
    statustext: list[str] = field(default_factory=list)
    params: dict[str, float] = field(default_factory=dict)
    """The parameters checked, as read back from the autopilot."""

    def phase(self, name: str) -> Phase | None:
        return next((p for p in self.phases if p.name == name), None)

    def as_json(self) -> dict[str, Any]:
        return {"script": self.script, "completed": self.completed, "reason": self.reason,
                "home": list(self.home) if self.home else None, "takeoff_alt_m": self.takeoff_alt_m,
                "hold_s": self.hold_s,
                "waypoints": [[w.north_m, w.east_m, w.up_m] for w in self.waypoints],
                "reached": self.reached, "params": self.params,
                "phases": [{"name": p.name, "virtual_s": p.virtual_s, "wall_s": p.wall_s, **p.detail}
                           for p in self.phases],
                "statustext": self.statustext[-50:]}


def offset_to_geo(home: tuple[float, float, float], north_m: float, east_m: float) -> tuple[float, float]:
    """(lat, lon) in degrees of a point ``north_m``, ``east_m`` from ``home`` (flat earth: metres
    around home; the inverse of :func:`hil_bridge.run.px4.truth_from_state`'s)."""
    lat0 = math.radians(home[0])
    return (home[0] + math.degrees(north_m / EARTH_RADIUS_M),
            home[1] + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(lat0))))


class GroundStation:
    """A MAVLink ground station on ``url`` (pymavlink's connection string; ``udpin:HOST:PORT``
    for PX4 SITL's offboard link), talking to the autopilot ``target_system``.

    ``should_stop`` is asked between messages; a reason it returns ends the flight
    (:class:`FlightError`), so a supervisor can stop the script when a process dies."""

    def __init__(self, url: str, tlog: Path, target_system: int, profile: Profile = PX4,
                 should_stop: Callable[[], str | None] = lambda: None) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=GCS_SYSTEM, source_component=GCS_COMPONENT)
        self.target, self.profile, self.should_stop = target_system, profile, should_stop
        self.tlog = Tlog(tlog)
        self.conn.mav.set_send_callback(lambda m: self.tlog.write(bytes(m.get_msgbuf())))
        self.t0 = time.monotonic()
        self.boot_ms = 0
        self.armed = False
        self.health = 0
        self.landed_state = 0
        self.home: tuple[float, float, float] | None = None
        self.position: tuple[float, float, float] | None = None
        """Latest north, east, down from the autopilot's local origin (m), LOCAL_POSITION_NED."""
        self.relative_alt_m: float | None = None
        self.statustext: list[str] = []
        self.reached: list[int] = []
        self.heard = False

    def close(self) -> None:
        self.conn.close()
        self.tlog.close()

    # -- messages -------------------------------------------------------------------------------

    def _take(self, m: Any) -> None:
        kind = m.get_type()
        self.tlog.write(bytes(m.get_msgbuf()))
        if m.get_srcSystem() != self.target or kind == "BAD_DATA":
            return
        if hasattr(m, "time_boot_ms"):
            self.boot_ms = max(self.boot_ms, int(m.time_boot_ms))
        if kind == "HEARTBEAT" and m.get_srcComponent() == mav.MAV_COMP_ID_AUTOPILOT1:
            self.heard = True
            self.armed = bool(m.base_mode & ARMED_BIT)
        elif kind == "SYS_STATUS":
            self.health = int(m.onboard_control_sensors_health)
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = int(m.landed_state)
        elif kind == "HOME_POSITION":
            self.home = (m.latitude / MAVLINK_DEG_SCALE, m.longitude / MAVLINK_DEG_SCALE, m.altitude / 1000.0)
        elif kind == "GLOBAL_POSITION_INT":
            self.relative_alt_m = m.relative_alt / 1000.0
        elif kind == "LOCAL_POSITION_NED":
            self.position = (float(m.x), float(m.y), float(m.z))
        elif kind == "STATUSTEXT":
            self.statustext.append(f"{self.boot_ms / 1000:.3f} {m.text}")
        elif kind == "MISSION_ITEM_REACHED":
            if m.seq not in self.reached:
                self.reached.append(int(m.seq))

    def recv(self, timeout_s: float) -> Any | None:
        """The next message (every message is taken into the state above), or None."""
        reason = self.should_stop()
        if reason:
            raise FlightError(reason)
        m = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if m is not None:
            self._take(m)
        return m

    def wait(self, what: str, done: Callable[[Any | None], bool], timeout_s: float,
             every_s: float = 0.0, action: Callable[[], None] | None = None) -> Any:
        """Read until ``done(message)`` (called with each message, and with None when a read times
        out); ``action`` runs first and then every ``every_s`` of wall time, if given."""
        end = time.monotonic() + timeout_s
        next_action = 0.0
        while True:
            now = time.monotonic()
            if now > end:
                last = "; ".join(self.statustext[-3:])
                raise FlightError(f"{what}: not within {timeout_s:g} s (wall)"
                                  + (f"; the autopilot said: {last}" if last else ""))
            if action is not None and now >= next_action:
                action()
                next_action = now + every_s if every_s > 0 else math.inf
            m = self.recv(0.1)
            if done(m):
                return m

    def mark(self, flight: Flight, name: str, **detail: Any) -> Phase:
        p = Phase(name, self.boot_ms / 1000.0, time.monotonic() - self.t0, detail)
        flight.phases.append(p)
        return p

    # -- commands -------------------------------------------------------------------------------

    def command(self, what: str, cmd: int, params: Sequence[float], timeout_s: float = 10.0,
                tries: int = 3) -> None:
        """COMMAND_LONG ``cmd``, repeated (confirmation counted up) until its COMMAND_ACK comes back
        accepted; FlightError naming ``what`` and the result if refused ``tries`` times."""
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        result: list[int] = []
        for attempt in range(tries):
            self.conn.mav.command_long_send(self.target, mav.MAV_COMP_ID_AUTOPILOT1, cmd, attempt, *p)

            def acked(m: Any | None) -> bool:
                if m is not None and m.get_type() == "COMMAND_ACK" and m.command == cmd:
                    if m.result == mav.MAV_RESULT_IN_PROGRESS:
                        return False
                    result.append(int(m.result))
                    return True
                return False
            try:
                self.wait(f"{what}: COMMAND_ACK", acked, timeout_s / tries)
            except FlightError:
                continue
            if result and result[-1] == mav.MAV_RESULT_ACCEPTED:
                return
            self.pause(1.0)  # then ask again
        names = [mav.enums["MAV_RESULT"][r].name for r in result]
        raise FlightError(f"{what}: refused ({', '.join(names) or 'no COMMAND_ACK'}); the autopilot said: "
                          + "; ".join(self.statustext[-3:]))

    def pause(self, wall_s: float) -> None:
        """Go on reading (and taking in) messages for ``wall_s`` seconds."""
        until = time.monotonic() + wall_s
        self.wait("pause", lambda m: time.monotonic() >= until, wall_s + 1.0)

    def set_mode(self, mode: str) -> None:
        mapping = self.conn.mode_mapping() or {}
        if mode not in mapping:
            raise FlightError(f"mode {mode!r}: the autopilot knows only {', '.join(sorted(mapping))}")
        self.conn.set_mode(mapping[mode])

    def param(self, name: str, timeout_s: float = 5.0) -> float:
        """One parameter's value, read with PARAM_REQUEST_READ."""
        def got(m: Any | None) -> bool:
            return m is not None and m.get_type() == "PARAM_VALUE" and m.param_id == name
        m = self.wait(f"parameter {name}", got, timeout_s, every_s=1.0,
                      action=lambda: self.conn.mav.param_request_read_send(
                          self.target, mav.MAV_COMP_ID_AUTOPILOT1, name.encode(), -1))
        if self.profile.params_bytewise and m.param_type in INT_PARAM_TYPES:
            return float(struct.unpack("<i", struct.pack("<f", m.param_value))[0])
        return float(m.param_value)

    def check_params(self, flight: Flight, wanted: Mapping[str, float]) -> None:
        """Read back each of ``wanted``: FlightError if the autopilot holds another value (to
        float32's precision), so a parameter file that did not take is not flown unnoticed."""
        for name, value in wanted.items():
            got = self.param(name)
            flight.params[name] = got
            if abs(got - value) > 1e-6 * max(1.0, abs(value)):
                raise FlightError(f"parameter {name}: the autopilot holds {got:g}, not {value:g}")
        if wanted:
            self.mark(flight, "params_checked", count=len(wanted))

    # -- the flight's steps ---------------------------------------------------------------------

    def preflight(self, flight: Flight, timeout_s: float) -> None:
        """Wait for the autopilot's heartbeat, its pre-arm checks passing and its home position."""
        self.wait("heartbeat from the autopilot", lambda m: self.heard, timeout_s)
        self.mark(flight, "heartbeat")
        self.wait("pre-flight checks", lambda m: bool(self.health & PREARM_BIT) and self.home is not None,
                  timeout_s)
        flight.home = self.home
        self.mark(flight, "preflight_pass")

    def arm(self, flight: Flight, timeout_s: float) -> None:
        self.command("arm", mav.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], timeout_s)
        self.mark(flight, "armed")  # at the accepting COMMAND_ACK (the heartbeat comes at 1 Hz)
        self.wait("armed (HEARTBEAT)", lambda m: self.armed, timeout_s)

    def takeoff(self, flight: Flight, timeout_s: float) -> None:
        alt = self.param(self.profile.takeoff_alt_param) if self.profile.takeoff_alt_param else 2.5
        flight.takeoff_alt_m = alt
        if self.profile.takeoff_mode:
            self.set_mode(self.profile.takeoff_mode)
        assert self.home is not None
        param7 = self.home[2] + alt if self.profile.takeoff_param7_amsl else alt
        self.arm(flight, timeout_s)
        self.command("take-off", mav.MAV_CMD_NAV_TAKEOFF,
                     [0.0, 0.0, 0.0, math.nan, math.nan, math.nan, param7], timeout_s)
        self.mark(flight, "takeoff_sent", altitude_m=alt)
        # At altitude: within 4 % of it (at least 0.1 m) and climbing slower than 0.1 m/s.
        def at_altitude(m: Any | None) -> bool:
            if m is None or m.get_type() != "LOCAL_POSITION_NED":
                return False
            return bool(abs(-m.z - alt) < max(0.1, 0.04 * alt) and abs(m.vz) < 0.1)
        self.wait(f"take-off to {alt:g} m", at_altitude, timeout_s)
        self.mark(flight, "at_altitude")

    def hold(self, flight: Flight, hold_s: float, timeout_s: float) -> None:
        start = self.boot_ms
        flight.hold_s = hold_s
        self.wait(f"hold for {hold_s:g} s", lambda m: self.boot_ms - start >= hold_s * 1000, timeout_s)
        self.mark(flight, "hold_end")

    def land(self, flight: Flight, timeout_s: float) -> None:
        self.command("land", mav.MAV_CMD_NAV_LAND, [0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan],
                     timeout_s)
        self.mark(flight, "land_sent")
        self.wait_landed(flight, timeout_s)

    def wait_landed(self, flight: Flight, timeout_s: float) -> None:
        self.wait("landing", lambda m: self.landed_state == ON_GROUND, timeout_s)
        self.mark(flight, "landed")
        self.wait("disarm after landing", lambda m: not self.armed, timeout_s)
        self.mark(flight, "disarmed")

    def upload_mission(self, flight: Flight, waypoints: Sequence[Waypoint], acceptance_m: float,
                       timeout_s: float) -> None:
        """Take-off to the first waypoint's height, the waypoints, a landing at home: uploaded
        with MISSION_COUNT, answered item by item (MISSION_REQUEST_INT), until MISSION_ACK."""
        assert self.home is not None
        home = self.home
        frame = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        items: list[tuple[int, float, float, float, list[float]]] = [
            (mav.MAV_CMD_NAV_TAKEOFF, home[0], home[1], waypoints[0].up_m, [0.0, 0.0, 0.0, math.nan])]
        for w in waypoints:
            lat, lon = offset_to_geo(home, w.north_m, w.east_m)
            items.append((mav.MAV_CMD_NAV_WAYPOINT, lat, lon, w.up_m, [0.0, acceptance_m, 0.0, math.nan]))
        items.append((mav.MAV_CMD_NAV_LAND, home[0], home[1], 0.0, [0.0, 0.0, 0.0, math.nan]))
        flight.waypoints = list(waypoints)
        sent: set[int] = set()

        def answer(m: Any | None) -> bool:
            if m is None:
                return False
            kind = m.get_type()
            if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and m.seq < len(items):
                cmd, lat, lon, alt, p = items[m.seq]
                self.conn.mav.mission_item_int_send(
                    self.target, mav.MAV_COMP_ID_AUTOPILOT1, m.seq, frame, cmd, 0, 1, *p,
                    round(lat * MAVLINK_DEG_SCALE), round(lon * MAVLINK_DEG_SCALE), alt,
                    mav.MAV_MISSION_TYPE_MISSION)
                sent.add(m.seq)
                return False
            if kind == "MISSION_ACK" and m.mission_type == mav.MAV_MISSION_TYPE_MISSION:
                if m.type != mav.MAV_MISSION_ACCEPTED:
                    result = mav.enums["MAV_MISSION_RESULT"][m.type].name
                    raise FlightError(f"mission upload refused: {result}")
                return len(sent) == len(items)
            return False
        self.wait("mission upload", answer, timeout_s, every_s=3.0,
                  action=lambda: None if sent else self.conn.mav.mission_count_send(
                      self.target, mav.MAV_COMP_ID_AUTOPILOT1, len(items), mav.MAV_MISSION_TYPE_MISSION))
        self.mark(flight, "mission_uploaded", items=len(items))

    def fly_mission(self, flight: Flight, timeout_s: float) -> None:
        """Arm, start the mission, stamp each waypoint reached, wait for the landing's disarm."""
        if self.profile.mission_mode:
            self.set_mode(self.profile.mission_mode)
        self.arm(flight, timeout_s)
        self.reached.clear()
        if not self.profile.mission_mode:
            self.command("mission start", mav.MAV_CMD_MISSION_START, [0.0, 0.0], timeout_s)
        self.mark(flight, "mission_started")
        marked: set[int] = set()

        def progress(m: Any | None) -> bool:
            for seq in self.reached:
                if seq not in marked:
                    marked.add(seq)
                    self.mark(flight, "item_reached", seq=seq)
            return not self.armed and self.phase_after(flight, "mission_started")
        self.wait("mission flown, landed and disarmed", progress, timeout_s)
        flight.reached = sorted(marked)
        self.mark(flight, "disarmed")

    def phase_after(self, flight: Flight, name: str) -> bool:
        """Whether the autopilot's time has moved on at least 2 s since phase ``name``."""
        p = flight.phase(name)
        return p is not None and self.boot_ms / 1000.0 - p.virtual_s > 2.0


def run_script(gcs: GroundStation, script: str, hold_s: float, timeout_s: float,
               waypoints: Sequence[Waypoint] = (), acceptance_m: float = 0.5,
               params: Mapping[str, float] = {}) -> Flight:
    """Fly ``script`` (one of :data:`SCRIPTS`), after checking ``params`` are the autopilot's;
    the returned Flight says how far it got and why it stopped (it never raises FlightError)."""
    flight = Flight(script)
    try:
        gcs.preflight(flight, timeout_s)
        gcs.check_params(flight, params)
        if script == "mission":
            gcs.upload_mission(flight, waypoints, acceptance_m, timeout_s)
            gcs.fly_mission(flight, timeout_s * 4)
        else:
            gcs.takeoff(flight, timeout_s)
            gcs.hold(flight, hold_s, timeout_s + hold_s * 10)
            gcs.land(flight, timeout_s * 2)
        flight.completed, flight.reason = True, "completed"
    except FlightError as exc:
        flight.reason = str(exc)
    flight.statustext = gcs.statustext
    return flight
