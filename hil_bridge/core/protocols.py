"""The plugin contract: what the bridge expects of a plant model and of a control law, and the
optional hooks either may offer. This module is the one place they are written down.

The bridge knows plants and laws only through these protocols and a registry key or dotted path in
the configuration (``plant.model = "mypkg.mymod:MyPlant"``; :mod:`hil_bridge.core.registry`). Both
are *pure cores*: state goes in and comes out; they hold no clock and do no I/O, so the same
objects run offline, across two processes, and against a foreign peer. A minimal plant and law,
a first-order lag under a proportional law, are in :mod:`hil_bridge.core.example`; the README's
"Writing your own plant and law" walks through them.

Required: :class:`PlantModel` and :class:`ControlLaw` (checked by name when a config is loaded:
a class that lacks a member is refused, exit 2, naming ``plant.model`` or ``controller.law``).

Optional hooks, each a protocol below, found through :func:`hook` and nowhere else:

========================  ======  ====================================================================
protocol                  on      what the bridge does with it
========================  ======  ====================================================================
:class:`ChecksConfig`     either  ``check_config(resolved, src)``: cross-key checks at load time
:class:`AdvancesTimeline` plant   ``advance_timeline(x, timeline, tick)``: a tick cut into stretches
                                  in one call (else ``advance`` once per stretch)
:class:`RecordsExtras`    law     ``extras`` + ``extras_row(state)``: internal values in the record
                                  (they may also name a tuning axis' reference, ``AXIS_ref``)
:class:`Summarizes`       plant   ``summarize(plant, ctrl, resolved, n)``: sections of summary.json
:class:`Plots`            plant   ``plots(plant, ctrl, summary, run_dir)``: figures of ``hil report``
:class:`Px4Plant`         plant   serve PX4's simulator interface (``transport = "mavlink"``)
:class:`Px4Law`           law     play the autopilot's part against a :class:`Px4Plant`
:class:`ArduPilotPlant`   plant   serve ArduPilot's JSON physics backend (``transport = "ardupilot"``)
:class:`OperatingRef`     law     ``operating_reference()``: the constant reference ``hil linear``
                                  linearises about (else the reference at t = 0, held)
:class:`SmoothPart`       law     ``smooth_equivalent()``: the same law without its terms that have no
                                  slope, for linearising (SMC: its sign(s) switching)
:class:`MotorFaults`      plant   ``motor_count`` + ``set_motor_efficiency(eff)``: a ``motor`` fault of
                                  ``[[faults]]`` (:mod:`hil_bridge.board.faults`)
:class:`SensorFaults`     plant   ``sensor_signals`` + ``position_enu``: which outputs each sensor
                                  measures, for ``sensor`` and ``gps_jump`` faults on our links
:class:`Tunes`            law     ``tunables()`` + ``set_tunable(name, value)``: parameters the live view
                                  may change while the loop runs (``hil run --live``), applied at a tick
========================  ======  ====================================================================

Fused compiled loops of one plant and one law are not a hook on either: they are a
:class:`Pairing`, registered in its own package (:func:`hil_bridge.core.registry.pairing`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple, Protocol, TypedDict, TypeVar, cast

import numpy as np

from hil_bridge.core.signals import SignalTable

if TYPE_CHECKING:
    from hil_bridge.core.airframes import Px4Vehicle
    from hil_bridge.core.records import Record

ConfigTypes = Mapping[str, "type | Mapping[str, type]"]
"""Sub-table name -> frozen dataclass, or -> {kind: dataclass} for a table chosen by its ``kind``."""

Parts = Mapping[str, Any]
"""A plugin's config sub-tables, built from its :meth:`PlantModel.config_types`: name -> instance of
the dataclass declared for it (each plugin knows its own types; the bridge only passes them on)."""

Timeline = list[tuple[int, list[float]]]
"""[(first sub-step of the tick, input held from there)], starting at 0."""

S = TypeVar("S")
"""A control law's own state: the bridge only hands it back to the law."""


class PlantModel(Protocol):
    """A plant: signal tables (names and units, in order), a parameter set from the config, and
    a pure step. Time is the tick count; ``dt_s / substeps`` is one integration step (s)."""

    state: ClassVar[SignalTable]
    """What :meth:`advance` integrates (recorded every tick)."""
    inputs: ClassVar[SignalTable]
    """The actuator inputs, as the controller's commands arrive through the command chain."""
    outputs: ClassVar[SignalTable]
    """What :meth:`measure` returns, before the plant board's sensors and DACs."""
    extras: ClassVar[SignalTable]
    """Derived values recorded each tick (:meth:`extras_row`); may be empty."""

    @classmethod
    def config_types(cls, raw: Mapping[str, Any]) -> ConfigTypes:
        """The dataclass of each ``[plant.NAME]`` sub-table (``raw``: the plant's TOML table)."""
        ...

    def __init__(self, parts: Parts, dt_s: float, substeps: int, rng: np.random.Generator) -> None: ...

    def initial_state(self) -> list[float]: ...

    def advance(self, x: Sequence[float], u: Sequence[float], tick: int, first: int = 0,
                count: int | None = None) -> list[float]:
        """Integrate sub-steps ``first .. first + count - 1`` of ``tick`` (default: all) with ``u`` held.

        The bridge splits a tick where a command changes (a delayed frame, a PWM edge).
        """
        ...

    def measure(self, x: Sequence[float], tick: int) -> list[float]:
        """The outputs at ``tick``, in the order of ``outputs``."""
        ...

    def extras_row(self, x: Sequence[float], u: Sequence[float], tick: int) -> list[float]:
        """Derived values worth recording at ``tick`` (e.g. rotor commands), in the order of ``extras``."""
        ...

    def safe_input(self) -> list[float]:
        """The input that puts the actuators in their safe state (motors off, PWM off)."""
        ...


class ControlLaw(Protocol[S]):
    """A control law: a pure step from (its state, measurement, reference, time) to (its new
    state, command). ``dt_s`` is the control tick (s)."""

    inputs: ClassVar[SignalTable]
    """The measurements it reads, as the controller board's ADCs deliver them."""
    outputs: ClassVar[SignalTable]
    """The commands it returns."""
    references: ClassVar[SignalTable]
    """Its reference signals; ``AXIS_ref`` is the reference of plant state ``AXIS`` (tracking
    metrics, tuning)."""

    @classmethod
    def config_types(cls, raw: Mapping[str, Any]) -> ConfigTypes:
        """The dataclass of each ``[controller.NAME]`` sub-table."""
        ...

    def __init__(self, parts: Parts, dt_s: float, rng: np.random.Generator) -> None: ...

    def initial_state(self) -> S: ...

    def reference(self, t: float) -> list[float]:
        """The reference at time ``t`` (s), in the order of ``references``."""
        ...

    def step(self, state: S, y: Sequence[float], ref: Sequence[float], t: float) -> tuple[S, list[float]]:
        """(state, measurement, reference, time in s) -> (new state, command)."""
        ...


# -- optional hooks --------------------------------------------------------------------------------


class ChecksConfig(Protocol):
    """A plant or a law with checks across keys that field constraints cannot express."""

    @classmethod
    def check_config(cls, resolved: Mapping[str, Any], src: str) -> None:
        """Raise :class:`hil_bridge.core.errors.ConfigError` (``src``, the dotted key, what is
        expected) on a bad combination in the resolved (plain) configuration."""
        ...


class AdvancesTimeline(Protocol):
    """A plant that steps a tick cut into stretches (a delayed frame, a PWM edge) in one call."""

    def advance_timeline(self, x: Sequence[float], timeline: Sequence[tuple[int, Sequence[float]]],
                         tick: int) -> list[float]:
        """What ``advance`` once per stretch of ``timeline`` would return (:data:`Timeline`)."""
        ...


class RecordsExtras(Protocol):
    """A law that records internal values beside its inputs, references and outputs."""

    extras: ClassVar[SignalTable]

    def extras_row(self, state: Any) -> list[float]:
        """The values of ``extras`` in the law's state after a step."""
        ...


class Summarizes(Protocol):
    """A plant with its own sections of ``summary.json`` (the filter's THD against IEEE 519)."""

    @classmethod
    def summarize(cls, plant: Record, ctrl: Record | None, resolved: Mapping[str, Any],
                  n: int) -> dict[str, Any]:
        """Sections from the first ``n`` rows of both records (mapped read-only) and the run's
        resolved configuration."""
        ...


class Plots(Protocol):
    """A plant with its own figures in ``hil report``."""

    @classmethod
    def plots(cls, plant: Record, ctrl: Record | None, summary: Mapping[str, Any],
              run_dir: Path) -> list[Path]:
        """Write figures into ``run_dir``; return their paths."""
        ...


class OperatingRef(Protocol):
    """A law that names the constant reference to linearise it about (``hil linear``)."""

    def operating_reference(self) -> list[float]:
        """The reference, in the order of ``references``, held constant (e.g. hover)."""
        ...


class SmoothPart(Protocol):
    """A law with terms that have no slope where it is linearised (a relay, a sign function)."""

    def smooth_equivalent(self) -> tuple[Any, str] | None:
        """The same law with those terms taken out, and a sentence naming what was left out; or
        None if, as configured, it has none."""
        ...


@dataclass(frozen=True)
class Tunable:
    """One parameter a law offers to change online (:class:`Tunes`), with its limits."""

    name: str
    """Dotted, as in the config below ``[controller]``: ``params.x.kp``."""
    value: float
    """Its value now."""
    low: float
    high: float
    """Inclusive limits of a change (in ``unit``)."""
    unit: str = "1"
    kind: str = "float"
    """``float`` or ``int``: a value of another type is refused."""
    live: bool = True
    """Whether it may change while the loop runs (else it is listed, and a change refused)."""

    def problem(self, value: object) -> str | None:
        """Why ``value`` cannot be this parameter's new value, or None if it can."""
        if not self.live:
            return f"{self.name} cannot change while the loop runs (it is set in the config)"
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                self.kind == "int" and not isinstance(value, int)):
            return f"{self.name} expects {'an integer' if self.kind == 'int' else 'a number'}, got {value!r}"
        if not math.isfinite(value) or not self.low <= value <= self.high:
            return f"{self.name} expects a value in [{self.low:g}, {self.high:g}] {self.unit}, got {value!r}"
        return None


class Tunes(Protocol):
    """A law whose parameters may change while it runs: the live view lists them with their
    limits, a change reaches the node and is applied before the law's step of one tick (recorded
    in ``events.jsonl`` with that tick, so ``hil sim --replay`` applies it at the same tick)."""

    def tunables(self) -> list[Tunable]:
        """Every parameter listed, with its value now; those with ``live=False`` only shown."""
        ...

    def set_tunable(self, name: str, value: float) -> None:
        """Take ``value`` (checked against :meth:`Tunable.problem` before) from the next step on."""
        ...


class Px4SensorSample(TypedDict):
    """HIL_SENSOR's quantities, PX4's frames and units."""

    accel_frd: tuple[float, ...]
    """Specific force, body FRD (m/s^2)."""
    gyro_frd: tuple[float, ...]
    """Body rates, FRD (rad/s)."""
    mag_frd_gauss: tuple[float, ...]
    abs_pressure_hpa: float
    pressure_alt_m: float
    temperature_c: float


class Px4Sample(TypedDict):
    """What a plant sends PX4 for one step (:meth:`Px4Plant.px4_sample`)."""

    sensor: Px4SensorSample
    gps: dict[str, int]
    """HIL_GPS's fields (degE7, mm, cm/s, cdeg), with the GPS noise."""
    truth: dict[str, int]
    """The same fields without noise, for HIL_STATE_QUATERNION's position and velocity."""
    quaternion: tuple[float, ...]
    """Attitude, body FRD in NED, (w, x, y, z)."""
    rates_frd: tuple[float, ...]
    """Body rates, FRD (rad/s)."""
    accel_frd_mg: tuple[int, ...]
    """Specific force, body FRD (milli-g)."""


class Px4Plant(Protocol):
    """A plant that serves PX4's simulator interface (:mod:`hil_bridge.run.px4`): it turns its
    state into PX4's sensor messages, PX4's motor outputs into its inputs, and tells an
    autopilot what it needs to know of the airframe."""

    @property
    def px4_gps_rate_hz(self) -> float:
        """How often HIL_GPS is sent (Hz)."""
        ...

    def px4_sample(self, x: Sequence[float], u: Sequence[float]) -> Px4Sample:
        """HIL_SENSOR, HIL_GPS and ground-truth quantities for state ``x`` under input ``u``."""
        ...

    def from_px4(self, controls: Sequence[float]) -> list[float]:
        """HIL_ACTUATOR_CONTROLS' 16 controls (PX4's motor order, normalised) as this plant's inputs."""
        ...

    @classmethod
    def px4_vehicle(cls, parts: Parts) -> Px4Vehicle:
        """What an autopilot knows of this airframe (its local origin; how a body wrench becomes
        PX4's motor outputs), from the plant's config sub-tables alone: our controller asks it
        without building the plant."""
        ...


class ArduPilotState(TypedDict):
    """What a plant sends ArduPilot's JSON backend for one frame (the timestamp aside), in its
    frames (NED, body FRD) and units (libraries/SITL/examples/JSON/readme.md in ArduPilot)."""

    gyro: tuple[float, float, float]
    """Body rates, FRD (rad/s)."""
    accel_body: tuple[float, float, float]
    """Specific force, body FRD (m/s^2): about (0, 0, -9.81) at rest."""
    position: tuple[float, float, float]
    """North, east, down from the local origin, ArduPilot's home (m)."""
    velocity: tuple[float, float, float]
    """North, east, down (m/s)."""
    quaternion: tuple[float, float, float, float]
    """Attitude, body FRD in NED, (w, x, y, z)."""


class ArduPilotPlant(Protocol):
    """A plant that serves ArduPilot's JSON physics backend (:mod:`hil_bridge.run.ardupilot`):
    ArduPilot's servo outputs in, its state out, one frame at a time."""

    def ardupilot_state(self, x: Sequence[float], u: Sequence[float]) -> ArduPilotState:
        """The state ArduPilot reads for plant state ``x`` under input ``u``."""
        ...

    def from_ardupilot(self, pwm_us: Sequence[int]) -> list[float]:
        """ArduPilot's servo outputs (PWM in microseconds, servo 1 first; 16 or 32 of them) as this
        plant's inputs. Any value a packet can carry (0 to 65535) must be taken."""
        ...


class VehicleTruth(NamedTuple):
    """A vehicle's ground truth as PX4's HIL_STATE_QUATERNION carries it, in our frames."""

    position_enu_m: tuple[float, float, float]
    """East, north, up from the local origin (m)."""
    attitude_rad: tuple[float, float, float]
    """ZYX Euler angles (phi, theta, psi) of body FLU in ENU (rad)."""
    velocity_enu_m_s: tuple[float, float, float]
    body_rates_flu_rad_s: tuple[float, float, float]
    """(p, q, r) about body FLU (rad/s)."""


class Px4Law(Protocol):
    """A law that can play the autopilot's part over MAVLink against a :class:`Px4Plant`."""

    def from_truth(self, truth: VehicleTruth) -> list[float]:
        """The law's measurement (its ``inputs``, in order) from the vehicle's ground truth."""
        ...

    def wrench(self, u: Sequence[float]) -> list[float]:
        """The law's command as a body wrench: (collective thrust N, torques about body FLU x, y,
        z in N m), for the plant's :meth:`Px4Vehicle.mix` to share out among its motors."""
        ...


class MotorFaults(Protocol):
    """A plant whose motors can lose thrust (``[[faults]]`` of ``kind = "motor"``).

    Example (a plant whose inputs are its motors' normalised commands)::

        motor_count: ClassVar[int] = 4

        def set_motor_efficiency(self, efficiency):
            self._scale = [math.sqrt(e) for e in efficiency]  # speed sqrt(e): thrust e

    and :meth:`PlantModel.advance` then uses ``_scale``. The bridge calls it at the first tick
    and at every tick where a motor fault starts or ends, before the tick's step."""

    motor_count: ClassVar[int]
    """How many motors ``[[faults]] motor = N`` may name (1 .. motor_count)."""

    def set_motor_efficiency(self, efficiency: Sequence[float]) -> None:
        """From now on motor ``i`` (0-based) gives ``efficiency[i]`` (0-1) of the thrust it would
        give healthy: the one parameter the bridge changes while a run goes on."""
        ...


class SensorFaults(Protocol):
    """A plant that says which of its outputs each sensor measures, so that ``[[faults]]`` can
    fail a sensor (``kind = "sensor"``) or make the GPS jump (``gps_jump``) on our links. (Over
    MAVLink the sensors are HIL_SENSOR's groups: no hook is needed.)"""

    sensor_signals: ClassVar[Mapping[str, tuple[str, ...]]]
    """Sensor name (``imu``, ``mag``, ``baro``, ``gps``) -> the names of the outputs it measures."""
    position_enu: ClassVar[tuple[str, str, str]]
    """The outputs that are the position east, north and up (m): where a GPS jump lands."""


# -- fused loops ------------------------------------------------------------------------------


class SwarmFlight(NamedTuple):
    """What a pairing's ``swarm(cfgs)`` returns: one offline run per configuration, flown at once
    (the tuner's batched swarm evaluation). It returns None for configurations it cannot fly that
    way; the tuner then runs them one by one."""

    states: np.ndarray
    """(runs, ticks, plant states): the plant state at the start of each tick."""
    references: np.ndarray
    """(runs, ticks, references + extras), as the law's record row has them."""
    commands: np.ndarray
    """(runs, ticks, law outputs)."""
    diverged: np.ndarray
    """(runs,) bool: the run's state or command went non-finite (it costs DIVERGED_COST)."""


@dataclass(frozen=True)
class Pairing:
    """Fused compiled loops for one plant and law (and their subclasses): the plant and the law in
    one numba loop, for speed. Optional: without one, everything runs through the cores.

    A pairing is found through the entry-point group ``hil.pairings``
    (:func:`hil_bridge.core.registry.pairing`), the entry point named
    ``plant.module:PlantClass+law.module:LawClass``. It lives in a package that may import both
    node packages (``pairings``); the bridge never imports it.
    """

    swarm: Callable[[Sequence[Any]], SwarmFlight | None] | None = None
    """Fly the offline runs of these configs (a PSO swarm) at once, or None if it cannot."""
    lane: Callable[[Any, Any], Any] | None = None
    """The compiled offline loop for (plant core, controller core), or None if it cannot serve
    their chains (:func:`hil_bridge.run.cores.simulate` then steps the cores from Python)."""
    lanes: Callable[[Sequence[tuple[Any, Any]]], Sequence[Any] | None] | None = None
    """Many offline runs at once (a sweep's points): for fresh (plant core, controller core)
    pairs, each run's loop (run on threads, so one that flies outside the GIL overlaps the
    others' Python), or None if it cannot fly them all (:func:`hil_bridge.run.cores.simulate_many`)."""


P = TypeVar("P")


@functools.cache
def members(protocol: type) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(attributes, methods) of a protocol, its own and its protocol bases': read from the
    class, so that the check and the documentation never disagree (once per protocol: every
    config a sweep makes resolves its classes, and each check asks for a dozen protocols')."""
    attrs: list[str] = []
    methods: list[str] = []
    for base in reversed(protocol.__mro__):
        if base is object or base.__module__ == "typing" or not getattr(base, "_is_protocol", False):
            continue
        for name, value in [*((n, None) for n in getattr(base, "__annotations__", {})),
                            *vars(base).items()]:
            if name.startswith("_") or name in attrs or name in methods:
                continue
            if value is None or isinstance(value, property):
                attrs.append(name)
            elif callable(value) or isinstance(value, (classmethod, staticmethod)):
                methods.append(name)
    return tuple(attrs), tuple(methods)


def lacks(obj: object, protocol: type) -> list[str]:
    """The members of ``protocol`` that ``obj`` (a plugin instance or class) does not have."""
    attrs, methods = members(protocol)
    out = [n for n in attrs if not hasattr(obj, n)]
    return out + [f"{n}()" for n in methods if getattr(obj, n, None) is None]


OPTIONAL: dict[str, tuple[type, ...]] = {
    "plant": (ChecksConfig, AdvancesTimeline, Summarizes, Plots, Px4Plant, MotorFaults, SensorFaults,
              ArduPilotPlant),
    "law": (ChecksConfig, RecordsExtras, Px4Law, OperatingRef, SmoothPart, Tunes),
}
"""The optional hooks of each kind of plugin (the table in this module's docstring)."""


def half_hook(kind: str, obj: object) -> str | None:
    """What ``obj`` has and lacks, if it has part of an optional hook of its ``kind`` but not all
    of it (``extras`` without ``extras_row``: surely a slip, which would otherwise fail mid-run);
    else None."""
    for protocol in OPTIONAL[kind]:
        missing = lacks(obj, protocol)
        attrs, methods = members(protocol)
        if missing and len(missing) < len(attrs) + len(methods):
            present = [n for n in attrs if n not in missing] + [f"{n}()" for n in methods
                                                                 if f"{n}()" not in missing]
            return (f"has {', '.join(present)} but no {', '.join(missing)} "
                    f"(hil_bridge.core.protocols.{protocol.__name__})")
    return None


def hook(obj: object, protocol: Callable[..., P]) -> P | None:
    """``obj`` (a plant or law, instance or class) as the optional ``protocol`` if it has all of
    its members, else None: the one way the bridge looks up an optional hook.

    (``protocol`` is typed as a callable because mypy takes no protocol class for ``type[P]``.)
    """
    if obj is None or lacks(obj, cast(type, protocol)):
        return None
    return cast(P, obj)


def law_extras(law: object) -> SignalTable:
    """The internal values a law (instance or class) records (:class:`RecordsExtras`), or none."""
    extras = hook(law, RecordsExtras)
    return extras.extras if extras is not None else SignalTable(())
