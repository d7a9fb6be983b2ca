"""A small ground-station script over MAVLink (pymavlink): arm in GUIDED, take off, hold, land;
or fly a mission uploaded over the MAVLink mission protocol. It drives ArduCopter SITL for
``hil ardupilot`` and its tests.

Times are the autopilot's (``time_boot_ms`` of its messages, simulated seconds); every wait is
also bounded by a wall-clock deadline, so a stuck autopilot ends the flight with a reason
(:class:`FlightError`) instead of hanging.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink import mavutil

EARTH_RADIUS_M = 6_378_137.0
GCS_SYSTEM = 255


class FlightError(RuntimeError):
    """The flight could not go on (a wait timed out, a command was refused)."""

    flight: Flight | None = None
    """What had happened until then, when a flight had begun."""


@dataclass
class Flight:
    """What happened, in the autopilot's time (s since its boot)."""

    plan: str
    events: dict[str, float] = field(default_factory=dict)
    """Phase name -> time it was reached (s)."""
    hold_alt_m: list[float] = field(default_factory=list)
    """The autopilot's own altitude estimate over the hold (m above home)."""
    reached: list[int] = field(default_factory=list)
    """Mission items reached, in order (MISSION_ITEM_REACHED)."""
    home: tuple[float, float] | None = None
    """(lat, lon) in degrees where the vehicle armed."""
    said: list[str] = field(default_factory=list)
    """The autopilot's STATUSTEXT messages, with their time."""
    error: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"plan": self.plan, "events": self.events, "reached": self.reached, "home": self.home,
                "error": self.error, "said": self.said,
                "estimate_hold_alt_m": {"min": min(self.hold_alt_m), "max": max(self.hold_alt_m)}
                if self.hold_alt_m else None}


class Gcs:
    """One MAVLink connection to an autopilot, with the autopilot's clock followed."""

    def __init__(self, address: str, wall_timeout_s: float, stop: Callable[[], str] = lambda: "") -> None:
        self.wall_deadline = time.monotonic() + wall_timeout_s
        self.stop = stop
        self.mav: Any = None
        while self.mav is None:  # the autopilot opens its port a moment after it starts
            self._check()
            try:
                self.mav = mavutil.mavlink_connection(address, source_system=GCS_SYSTEM, retries=0,
                                                      reconnect_delay=0.2)
            except OSError:
                time.sleep(0.2)
        self.t_s = 0.0
        self.armed = False
        self.mode = ""
        self.alt_m = 0.0
        self.statustext: list[str] = []
        self.said: list[str] = []
        self.reached: list[int] = []
        self.home: tuple[float, float] | None = None
        """(lat, lon) in degrees that mission items are placed from."""

    def close(self) -> None:
        if self.mav is not None:
            self.mav.close()

    def _check(self) -> None:
        why = self.stop()
        if why:
            raise FlightError(why)
        if time.monotonic() > self.wall_deadline:
            raise FlightError("the flight took longer than its wall-clock budget")

    def poll(self, timeout_s: float = 0.1) -> Any | None:
        """One message (None if none came), the clock, arming state, mode and altitude updated."""
        self._check()
        m = self.mav.recv_match(blocking=True, timeout=timeout_s)
        if m is None:
            return None
        kind = m.get_type()
        if hasattr(m, "time_boot_ms"):
            self.t_s = max(self.t_s, m.time_boot_ms / 1000)
        if kind == "HEARTBEAT" and m.get_srcComponent() == 1 and m.type != mavutil.mavlink.MAV_TYPE_GCS:
            armed = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            mode = mavutil.mode_string_v10(m)
            if (armed, mode) != (self.armed, self.mode):
                self.said.append(f"{self.t_s:.2f} (heartbeat: {mode}, {'armed' if armed else 'disarmed'})")
            self.armed, self.mode = armed, mode
        elif kind == "GLOBAL_POSITION_INT":
            self.alt_m = m.relative_alt / 1000
        elif kind == "STATUSTEXT":
            self.statustext.append(m.text)
            self.said.append(f"{self.t_s:.2f} {m.text}")
        elif kind == "MISSION_ITEM_REACHED":
            self.reached.append(m.seq)
        return m

    def wait(self, what: str, done: Callable[[], bool], sim_timeout_s: float) -> float:
        """Poll until ``done()``; FlightError after ``sim_timeout_s`` of the autopilot's time."""
        until = self.t_s + sim_timeout_s
        while not done():
            self.poll()
            if self.t_s > until:
                last = "; ".join(self.statustext[-3:])
                raise FlightError(f"{what}: not within {sim_timeout_s:g} s (autopilot time {self.t_s:.1f} s)"
                                  + (f"; it said: {last}" if last else ""))
        return self.t_s

    def connect(self) -> None:
        while self.mav.wait_heartbeat(timeout=0.5) is None:
            self.poll(0.0)
        self.mav.mav.request_data_stream_send(self.mav.target_system, self.mav.target_component,
                                              mavutil.mavlink.MAV_DATA_STREAM_ALL, 10, 1)

    def command(self, cmd: int, *params: float) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.mav.mav.command_long_send(self.mav.target_system, self.mav.target_component, cmd, 0, *p)

    def set_mode(self, name: str) -> None:
        mapping = self.mav.mode_mapping()
        if name not in mapping:
            raise FlightError(f"the autopilot has no mode {name}")
        until = self.t_s + 30.0
        while self.mode != name:
            self.mav.set_mode(mapping[name])
            sent = self.t_s
            while self.mode != name and self.t_s - sent < 1.0:
                self.poll()
            if self.t_s > until:
                raise FlightError(f"mode {name}: not within 30 s (the mode is {self.mode})")

    def arm(self, mode: str, sim_timeout_s: float) -> float:
        """Arm in ``mode``, retrying every 2 s of autopilot time while the pre-arm checks (GPS,
        EKF) fail; the mode is set again before each try (ArduPilot sets its initial mode once
        it has booted, after it has begun to answer)."""
        until = self.t_s + sim_timeout_s
        while not (self.armed and self.mode == mode):
            if self.armed:
                raise FlightError(f"arming: the vehicle armed in {self.mode}, not {mode}")
            if self.mode != mode:
                self.set_mode(mode)
            self.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            sent = self.t_s
            while not self.armed and self.t_s - sent < 2.0:
                self.poll()
            if not self.armed and self.t_s > until:
                raise FlightError(f"arming: not within {sim_timeout_s:g} s; it said: "
                                  + "; ".join(self.statustext[-3:]))
        return self.t_s

    def position(self) -> tuple[float, float]:
        m = self.mav.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)
        if m is None:
            raise FlightError("no GLOBAL_POSITION_INT")
        return m.lat / 1e7, m.lon / 1e7

    def upload(self, items: list[tuple[int, float, float, float]]) -> None:
        """Upload a mission of (command, north m, east m, altitude m) from home; item 0 is home."""
        assert self.home is not None
        lat0, lon0 = self.home
        rows = [(mavutil.mavlink.MAV_CMD_NAV_WAYPOINT, 0.0, 0.0, 0.0), *items]
        self.mav.mav.mission_count_send(self.mav.target_system, self.mav.target_component, len(rows), 0)
        while True:
            m = self.wait_for(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"), "mission upload")
            if m.get_type() == "MISSION_ACK":
                if m.type != mavutil.mavlink.MAV_MISSION_ACCEPTED:
                    raise FlightError(f"mission refused (MAV_MISSION_RESULT {m.type})")
                return
            cmd, north, east, alt = rows[m.seq]
            lat = lat0 + math.degrees(north / EARTH_RADIUS_M)
            lon = lon0 + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
            self.mav.mav.mission_item_int_send(
                self.mav.target_system, self.mav.target_component, m.seq,
                mavutil.mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd, 0, 1, 0, 0, 0, 0,
                round(lat * 1e7), round(lon * 1e7), alt, 0)

    def wait_for(self, kinds: tuple[str, ...], what: str, sim_timeout_s: float = 30.0) -> Any:
        until = self.t_s + sim_timeout_s
        while True:
            m = self.poll()
            if m is not None and m.get_type() in kinds:
                return m
            if self.t_s > until:
                raise FlightError(f"{what}: no {' or '.join(kinds)} within {sim_timeout_s:g} s")


def fly(address: str, plan: str, altitude_m: float, hold_s: float, wall_timeout_s: float,
        stop: Callable[[], str] = lambda: "", arm_timeout_s: float = 180.0) -> Flight:
    """Fly ``plan`` (``hover``: take off to ``altitude_m``, hold ``hold_s``, land; ``mission``:
    the same altitude over a 10 m by 10 m dog-leg, then land) and return what happened.
    FlightError on any step that does not happen in time."""
    flight = Flight(plan)
    g = Gcs(address, wall_timeout_s, stop)
    try:
        g.connect()
        flight.events["connected"] = g.t_s
        flight.events["armed"] = g.arm("GUIDED", arm_timeout_s)
        flight.home = g.home = g.position()  # the EKF has its origin once it can arm
        if plan == "mission":
            g.upload([(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, altitude_m),
                      (mavutil.mavlink.MAV_CMD_NAV_WAYPOINT, 10.0, 0.0, altitude_m),
                      (mavutil.mavlink.MAV_CMD_NAV_WAYPOINT, 10.0, 10.0, altitude_m),
                      (mavutil.mavlink.MAV_CMD_NAV_LAND, 10.0, 10.0, 0.0)])
            flight.events["uploaded"] = g.t_s
            g.set_mode("AUTO")
            g.command(mavutil.mavlink.MAV_CMD_MISSION_START, 0, 0)
            flight.events["mission_started"] = g.t_s
            flight.events["item3_reached"] = g.wait("waypoint 3", lambda: 3 in g.reached, 120.0)
        else:
            g.command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude_m)
            flight.events["takeoff_reached"] = g.wait("take-off", lambda: g.alt_m >= 0.95 * altitude_m, 60.0)
            flight.events["hold_start"] = g.t_s
            end = g.t_s + hold_s
            while g.t_s < end:
                if g.poll() is not None:
                    flight.hold_alt_m.append(g.alt_m)
            flight.events["hold_end"] = g.t_s
            g.set_mode("LAND")
            flight.events["land_start"] = g.t_s
        flight.events["disarmed"] = g.wait("landing and disarming", lambda: not g.armed, 120.0)
        return flight
    except FlightError as exc:
        flight.error = str(exc)
        exc.flight = flight
        raise
    finally:
        flight.reached, flight.said = list(g.reached), list(g.said)
        g.close()
