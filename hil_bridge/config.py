"""Configuration: TOML files loaded into frozen dataclasses, checked before anything starts.

Every error is one :class:`ConfigError` naming the file, the dotted key and what is expected.
Field constraints live in each dataclass field's metadata: ``min``, ``min_exclusive``, ``max``,
``choices``. Plants and laws declare the dataclasses of their own sub-tables
(``[plant.params]``, ``[controller.trajectory]``, ...) through ``config_types``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
import types
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil_bridge.board.chains import BoardProfile, CommandSpec, MeasureSpec, load_profile
from hil_bridge.board.converters import CONVERTER_BITS, ConverterSpec, PwmSpec
from hil_bridge.board.faults import (
    ARDUPILOT_SENSORS,
    HIL_SENSORS,
    Fault,
    GpsJump,
    MotorFault,
    SensorFault,
    check_sizes,
    parse_faults,
)
from hil_bridge.core import protocols, registry
from hil_bridge.core.constants import MODES
from hil_bridge.core.errors import ConfigError
from hil_bridge.core.panels import PanelSpec, checked_panels, resolved_panels
from hil_bridge.core.protocols import (
    ArduPilotPlant,
    ChecksConfig,
    ControlLaw,
    MotorFaults,
    PlantModel,
    Px4Law,
    Px4Plant,
    SensorFaults,
    hook,
    law_extras,
)
from hil_bridge.core.records import controller_layout, plant_layout
from hil_bridge.core.tables import build, build_parts, coerce, plain
from hil_bridge.link.endpoints import endpoint_problem
from hil_bridge.link.settings import LinkSection

MAX_CONTROL_RATE_HZ = 1_000_000
"""A tick is at least one frame each way and one step of the law. The fastest bare exchange here,
the unix socket busy-polling on two CPUs, manages about 150 000 round trips a second (``make
bench``, in the README), so 1 us per tick is already several times beyond what a tick can be
served at: a higher rate is a typo, not an experiment."""
MAX_PLANT_RATE_HZ = 100_000_000
"""10 ns sub-steps: a hundred times finer than the 1 us that resolves switching instants in the
SAPF configs. At the quadrotor's measured 5 us per RK4 sub-step, finer steps would run more
than 500 times slower than real time."""
MAX_PARTICLES = 1_000
"""The compiled swarm holds every particle's record at once (particles x ticks x columns x 8 bytes:
about 4.8 GB for 1 000 particles of the 20 s helix at 1 kHz, 30 columns); the literature's swarms
are 20-50 particles, so more than this is a typo."""
MAX_ITERATIONS = 100_000
"""At the helix's 0.3 s per offline run, 100 000 iterations of the default 20 particles take a week
on one CPU: beyond that is a typo, not a tuning."""
MAX_WORKERS = 1024
"""Worker processes on this machine (or tasks in flight on a scheduler): each is an interpreter of
about 100 MB, so 1024 already asks for 100 GB."""
RECORD_BUDGET_BYTES = 32 * 2**30
"""The largest run: ticks x record columns (both records) x 8 bytes. Records are written whole
into the run folder and ``hil report``/``compare``/``export`` read each whole into memory, so
32 GiB is already more than a bench PC's memory; it admits an hour of the quadrotor (60
columns) at 10 kHz (16 GiB) and the soak's hour at 1 kHz with room to spare."""


@dataclass(frozen=True)
class RunSection:
    duration_s: float = field(metadata={"min_exclusive": 0.0})
    """Simulated duration (s). At most :data:`RECORD_BUDGET_BYTES` of records: ticks x columns of
    both records x 8 bytes (about 20 hours of the quadrotor at 1 kHz, 2 at 10 kHz)."""
    control_rate_hz: int = field(metadata={"min": 1, "max": MAX_CONTROL_RATE_HZ})
    """Ticks per second (Hz), at most :data:`MAX_CONTROL_RATE_HZ` (1 MHz: 1 us per tick)."""
    name: str = "run"
    mode: str = field(default="lockstep", metadata={"choices": MODES})
    seed: int = field(default=0, metadata={"min": 0})
    out_dir: str = "runs"
    spin_us: int = field(default=200, metadata={"min": 0})
    """Realtime mode: sleep until this long before a deadline, then spin."""
    placement: str = field(default="same-cpu", metadata={"choices": ("same-cpu", "split", "os")})
    """Where ``hil run`` puts nodes whose ``cpu`` is -1: both on one CPU (measured fastest for the
    lockstep exchange on a 2-CPU machine), one per CPU, or wherever the OS likes."""

    @property
    def ticks(self) -> int:
        return round(self.duration_s * self.control_rate_hz)


COSTS = ("itae", "ise", "iae")


@dataclass(frozen=True)
class TuneSection:
    """``hil tune``: decision variables (any numeric config key, with bounds) and the cost."""

    variables: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    cost: str = field(default="itae", metadata={"choices": COSTS})
    axes: tuple[str, ...] = ("x", "y", "z", "psi")
    """The tracked axes whose cost is summed."""
    chattering_weight: float = field(default=0.0, metadata={"min": 0.0})
    """Penalty: weight times the mean chattering index of the commands."""
    overshoot_weight: float = field(default=0.0, metadata={"min": 0.0})
    """Penalty: weight times the largest step overshoot (%) of the axes."""
    thd_weight: float = field(default=0.0, metadata={"min": 0.0})
    """Penalty: weight times the THD (%) of ``thd_signal`` over the run's last 10-cycle window."""
    thd_signal: str = "i_s"
    """The plant state whose THD is penalised."""
    thd_fundamental_hz: float = field(default=50.0, metadata={"min_exclusive": 0.0})
    duration_s: float = field(default=0.0, metadata={"min": 0.0})
    """Length of each tuning run (0: the run's own ``run.duration_s``); the tuned config keeps
    the run's duration."""
    method: str = field(default="pso", metadata={"choices": ("pso", "de")})
    particles: int = field(default=20, metadata={"min": 2, "max": MAX_PARTICLES})
    iterations: int = field(default=30, metadata={"min": 1, "max": MAX_ITERATIONS})
    seed: int = field(default=0, metadata={"min": 0})
    inertia_start: float = field(default=0.9, metadata={"min": 0.0})
    inertia_end: float = field(default=0.4, metadata={"min": 0.0})
    c1: float = field(default=1.5, metadata={"min": 0.0})
    c2: float = field(default=1.5, metadata={"min": 0.0})
    constriction: bool = False
    """Use Clerc's constriction form (chi = 0.7298, c1 = c2 = 1.49618) instead of the schedule."""
    velocity_limit: float = field(default=0.2, metadata={"min_exclusive": 0.0, "max": 1.0})
    """Largest speed per iteration, as a fraction of each variable's range."""
    workers: int = field(default=2, metadata={"min": 1, "max": MAX_WORKERS})


BITS_OVERRIDE = {"min": 0, "max": CONVERTER_BITS["max"]}
"""``board.adc_bits``, ``board.dac_bits``: 0 (the profile's own), or a converter's resolution."""


@dataclass(frozen=True)
class BoardSection:
    profile: str = "ideal"
    """Converter figures and channel counts of both boards: ``ideal``, ``ds1104``, or a path."""
    warn_channels: bool = True
    """Warn when a config routes more signals through a converter than the board has channels."""
    adc_bits: int = field(default=0, metadata=BITS_OVERRIDE)
    """Resolution (bits) of every ADC of the profile, on both boards; 0: each keeps its own."""
    dac_bits: int = field(default=0, metadata=BITS_OVERRIDE)
    """Resolution (bits) of every DAC of the profile; 0: each keeps its own."""


@dataclass(frozen=True)
class NodeSection:
    """Fields common to both nodes; the model/law and its sub-tables are added by the loader."""

    cpu: int = field(default=-1, metadata={"min": -1})
    """Pin the process to this CPU (-1: leave it to the OS)."""
    rt_priority: int = field(default=0, metadata={"min": 0, "max": 99})
    """SCHED_FIFO priority (0: ordinary scheduling)."""


@dataclass(frozen=True)
class PlantSection(NodeSection):
    model: str = ""
    rate_hz: int = field(kw_only=True, metadata={"min": 1, "max": MAX_PLANT_RATE_HZ})
    """Plant integration rate (Hz), at most :data:`MAX_PLANT_RATE_HZ` (10 ns sub-steps). No
    default: it sets the sub-step, so a config says it."""
    parts: Mapping[str, Any] = field(default_factory=dict)

    @property
    def cls(self) -> type[PlantModel]:
        return registry.plant_class(self.model)


@dataclass(frozen=True)
class ControllerSection(NodeSection):
    law: str = ""
    parts: Mapping[str, Any] = field(default_factory=dict)

    @property
    def cls(self) -> type[ControlLaw[object]]:
        return registry.law_class(self.law)


# Keys that belong to one node's machine and may differ between the two ends of a link.
LOCAL_KEYS = frozenset({"board.warn_channels", "link.busy_poll", "link.endpoint", "link.signing_key_file",
                        "link.curve_secret_file", "link.curve_server_public_file", "link.curve_allowed_dir",
                        "link.insecure",
                        "plant.cpu", "plant.rt_priority", "controller.cpu", "controller.rt_priority",
                        "run.out_dir", "run.placement"})


@dataclass(frozen=True)
class Config:
    source: str
    run: RunSection
    link: LinkSection
    plant: PlantSection
    controller: ControllerSection
    board: BoardSection
    profile: BoardProfile
    measure: Mapping[str, MeasureSpec]
    """The chain of each plant output, in the order of the plant's outputs."""
    command: Mapping[str, CommandSpec]
    """The chain of each plant input, in the order of the plant's inputs."""
    warnings: tuple[str, ...]
    tune: TuneSection
    resolved: Mapping[str, Any]
    """The whole configuration with every default filled in, as plain TOML-able values."""
    faults: tuple[Fault, ...] = ()
    """``[[faults]]``, each with its window in ticks (:mod:`hil_bridge.board.faults`)."""
    panels: tuple[PanelSpec, ...] = ()
    """The live view's panels: ``[[live.panels]]``, else the plant's defaults
    (:mod:`hil_bridge.core.panels`)."""

    @property
    def substeps(self) -> int:
        return self.plant.rate_hz // self.run.control_rate_hz

    @property
    def dt_s(self) -> float:
        return 1.0 / self.run.control_rate_hz

    @property
    def resolved_shared(self) -> dict[str, Any]:
        """The resolved configuration less the keys local to one machine (:data:`LOCAL_KEYS`) and
        the live view's panels (what a page shows changes nothing in the run)."""
        return {s: ({k: v for k, v in t.items() if f"{s}.{k}" not in LOCAL_KEYS}
                    if isinstance(t, Mapping) else t)  # (``faults`` is a list of tables)
                for s, t in self.resolved.items() if s != "live"}

    @property
    def hash(self) -> str:
        """SHA-256 (first 16 hex digits) of :attr:`resolved_shared`: what both ends must agree on."""
        return hashlib.sha256(json.dumps(self.resolved_shared, sort_keys=True).encode()).hexdigest()[:16]


def _section(raw: Mapping[str, Any], name: str, src: str) -> dict[str, Any]:
    table = raw.get(name, {})
    if not isinstance(table, dict):
        raise ConfigError(src, name, f"expected a table, got {table!r}")
    return table


def from_dict(raw: Mapping[str, Any], src: str) -> Config:
    """A checked :class:`Config` from a parsed TOML document."""
    sections = ("run", "link", "plant", "controller", "board", "measure", "command", "tune", "faults",
                "live")
    for key in raw:
        if key not in sections:
            raise ConfigError(src, key, f"unknown section (expected one of {', '.join(sections)})")
    if "run" not in raw:
        raise ConfigError(src, "run", "missing section: expected [run] with duration_s and control_rate_hz")
    run = build(RunSection, _section(raw, "run", src), "run", src)
    for key in ("name", "out_dir"):  # both become parts of file names
        value = getattr(run, key)
        is_name = key == "name"
        if not value or "\0" in value or (is_name and "/" in value):
            raise ConfigError(src, f"run.{key}", f"expected a non-empty {'file' if is_name else 'folder'} "
                              f"name without {'/ or ' if is_name else ''}NUL characters, got {value!r}")
    link = build(LinkSection, _section(raw, "link", src), "link", src)

    nodes: dict[str, Any] = {}
    for name, section_cls, selector in (("plant", PlantSection, "model"),
                                        ("controller", ControllerSection, "law")):
        table = _section(raw, name, src)
        if not isinstance(table.get(selector), str):
            raise ConfigError(src, f"{name}.{selector}",
                              "missing value: expected a registry key or 'package.module:Class'")
        common = [f.name for f in dataclasses.fields(section_cls) if f.name != "parts"]
        scalars = {k: v for k, v in table.items() if k in common}
        section = build(section_cls, scalars, name, src)
        try:
            plugin = section.cls
        except LookupError as exc:
            raise ConfigError(src, f"{name}.{selector}", f"expected {exc}") from None
        parts = build_parts(plugin, table, name, src, common)
        nodes[name] = dataclasses.replace(section, parts=types.MappingProxyType(parts))

    plant, controller = nodes["plant"], nodes["controller"]
    _check_budget(run, plant.cls, controller.cls, src)
    if plant.rate_hz % run.control_rate_hz:
        raise ConfigError(src, "plant.rate_hz", f"expected a whole multiple of run.control_rate_hz "
                          f"({run.control_rate_hz} Hz), got {plant.rate_hz} Hz")
    ticks = run.duration_s * run.control_rate_hz
    if round(ticks) < 1:
        raise ConfigError(src, "run.duration_s", f"expected at least one control tick "
                          f"(1/{run.control_rate_hz} s), got {run.duration_s} s")
    if abs(ticks - round(ticks)) > 1e-9 * max(1.0, ticks):
        raise ConfigError(src, "run.duration_s", f"expected a whole number of control ticks "
                          f"(1/{run.control_rate_hz} s), got {run.duration_s} s = {ticks:g} ticks")

    for direction in ("up", "down"):
        spec = getattr(link, direction)
        problem = spec.check()
        if problem:
            raise ConfigError(src, f"link.{direction}", f"expected a possible loss model: {problem}")
        for name in ("delay_s", "jitter_s"):  # a frame held longer than the run never arrives
            if getattr(spec, name) > run.duration_s:
                raise ConfigError(src, f"link.{direction}.{name}", f"expected at most run.duration_s "
                                  f"({run.duration_s:g} s), got {getattr(spec, name):g} s")
    problem = endpoint_problem(link.transport, link.endpoint) if link.endpoint != "auto" else None
    if problem:
        raise ConfigError(src, "link.endpoint", f"expected auto, {problem}; got {link.endpoint!r}")
    if link.transport == "mavlink":
        _check_px4_pair(plant, controller, src)
        if link.up.on_missing != "hold":  # the autopilot's side reads HIL_SENSOR, not our chains
            raise ConfigError(src, "link.up.on_missing", "expected \"hold\" for transport = \"mavlink\": a "
                              "step without a new frame sends HIL_SENSOR with no field updated, and the "
                              f"autopilot keeps its last sensor values; got {link.up.on_missing!r}")
    if link.transport == "ardupilot":
        _check_ardupilot(run, plant, src)
    if link.busy_poll:
        if link.transport != "unix":
            raise ConfigError(src, "link.busy_poll", "expected false: busy polling is for transport = "
                              f"\"unix\" (this link is {link.transport!r})")
        if run.placement == "same-cpu":
            raise ConfigError(src, "link.busy_poll", "expected false with run.placement = \"same-cpu\": "
                              "two spinning nodes on one CPU starve each other (use placement \"split\")")
    if link.signing_key_file:
        if link.transport != "mavlink":
            raise ConfigError(src, "link.signing_key_file", "expected no key: signing is for transport = "
                              f"\"mavlink\" (this link is {link.transport!r})")
        from hil_bridge.link.mavlink_codec import load_signing_key
        try:
            load_signing_key(link.signing_key_file)
        except (OSError, ValueError) as exc:
            raise ConfigError(src, "link.signing_key_file", f"expected a readable key file: {exc}") from None
    _check_security(link, src)
    board_raw = _section(raw, "board", src)
    for key, kind in (("adc_bits", "ADC"), ("dac_bits", "DAC")):
        bits = board_raw.get(key, 0)
        if isinstance(bits, bool) or not isinstance(bits, int) or not 0 <= bits <= BITS_OVERRIDE["max"]:
            raise ConfigError(src, f"board.{key}", f"expected an integer from {CONVERTER_BITS['min']} to "
                              f"{BITS_OVERRIDE['max']} (the resolution of every {kind} of the board profile, "
                              f"in bits) or 0 (each {kind} keeps the profile's), got {bits!r}")
    board = build(BoardSection, board_raw, "board", src)
    try:
        profile = load_profile(board.profile)
    except FileNotFoundError as exc:
        raise ConfigError(src, "board.profile", f"expected {exc}") from None
    except OSError as exc:  # a directory, no permission
        raise ConfigError(src, "board.profile", f"expected a readable profile TOML file; "
                          f"{board.profile}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(src, "board.profile", f"expected a UTF-8 profile TOML file; {board.profile}: "
                          f"byte {exc.object[exc.start]:#04x} at offset {exc.start} is not UTF-8") from None
    if board.adc_bits:
        profile = dataclasses.replace(profile, adc={n: dataclasses.replace(c, bits=board.adc_bits)
                                                    for n, c in profile.adc.items()})
    if board.dac_bits:
        profile = dataclasses.replace(profile, dac={n: dataclasses.replace(c, bits=board.dac_bits)
                                                    for n, c in profile.dac.items()})
    plant_cls = plant.cls
    measure, measure_raw = _chains(raw, "measure", MeasureSpec, plant_cls.outputs.names, src)
    command, command_raw = _chains(raw, "command", CommandSpec, plant_cls.inputs.names, src)
    _check_converters(measure, command, profile, src, plant.rate_hz)

    resolved = {"run": plain(run), "link": plain(link), "board": plain(board),
                "measure": measure_raw, "command": command_raw}
    for name, section in nodes.items():
        flat = {k: v for k, v in plain(section).items() if k != "parts"}
        resolved[name] = {**flat, **plain(section.parts)}
    warnings = _channel_warnings(measure, command, profile) if board.warn_channels else ()
    warnings += _bits_warnings(board, measure, command)
    tune = _tune(raw, resolved, src)
    law_cls = controller.cls
    for plugin in (plant_cls, law_cls):  # a plugin's cross-key checks, e.g. one section against another
        checks = hook(plugin, ChecksConfig)
        if checks is not None:
            checks.check_config(resolved, src)
    if tune.variables:
        _check_tune_axes(tune, plant_cls, law_cls, src)
    if tune.variables:
        resolved["tune"] = {**plain(tune), "variables": {k: list(v) for k, v in tune.variables.items()}}
    faults = parse_faults(raw.get("faults", []), src, run.control_rate_hz, run.ticks)
    _check_faults(faults, plant_cls, link.transport, src)
    if faults:
        resolved["faults"] = [f.describe() for f in faults]  # (the window as given: unset keys left out)
    layouts = {"plant": plant_layout(plant_cls), "controller": controller_layout(law_cls)}
    panels = checked_panels(raw.get("live"), {r: lay.columns.names for r, lay in layouts.items()},
                            {r: lay.meta["groups"] for r, lay in layouts.items()}, resolved,
                            run.control_rate_hz, src)
    if "live" in raw:
        resolved["live"] = resolved_panels(panels)
    return Config(src, run, link, plant, controller, board, profile, measure, command, warnings, tune,
                  resolved, faults, tuple(panels))


def _check_faults(faults: tuple[Fault, ...], plant_cls: type[PlantModel], transport: str, src: str) -> None:
    """What each fault names exists on this plant and path: the motor (the plant's
    :class:`~hil_bridge.core.protocols.MotorFaults`), the sensor and its signal count (HIL_SENSOR's
    groups over MAVLink, else the plant's :class:`~hil_bridge.core.protocols.SensorFaults`)."""
    motors = hook(plant_cls, MotorFaults)
    sensors = hook(plant_cls, SensorFaults)
    for i, f in enumerate(faults):
        if isinstance(f.spec, MotorFault):
            if motors is None:
                raise ConfigError(src, f"faults[{i}].kind", f"expected a plant with motors that can fail "
                                  f"(hil_bridge.core.protocols.MotorFaults); {plant_cls.__name__} has none")
            if f.spec.motor > motors.motor_count:
                raise ConfigError(src, f"faults[{i}].motor", f"expected a motor 1 .. {motors.motor_count}, "
                                  f"got {f.spec.motor}")
        if (isinstance(f.spec, (SensorFault, GpsJump)) and transport != "mavlink" and sensors is None):
            raise ConfigError(src, f"faults[{i}].kind", f"expected a plant that names its sensors "
                              f"(hil_bridge.core.protocols.SensorFaults) for a {f.kind} fault; "
                              f"{plant_cls.__name__} does not")
    if transport == "mavlink":
        check_sizes(faults, {k: len(v) for k, v in HIL_SENSORS.items()}, src, "over MAVLink (HIL_SENSOR)")
    elif transport == "ardupilot":
        _check_ardupilot_faults(faults, src)
    elif sensors is not None:
        check_sizes(faults, {k: len(v) for k, v in sensors.sensor_signals.items()}, src,
                    f"of {plant_cls.__name__}")


def record_columns(plant_cls: type[PlantModel], law_cls: type[ControlLaw[object]]) -> int:
    """Columns of both records of a run (:func:`hil_bridge.core.records.plant_layout` and
    ``controller_layout``)."""
    return len(plant_layout(plant_cls).columns) + len(controller_layout(law_cls).columns)


def _check_budget(run: RunSection, plant_cls: type[PlantModel], law_cls: type[ControlLaw[object]],
                  src: str) -> None:
    columns = record_columns(plant_cls, law_cls)
    max_ticks = RECORD_BUDGET_BYTES // (8 * columns)
    ticks = run.duration_s * run.control_rate_hz  # a float: no overflow whatever the duration
    if not ticks <= max_ticks:
        raise ConfigError(src, "run.duration_s", f"expected at most {max_ticks / run.control_rate_hz:.6g} s "
                          f"at {run.control_rate_hz} Hz ({max_ticks} ticks x {columns} record columns x "
                          f"8 bytes = the {RECORD_BUDGET_BYTES // 2**30} GiB record budget), "
                          f"got {run.duration_s:g} s")


def _check_px4_pair(plant: PlantSection, controller: ControllerSection, src: str) -> None:
    """The MAVLink path serves PX4's simulator interface from the plant, and our MAVLink controller
    plays the autopilot's part with the law: both through the contract
    (:class:`~hil_bridge.core.protocols.Px4Plant`, :class:`~hil_bridge.core.protocols.Px4Law`)."""
    lacks = protocols.lacks(plant.cls, Px4Plant)
    if lacks:
        raise ConfigError(src, "plant.model", f"expected a plant that serves PX4 (with px4_sample, such "
                          f"as multirotor) for transport = \"mavlink\", got {plant.model!r}, which has no "
                          f"{', '.join(lacks)} (hil_bridge.core.protocols.Px4Plant)")
    lacks = protocols.lacks(controller.cls, Px4Law)
    if lacks:
        raise ConfigError(src, "controller.law", f"expected a law that can fly PX4's side (such as "
                          f"quadrotor_pid) for transport = \"mavlink\", got {controller.law!r}, which has "
                          f"no {', '.join(lacks)} (hil_bridge.core.protocols.Px4Law)")


def _check_ardupilot(run: RunSection, plant: PlantSection, src: str) -> None:
    """ArduPilot's JSON backend is served by the plant (:class:`~hil_bridge.core.protocols.ArduPilotPlant`),
    and ArduPilot sets the pace (its ``--speedup``): the plant steps once per frame."""
    lacks = protocols.lacks(plant.cls, ArduPilotPlant)
    if lacks:
        raise ConfigError(src, "plant.model", "expected a plant that serves ArduPilot (with "
                          "ardupilot_state, such as multirotor) for transport = \"ardupilot\", got "
                          f"{plant.model!r}, which has no {', '.join(lacks)} "
                          "(hil_bridge.core.protocols.ArduPilotPlant)")
    if run.mode != "lockstep":
        raise ConfigError(src, "run.mode", "expected \"lockstep\" for transport = \"ardupilot\": the plant "
                          "steps once per ArduPilot frame and ArduPilot paces itself (--speedup), "
                          f"got {run.mode!r}")


AP_REFUSED = {
    "mag": "ArduPilot computes its compass from the attitude and position it is sent (set its own "
           "SIM_MAG1_FAIL, SIM_MAG1_OFS_X.. or SIM_MAG_ERROR for a compass fault)",
    "baro": "ArduPilot computes its barometer from the height it is sent, which its GPS and physics "
            "read too (set its own SIM_BARO_DISABLE, SIM_BARO_GLITCH or SIM_BARO_RND)",
}
"""Why a fault on a sensor ArduPilot derives from the JSON state cannot be carried by it."""


def _check_ardupilot_faults(faults: tuple[Fault, ...], src: str) -> None:
    """What ArduPilot's JSON state can carry (:data:`~hil_bridge.board.faults.ARDUPILOT_SENSORS`):
    the IMU stuck, biased or noisier; the GPS as the horizontal position, jumped or noisier.
    The rest would be silently nothing, or a different fault, so it is refused."""
    ap = "with transport = \"ardupilot\""
    for i, f in enumerate(faults):
        key = f"faults[{i}]"
        if isinstance(f.spec, SensorFault):
            sensor, mode = f.spec.sensor, f.spec.mode
            if sensor in AP_REFUSED:
                raise ConfigError(src, f"{key}.sensor", f"expected imu or gps {ap}, got {sensor!r}: "
                                  f"{AP_REFUSED[sensor]}")
            if sensor == "imu" and mode == "dropout":
                raise ConfigError(src, f"{key}.mode", f"expected stuck, bias or noise for the IMU {ap}: "
                                  "every JSON state must carry gyro and accel_body, so a missing sample "
                                  "cannot be sent (mode = \"stuck\" holds its reading; ArduPilot's "
                                  "SIM_ACC_FAIL_MSK and SIM_GYR_FAIL_MSK stop its IMU)")
            if sensor == "gps" and mode != "noise":
                raise ConfigError(src, f"{key}.mode", f"expected noise for the GPS {ap}, got {mode!r}: "
                                  "ArduPilot's GPS reads the position it is sent, and so does its barometer; "
                                  "only that position's horizontal noise or jump (kind = \"gps_jump\") is "
                                  "the GPS's alone (SIM_GPS_DISABLE, SIM_GPS_GLITCH_X.. are ArduPilot's own)")
        if isinstance(f.spec, GpsJump) and f.spec.offset_ned_m[2] != 0:
            raise ConfigError(src, f"{key}.offset_ned_m", f"expected a down offset of 0 {ap}, got "
                              f"{f.spec.offset_ned_m[2]:g} m: ArduPilot's barometer reads the height it is "
                              "sent, so a vertical jump would move the baro too")
    check_sizes(faults, {k: len(v) for k, v in ARDUPILOT_SENSORS.items()}, src,
                "in ArduPilot's JSON state")


def _check_security(link: LinkSection, src: str) -> None:
    """CURVE key files readable and usable, and no non-loopback tcp:// endpoint in clear unless
    ``link.insecure`` says so."""
    from hil_bridge.link import auth
    curve = [k for k in ("curve_secret_file", "curve_server_public_file", "curve_allowed_dir")
             if getattr(link, k)]
    if curve and link.transport != "zmq":
        raise ConfigError(src, f"link.{curve[0]}", "expected no CURVE key: CURVE is for transport = "
                          f"\"zmq\" over tcp:// (this link is {link.transport!r})")
    if curve and not link.curve_secret_file:
        raise ConfigError(src, "link.curve_secret_file", f"expected this node's secret key file, since "
                          f"link.{curve[0]} is set (`hil keys NAME` makes a key pair)")
    try:
        auth.check_key_files(link)
    except auth.KeyProblem as exc:
        raise ConfigError(src, exc.key, exc.expected) from None
    problem = auth.endpoint_problem(link, link.endpoint)
    if problem is not None:
        raise ConfigError(src, "link.endpoint", problem)


def lookup(tree: Mapping[str, Any], key: str) -> Any:
    """The value at dotted ``key`` of a plain config tree (in an array of tables, a part is the
    index of one, as in :func:`set_key`); KeyError if there is none."""
    node: Any = tree
    for part in key.split("."):
        if isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        elif isinstance(node, Mapping) and part in node:
            node = node[part]
        else:
            raise KeyError(key)
    return node


def _tune(raw: Mapping[str, Any], resolved: Mapping[str, Any], src: str) -> TuneSection:
    table = dict(_section(raw, "tune", src))
    variables = table.pop("variables", {})
    if not isinstance(variables, dict):
        raise ConfigError(src, "tune.variables",
                          f"expected a table of KEY = [min, max], got {variables!r}")
    tune = build(TuneSection, table, "tune", src)
    checked: dict[str, tuple[float, float]] = {}
    for key, bounds in variables.items():
        where = f'tune.variables."{key}"'
        try:
            value = lookup(resolved, key)
        except KeyError:
            raise ConfigError(src, where, "expected the dotted key of a value in this config; "
                              "it names none") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(src, where, f"expected a numeric config value, but {key} is {value!r}")
        if isinstance(value, int):  # the tuner moves its variables continuously
            raise ConfigError(src, where, f"expected a real-valued key to tune, but {key} is an integer "
                              f"({value}): tune a real-valued key instead")
        lo, hi = coerce(bounds, tuple[float, float], where, src)
        if not lo < hi:
            raise ConfigError(src, where, f"expected bounds [min, max] with min < max, got [{lo}, {hi}]")
        checked[key] = (lo, hi)
    tuned: TuneSection = dataclasses.replace(tune, variables=types.MappingProxyType(checked))
    return tuned


def _check_tune_axes(tune: TuneSection, plant_cls: type[PlantModel], law_cls: type[ControlLaw[object]],
                     src: str) -> None:
    states = plant_cls.state.names
    refs = law_cls.references.names + law_extras(law_cls).names
    for axis in tune.axes:
        if axis not in states or f"{axis}_ref" not in refs:
            usable = [a for a in states if f"{a}_ref" in refs]
            raise ConfigError(src, "tune.axes", f"expected axes among {', '.join(usable) or '(none)'} "
                              f"(a plant state with a reference AXIS_ref), got {axis!r}")
    if tune.thd_weight and tune.thd_signal not in states:
        raise ConfigError(src, "tune.thd_signal", f"expected one of the plant's states "
                          f"({', '.join(states)}), got {tune.thd_signal!r}")


def _chains(raw: Mapping[str, Any], name: str, cls: type, signals: tuple[str, ...],
            src: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """Per-signal chain specs: the section's own keys are defaults, ``signals.NAME`` overrides."""
    table = dict(_section(raw, name, src))
    per_signal = table.pop("signals", {})
    if not isinstance(per_signal, dict):
        raise ConfigError(src, f"{name}.signals", f"expected a table of signal names, got {per_signal!r}")
    defaults = build(cls, table, name, src)
    specs = {}
    for sig in per_signal:
        if sig not in signals:
            raise ConfigError(src, f"{name}.signals.{sig}",
                              f"unknown signal (expected one of: {', '.join(signals)})")
    for sig in signals:
        sub = per_signal.get(sig, {})
        if not isinstance(sub, dict):
            raise ConfigError(src, f"{name}.signals.{sig}", f"expected a table, got {sub!r}")
        specs[sig] = build(cls, sub, f"{name}.signals.{sig}", src, base=defaults) if sub else defaults
    resolved = {**plain(defaults), "signals": {s: plain(specs[s]) for s in per_signal}}
    return specs, resolved


def _check_converters(measure: Mapping[str, MeasureSpec], command: Mapping[str, CommandSpec],
                      profile: BoardProfile, src: str, plant_rate_hz: int) -> None:
    def converter(key: str, kind: str, name: str) -> None:
        try:
            profile.converter(kind, name)
        except KeyError as exc:
            raise ConfigError(src, key, f"expected {exc.args[0]}, got {name!r}") from None

    for sig, m in measure.items():
        converter(f"measure.signals.{sig}.dac", "dac", m.dac)
        converter(f"measure.signals.{sig}.adc", "adc", m.adc)
    for sig, c in command.items():
        key = f"command.signals.{sig}"
        if c.output == "dac":
            converter(f"{key}.dac", "dac", c.dac)
            converter(f"{key}.adc", "adc", c.adc)
        if c.output in ("pwm", "esc") and c.unit_min >= c.unit_max:
            raise ConfigError(src, f"{key}.unit_max",
                              f"expected a value above unit_min ({c.unit_min}), got {c.unit_max}")
        if c.output == "pwm":
            if c.pwm not in profile.pwm:
                units = ", ".join(profile.pwm) or f"(none: the {profile.name} profile has no PWM unit)"
                raise ConfigError(src, f"{key}.pwm", f"expected one of {units}, got {c.pwm!r}")
            clock = profile.pwm[c.pwm].clock_hz
            if c.carrier_hz > clock / 2:
                raise ConfigError(src, f"{key}.carrier_hz", f"expected at most half the PWM clock "
                                  f"({clock / 2:g} Hz), got {c.carrier_hz:g}")
            if c.pwm_mode == "switching" and c.carrier_hz * 2 > plant_rate_hz:
                raise ConfigError(src, f"{key}.carrier_hz", f"expected at most half the plant's rate "
                                  f"(plant.rate_hz = {plant_rate_hz} Hz resolves switching instants to "
                                  f"{1e6 / plant_rate_hz:g} us), got {c.carrier_hz:g}")


def _bits_warnings(board: BoardSection, measure: Mapping[str, MeasureSpec],
                   command: Mapping[str, CommandSpec]) -> tuple[str, ...]:
    """A sentence for ``board.adc_bits`` or ``dac_bits`` set where no chain uses such a converter."""
    used = {"adc": any(m.adc != "ideal" for m in measure.values())
            or any(c.output == "dac" and c.adc != "ideal" for c in command.values()),
            "dac": any(m.dac != "ideal" for m in measure.values())
            or any(c.output == "dac" and c.dac != "ideal" for c in command.values())}
    return tuple(f"board.{kind}_bits = {bits} changes nothing: no signal's chain passes through a "
                 f"{kind.upper()} (every [measure]/[command] {kind} is ideal)"
                 for kind, bits in (("adc", board.adc_bits), ("dac", board.dac_bits))
                 if bits and not used[kind])


def _channel_warnings(measure: Mapping[str, MeasureSpec], command: Mapping[str, CommandSpec],
                      profile: BoardProfile) -> tuple[str, ...]:
    """One sentence per converter that more signals use than the board has channels."""
    use: dict[tuple[str, str, str], list[str]] = {}
    for sig, m in measure.items():
        use.setdefault(("plant", "dac", m.dac), []).append(sig)
        use.setdefault(("controller", "adc", m.adc), []).append(sig)
    for sig, c in command.items():
        if c.output == "dac":
            use.setdefault(("controller", "dac", c.dac), []).append(sig)
            use.setdefault(("plant", "adc", c.adc), []).append(sig)
        elif c.output == "pwm":
            use.setdefault(("controller", "pwm", c.pwm), []).append(sig)
    out = []
    for (board, kind, name), sigs in use.items():
        if name == "ideal":
            continue
        spec: ConverterSpec | PwmSpec | None = (
            profile.adc.get(name) if kind == "adc" else profile.dac.get(name) if kind == "dac"
            else profile.pwm.get(name))
        channels = spec.channels if spec is not None else 0
        if channels and len(sigs) > channels:
            out.append(f"the {board} board's {kind} '{name}' has {channels} channels on a {profile.name}, "
                       f"but {len(sigs)} signals use it ({', '.join(sigs)}); set board.warn_channels = false "
                       "to idealise deliberately")
    return tuple(out)


def parse_override(text: str) -> tuple[str, Any]:
    """``key.path=value`` -> (key, value); the value is read as TOML, else as a bare string."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError("--set", text, "expected key.path=value")
    try:
        parsed: Any = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value
    return key.strip(), parsed


def apply_overrides(raw: dict[str, Any], overrides: Iterable[str], src: str) -> dict[str, Any]:
    for text in overrides:
        set_key(raw, *parse_override(text), src)
    return raw


def set_key(raw: dict[str, Any], key: str, value: Any, src: str) -> None:
    """Set the dotted ``key`` of the plain config tree ``raw`` to ``value``, making the tables
    on its way; a key on the way that is not a table is refused. In an array of tables a part is
    the index of one (``faults.0.efficiency``: the first ``[[faults]]``)."""
    node: Any = raw
    parts = key.split(".")
    for i, part in enumerate(parts[:-1]):
        node = node.setdefault(part, {}) if isinstance(node, dict) else node[int(part)]
        if isinstance(node, list) and all(isinstance(t, dict) for t in node):
            index = parts[i + 1]
            if not (index.isdigit() and int(index) < len(node)):
                raise ConfigError(src, ".".join(parts[: i + 2]), f"--set {key}: expected the index of one "
                                  f"of the {len(node)} [[{'.'.join(parts[: i + 1])}]] tables (0 to "
                                  f"{len(node) - 1}), got {index!r}")
            if i + 1 == len(parts) - 1:
                raise ConfigError(src, key, f"--set {key}: expected a key of that table after the index")
        elif not isinstance(node, dict):
            raise ConfigError(src, ".".join(parts[: i + 1]), f"--set {key}: this key is not a table")
    node[parts[-1]] = value


def load(path: str | Path, overrides: Iterable[str] = ()) -> Config:
    """Read, override and check a configuration file."""
    src = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ConfigError(src, "(file)", f"expected a readable TOML file: {exc.strerror}") from None
    try:
        text = data.decode("utf-8")  # TOML is UTF-8, whatever the locale
    except UnicodeDecodeError as exc:
        raise ConfigError(src, "(file)", f"expected a UTF-8 TOML file: byte {data[exc.start]:#04x} at "
                          f"offset {exc.start} is not UTF-8") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(src, "(syntax)", f"expected valid TOML: {exc}") from None
    return from_dict(apply_overrides(raw, overrides, src), src)
