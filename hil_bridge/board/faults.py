"""Faults on schedule (``[[faults]]``): what fails, from which tick to which, for any controller.

Each fault has a window, ``start`` to ``end`` (``start_tick``/``end_tick`` or ``start_s``/``end_s``,
one of each): it acts on ticks ``start <= k < end``, where a time becomes the tick
``round(t * control_rate_hz)``. Kinds:

- ``motor``: motor ``motor`` (1-based, the plant's numbering) gives ``efficiency`` (0-1) of its
  thrust (the plant's :class:`~hil_bridge.core.protocols.MotorFaults` hook).
- ``sensor``: sensor ``sensor`` (``imu``, ``mag``, ``baro``, ``gps``) is ``stuck`` (it repeats the
  value it read at the fault's first tick), ``dropout`` (it sends nothing: PX4 gets no update of
  its group; our controller reads the signal's ``safe_value``), ``bias`` (``bias`` added, one value
  for all its signals or one per signal) or ``noise`` (white noise of ``noise_std`` rms added).
- ``gps_jump``: the GPS position jumps by ``offset_ned_m`` (north, east, down, metres).
- ``link``: an outage of the link's ``direction`` (``up``, ``down`` or ``both``): every frame sent
  in the window is lost, and the receiver does what ``link.DIR.on_missing`` says.

Everything is decided by tick, and the noise draws from a generator of the run's seed
(:func:`fault_rng`), so a lockstep run with faults is as reproducible as one without. Which
signals a sensor is made of is the path's business: on our links the plant names them
(:class:`~hil_bridge.core.protocols.SensorFaults`); over MAVLink they are HIL_SENSOR's groups
(:data:`HIL_SENSORS`); to ArduPilot, the fields of its JSON state (:data:`ARDUPILOT_SENSORS`).
This module holds the logic; the cores and the MAVLink and ArduPilot loops call it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil_bridge.core.errors import ConfigError
from hil_bridge.core.protocols import ArduPilotState, Px4Sample
from hil_bridge.core.tables import build, plain

SENSORS = ("imu", "mag", "baro", "gps")
SENSOR_MODES = ("stuck", "dropout", "bias", "noise")
DIRECTIONS = ("up", "down", "both")
UNSET = -1

HIL_SENSORS: Mapping[str, tuple[str, ...]] = {
    "imu": ("xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro"),
    "mag": ("xmag", "ymag", "zmag"),
    "baro": ("abs_pressure",),
    "gps": ("north", "east", "down"),
}
"""The signals of each sensor over MAVLink, in HIL_SENSOR's units (m/s^2, rad/s, gauss, hPa) and,
for the GPS, metres north, east, down of its position."""


@dataclass(frozen=True)
class Window:
    """When a fault acts: from its start (a tick, or a time in s) to its end, excluded. Exactly
    one of ``start_tick`` and ``start_s`` is given, and one of ``end_tick`` and ``end_s``
    (:data:`UNSET` marks the other)."""

    kind: str
    start_tick: int = field(default=UNSET, metadata={"min": 0})
    start_s: float = field(default=float(UNSET), metadata={"min": 0.0})
    end_tick: int = field(default=UNSET, metadata={"min": 0})
    end_s: float = field(default=float(UNSET), metadata={"min": 0.0})


@dataclass(frozen=True)
class MotorFault(Window):
    motor: int = field(default=1, metadata={"min": 1})
    """The plant's motor, 1-based (the multirotor: input ``mN``)."""
    efficiency: float = field(default=0.0, metadata={"min": 0.0, "max": 1.0})
    """The fraction of its thrust the motor still gives."""


@dataclass(frozen=True)
class SensorFault(Window):
    sensor: str = field(default="gps", metadata={"choices": SENSORS})
    mode: str = field(default="dropout", metadata={"choices": SENSOR_MODES})
    bias: tuple[float, ...] = ()
    """``bias``: added to the sensor's signals, in their units (one value for all, or one each)."""
    noise_std: tuple[float, ...] = ()
    """``noise``: rms of the white noise added, in the signals' units (one for all, or one each)."""


@dataclass(frozen=True)
class GpsJump(Window):
    offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The jump of the GPS position: north, east, down (m)."""


@dataclass(frozen=True)
class LinkOutage(Window):
    direction: str = field(default="both", metadata={"choices": DIRECTIONS})


KINDS: Mapping[str, type[Window]] = {"motor": MotorFault, "sensor": SensorFault, "gps_jump": GpsJump,
                                     "link": LinkOutage}


@dataclass(frozen=True)
class Fault:
    """One scheduled fault: its spec and its window in ticks, ``start <= k < end``."""

    spec: Window
    start: int
    end: int

    @property
    def kind(self) -> str:
        return self.spec.kind

    def active(self, tick: int) -> bool:
        return self.start <= tick < self.end

    def describe(self) -> dict[str, Any]:
        """The fault's fields for events.jsonl (the window's unset keys left out)."""
        fields = plain(self.spec)
        return {k: v for k, v in fields.items() if not (k in ("start_tick", "start_s", "end_tick", "end_s")
                                                       and v == UNSET)}


def parse_faults(raw: Any, src: str, control_rate_hz: int, ticks: int) -> tuple[Fault, ...]:
    """``[[faults]]`` (a list of tables) as scheduled faults; ConfigError naming
    ``faults[i].KEY`` and what is expected."""
    if not isinstance(raw, list) or not all(isinstance(t, dict) for t in raw):
        raise ConfigError(src, "faults", f"expected an array of tables ([[faults]] with kind, start, end), "
                          f"got {raw!r}")
    out = []
    for i, table in enumerate(raw):
        key = f"faults[{i}]"
        kind = table.get("kind")
        if kind not in KINDS:
            raise ConfigError(src, f"{key}.kind", f"expected one of {', '.join(KINDS)}, got {kind!r}")
        spec = build(KINDS[kind], table, key, src)
        start = _tick(spec, "start", key, src, control_rate_hz)
        end = _tick(spec, "end", key, src, control_rate_hz)
        if end <= start:
            raise ConfigError(src, f"{key}.end_{'tick' if spec.end_tick != UNSET else 's'}",
                              f"expected an end after the start (tick {start}), got tick {end}")
        if start >= ticks:
            raise ConfigError(src, f"{key}.start_{'tick' if spec.start_tick != UNSET else 's'}",
                              f"expected a start within the run ({ticks} ticks), got tick {start}")
        if isinstance(spec, SensorFault):
            if spec.mode == "bias" and not spec.bias:
                raise ConfigError(src, f"{key}.bias", "expected a list of numbers for mode = \"bias\"")
            if spec.mode == "noise" and not spec.noise_std:
                raise ConfigError(src, f"{key}.noise_std", "expected a list of numbers for mode = \"noise\"")
            if any(v < 0 for v in spec.noise_std):
                raise ConfigError(src, f"{key}.noise_std",
                                  f"expected values >= 0, got {list(spec.noise_std)}")
            for name in ("bias", "noise_std"):
                if getattr(spec, name) and spec.mode != {"bias": "bias", "noise_std": "noise"}[name]:
                    raise ConfigError(src, f"{key}.{name}", f"expected no {name} with mode = {spec.mode!r}")
            if spec.sensor == "gps" and spec.mode == "bias":
                raise ConfigError(src, f"{key}.mode", "expected stuck, dropout or noise for the GPS "
                                  "(a GPS bias is kind = \"gps_jump\", with offset_ned_m)")
        out.append(Fault(spec, start, end))
    return tuple(out)


def _tick(spec: Window, which: str, key: str, src: str, rate: int) -> int:
    tick, t = getattr(spec, f"{which}_tick"), getattr(spec, f"{which}_s")
    if (tick == UNSET) == (t == UNSET):
        raise ConfigError(src, f"{key}.{which}_tick", f"expected either {which}_tick or {which}_s "
                          "(one of them)")
    return int(tick) if tick != UNSET else round(t * rate)


def check_sizes(faults: Sequence[Fault], sizes: Mapping[str, int], src: str, where: str) -> None:
    """Every sensor fault's bias and noise: one value, or one per signal of its sensor
    (``sizes``: sensor -> signal count on this path, ``where`` names the path)."""
    for i, f in enumerate(faults):
        if not isinstance(f.spec, SensorFault):
            continue
        if f.spec.sensor not in sizes:
            raise ConfigError(src, f"faults[{i}].sensor", f"expected a sensor {where} has: "
                              f"{', '.join(sizes) or '(none)'}; got {f.spec.sensor!r}")
        n = sizes[f.spec.sensor]
        for name in ("bias", "noise_std"):
            values = getattr(f.spec, name)
            if values and len(values) not in (1, n):
                raise ConfigError(src, f"faults[{i}].{name}", f"expected 1 value or {n} (one per signal "
                                  f"of the {f.spec.sensor} {where}), got {len(values)}")


def fault_rng(seed: int) -> np.random.Generator:
    """The faults' own generator: the fifth stream of the run's seed (the nodes' four are
    :func:`hil_bridge.run.offline.node_rngs`), so adding a fault changes no other draw."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(5)[4])


class FaultSchedule:
    """The faults of one run, by tick. :meth:`changes` says what starts and ends at a tick (for
    events.jsonl); the queries say what is in force."""

    def __init__(self, faults: Sequence[Fault]) -> None:
        self.faults = tuple(faults)
        self.motors = [f for f in self.faults if isinstance(f.spec, MotorFault)]
        self.links = [f for f in self.faults if isinstance(f.spec, LinkOutage)]
        self.sensing = [f for f in self.faults if isinstance(f.spec, (SensorFault, GpsJump))]
        self._edges = {f.start for f in self.faults} | {f.end for f in self.faults}

    def __bool__(self) -> bool:
        return bool(self.faults)

    def changes(self, tick: int) -> list[dict[str, Any]]:
        """The events of ``tick``: ``fault_start`` and ``fault_end``, each naming its fault."""
        if tick not in self._edges:
            return []
        out = []
        for i, f in enumerate(self.faults):
            if f.end == tick:
                out.append({"event": "fault_end", "fault": i, "tick": tick, **f.describe()})
            if f.start == tick:
                out.append({"event": "fault_start", "fault": i, "tick": tick, **f.describe()})
        return out

    def motor_efficiency(self, tick: int, motors: int) -> list[float] | None:
        """Each motor's thrust efficiency at ``tick`` (the product of the faults on it), if it
        changes at this tick (the first tick counts as a change), else None."""
        if tick != 0 and tick not in self._edges:
            return None
        eff = [1.0] * motors
        for f in self.motors:
            if f.active(tick):
                spec: Any = f.spec
                eff[spec.motor - 1] *= spec.efficiency
        return eff

    def link_out(self, tick: int, direction: str) -> bool:
        """Whether the frame sent at ``tick`` in ``direction`` (``up``, ``down``) is lost."""
        return any(f.active(tick) and f.spec.direction in (direction, "both")  # type: ignore[attr-defined]
                   for f in self.links)


class SignalFaults:
    """Sensor faults and GPS jumps on one vector of measured signals.

    ``groups``: sensor -> the indices of its signals in the vector; ``position_ned``: the
    indices of north, east and down (where a GPS jump lands), with their sign (+1: the signal is
    north/east/down; -1: it is south/west/up), or None where the path has no GPS position.
    """

    def __init__(self, schedule: FaultSchedule, groups: Mapping[str, Sequence[int]],
                 position_ned: Sequence[tuple[int, float]] | None, rng: np.random.Generator) -> None:
        self.schedule, self.groups, self.position_ned, self.rng = schedule, groups, position_ned, rng
        self._stuck: dict[int, list[float]] = {}

    def __call__(self, tick: int, values: Sequence[float]) -> tuple[list[float], set[str]]:
        """(the values with every fault in force at ``tick`` applied, the sensors that drop out)."""
        out = list(values)
        dropped: set[str] = set()
        for i, f in enumerate(self.schedule.sensing):
            if not f.active(tick):
                self._stuck.pop(i, None)
                continue
            spec = f.spec
            if isinstance(spec, GpsJump):
                if self.position_ned is not None:
                    for (j, sign), d in zip(self.position_ned, spec.offset_ned_m):
                        out[j] += sign * d
                continue
            assert isinstance(spec, SensorFault)
            idx = self.groups[spec.sensor]
            if spec.mode == "dropout":
                dropped.add(spec.sensor)
            elif spec.mode == "stuck":
                held = self._stuck.setdefault(i, [out[j] for j in idx])
                for j, v in zip(idx, held):
                    out[j] = v
            else:
                amounts = spec.bias if spec.mode == "bias" else spec.noise_std
                per = amounts if len(amounts) == len(idx) else [amounts[0]] * len(idx)
                for j, a in zip(idx, per):
                    out[j] += a if spec.mode == "bias" else a * float(self.rng.standard_normal())
        return out, dropped


_HIL_INDEX = {name: i for i, name in enumerate(n for group in HIL_SENSORS.values() for n in group)}
HIL_GROUPS = {s: [_HIL_INDEX[n] for n in names] for s, names in HIL_SENSORS.items()}
"""Each sensor's indices in the vector :class:`Px4Faults` builds of a :data:`Px4Sample`."""


class Px4Faults:
    """Sensor faults and GPS jumps on what a plant sends PX4 (a :class:`Px4Sample`): the
    sensors are HIL_SENSOR's groups (:data:`HIL_SENSORS`) and the GPS's position, moved in
    degE7 and mm. Who sends it turns a dropped sensor into cleared ``fields_updated`` bits."""

    def __init__(self, schedule: FaultSchedule, seed: int) -> None:
        self.schedule = schedule
        north_east_down = [(j, 1.0) for j in HIL_GROUPS["gps"]]
        self.signals = SignalFaults(schedule, HIL_GROUPS, north_east_down, fault_rng(seed))
        self._stuck_gps: dict[str, int] | None = None

    def __call__(self, tick: int, s: Px4Sample) -> tuple[Px4Sample, set[str]]:
        """(the sample with the faults in force at ``tick`` applied, the sensors that drop out)."""
        sensor = s["sensor"]
        flat = [*sensor["accel_frd"], *sensor["gyro_frd"], *sensor["mag_frd_gauss"],
                sensor["abs_pressure_hpa"], 0.0, 0.0, 0.0]  # then the GPS's shift north, east, down (m)
        out, dropped = self.signals(tick, flat)
        gps = dict(s["gps"])
        n, e, d = out[-3:]
        if n or e or d:  # a jump or noise on the GPS position (m)
            dlat, dlon = ned_offset_deg(gps["lat"] / 1e7, n, e)
            gps["lat"] += round(dlat * 1e7)
            gps["lon"] += round(dlon * 1e7)
            gps["alt"] -= round(d * 1000)
        if any(f.active(tick) and isinstance(f.spec, SensorFault) and f.spec.sensor == "gps"
               and f.spec.mode == "stuck" for f in self.schedule.sensing):
            if self._stuck_gps is None:
                self._stuck_gps = gps
            gps = self._stuck_gps
        else:
            self._stuck_gps = None
        sample: Px4Sample = {**s, "gps": gps,
                             "sensor": {**sensor, "accel_frd": tuple(out[0:3]), "gyro_frd": tuple(out[3:6]),
                                        "mag_frd_gauss": tuple(out[6:9]), "abs_pressure_hpa": out[9]}}
        return sample, dropped


ARDUPILOT_SENSORS: Mapping[str, tuple[str, ...]] = {
    "imu": ("accel_x", "accel_y", "accel_z", "gyro_x", "gyro_y", "gyro_z"),
    "gps": ("north", "east"),
}
"""The signals of each sensor ArduPilot's JSON state carries: the IMU's ``accel_body`` (m/s^2)
and ``gyro`` (rad/s), body FRD; the GPS as the horizontal ``position`` (m north, east), which
ArduPilot's SITL GPS reads. Its magnetometer and barometer it computes itself from the state
(the attitude, the position's height), and every state must carry the IMU: what else a fault
would need is refused by the config check (:func:`hil_bridge.config._check_ardupilot_faults`)."""
_AP_GROUPS = {"imu": [0, 1, 2, 3, 4, 5], "gps": [6, 7]}


class ArduPilotFaults:
    """Sensor faults and GPS jumps on the state a plant sends ArduPilot (an
    :class:`ArduPilotState`): the IMU's fields, and the GPS as the position north and east
    (:data:`ARDUPILOT_SENSORS`). A jump's down offset is applied too, though the config check
    refuses one (ArduPilot's barometer reads the same height)."""

    def __init__(self, schedule: FaultSchedule, seed: int) -> None:
        self.signals = SignalFaults(schedule, _AP_GROUPS, [(6, 1.0), (7, 1.0), (8, 1.0)], fault_rng(seed))

    def __call__(self, tick: int, s: ArduPilotState) -> ArduPilotState:
        """The state with the faults in force at ``tick`` applied (no sensor drops out here)."""
        n, e, d = s["position"]
        out, _ = self.signals(tick, [*s["accel_body"], *s["gyro"], n, e, d])
        return {**s, "accel_body": (out[0], out[1], out[2]), "gyro": (out[3], out[4], out[5]),
                "position": (out[6], out[7], out[8])}


def ned_offset_deg(lat_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
    """A flat-earth offset (m) as (latitude, longitude) degrees at ``lat_deg`` (WGS-84 radius)."""
    r = 6_378_137.0
    return math.degrees(north_m / r), math.degrees(east_m / (r * math.cos(math.radians(lat_deg))))
