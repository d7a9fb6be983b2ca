"""The signal chain between the two boards, one object per end and direction.

Measurements (plant -> controller)::

    truth -> sensor (gain, bias, noise, filter) -> volts = units * volts_per_unit + offset_v
          -> plant-board DAC -> link (impairment) -> controller-board ADC, sampled at the tick
          -> units = (volts - offset_v) / volts_per_unit -> law

Commands (controller -> plant)::

    law -> dac: volts -> controller DAC -> link -> plant-board ADC -> units -> actuator
           pwm: duty in [0, 1] of [unit_min, unit_max], quantised by the counter -> link ->
                averaged duty, or the switching instants themselves at the sub-steps they fall in
           esc: 1000-2000 us pulse of [unit_min, unit_max] -> link -> read at the ESC's rate

Every stage is the identity when set to ideal, and then the chain changes no bit: an ideal HIL
run equals the offline run. Saturations and the impairments' realised statistics are counted.
"""

from __future__ import annotations

import heapq
import tomllib
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Generic, TypeVar

import numpy as np

from hil_bridge.board.converters import (
    Converter,
    ConverterBank,
    ConverterSpec,
    Esc,
    EscSpec,
    Pwm,
    PwmSpec,
    Sensor,
    SensorSpec,
    pwm_cut,
)
from hil_bridge.board.impair import Impairment, ImpairmentSpec

V = TypeVar("V")
BOARDS_DIR = Path(__file__).resolve().parent / "profiles"
IDEAL = "ideal"


@dataclass(frozen=True)
class MeasureSpec(SensorSpec):
    """One measured signal's chain (every field has an ideal default)."""

    volts_per_unit: float = field(default=1.0, metadata={"min_exclusive": 0.0})
    offset_v: float = 0.0
    dac: str = IDEAL
    """A DAC of the board profile (``dac`` on the ds1104), or ``ideal``."""
    adc: str = IDEAL
    """An ADC of the board profile (``adc16``, ``adc12`` on the ds1104), or ``ideal``."""
    safe_value: float = 0.0
    """What the controller sees when the link's ``on_missing`` is ``safe`` and no frame came."""


@dataclass(frozen=True)
class CommandSpec:
    """One command's chain."""

    output: str = field(default=IDEAL, metadata={"choices": (IDEAL, "dac", "pwm", "esc")})
    volts_per_unit: float = field(default=1.0, metadata={"min_exclusive": 0.0})
    offset_v: float = 0.0
    dac: str = "dac"
    adc: str = IDEAL
    """The plant board's ADC that reads a DAC command (``ideal``: read exactly)."""
    pwm: str = "pwm"
    unit_min: float = 0.0
    """pwm/esc: the command value that maps to duty 0 / the shortest pulse."""
    unit_max: float = 1.0
    carrier_hz: float = field(default=10000.0, metadata={"min_exclusive": 0.0})
    dead_time_s: float = field(default=0.0, metadata={"min": 0.0})
    alignment: str = field(default="center", metadata={"choices": ("center", "edge")})
    pwm_mode: str = field(default="average", metadata={"choices": ("average", "switching")})
    esc: EscSpec = EscSpec()
    safe_value: float = 0.0
    """What the plant applies when ``on_missing`` is ``safe`` and no frame came."""


@dataclass(frozen=True)
class BoardProfile:
    name: str
    description: str
    adc: Mapping[str, ConverterSpec]
    dac: Mapping[str, ConverterSpec]
    pwm: Mapping[str, PwmSpec]

    def converter(self, kind: str, name: str) -> ConverterSpec | None:
        """The named ADC or DAC; None for ``ideal``; KeyError naming the choices otherwise."""
        if name == IDEAL:
            return None
        table = self.adc if kind == "adc" else self.dac
        if name not in table:
            raise KeyError(f"one of {', '.join([IDEAL, *table])} (the {self.name} profile's {kind}s)")
        return table[name]


def load_profile(name_or_path: str) -> BoardProfile:
    """A profile by name (``hil_bridge/board/profiles/NAME.toml``) or by path to a TOML file of that form."""
    path = Path(name_or_path)
    if not path.suffix:
        path = BOARDS_DIR / f"{name_or_path}.toml"
    if not path.exists():
        known = ", ".join(sorted(p.stem for p in BOARDS_DIR.glob("*.toml")))
        raise FileNotFoundError(f"one of {known}, or a path to a profile TOML; {name_or_path!r} not found")
    from hil_bridge.core.errors import ConfigError
    from hil_bridge.core.tables import build  # a profile is checked like any config table
    src = str(path)
    text = path.read_bytes().decode("utf-8")  # OSError (a directory), UnicodeDecodeError: the caller's
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(src, "(syntax)", f"expected valid TOML: {exc}") from None

    def table(kind: str, cls: type) -> dict[str, Any]:
        units = raw.get(kind, {})
        if not isinstance(units, dict):
            raise ConfigError(src, kind, f"expected a table of named units ([{kind}.NAME]), got {units!r}")
        for n, t in units.items():
            if not isinstance(t, dict):
                raise ConfigError(src, f"{kind}.{n}", f"expected a table, got {t!r}")
        out = {n: build(cls, t, f"{kind}.{n}", src) for n, t in units.items()}
        for n, spec in out.items():
            if isinstance(spec, ConverterSpec) and spec.min_v >= spec.max_v:
                raise ConfigError(src, f"{kind}.{n}.max_v",
                                  f"expected a value above min_v ({spec.min_v}), got {spec.max_v}")
        return out

    for key in ("name", "description"):
        if not isinstance(raw.get(key, ""), str):
            raise ConfigError(src, key, f"expected a string, got {raw[key]!r}")
    return BoardProfile(raw.get("name", path.stem), raw.get("description", ""),
                        table("adc", ConverterSpec), table("dac", ConverterSpec), table("pwm", PwmSpec))


def _maybe(spec: ConverterSpec | None, rng: np.random.Generator | None = None) -> Converter | None:
    return Converter(spec, rng) if spec is not None else None


class Inbox(Generic[V]):
    """The receiving end of one direction: frames queued by due sub-step, released in time (a
    frame is whatever the sender pushes: a list of values here, a whole MAVLink step in
    :mod:`hil_bridge.run.px4`)."""

    def __init__(self, impairment: Impairment) -> None:
        self.impairment = impairment
        self._fifo = not impairment.spec.reorder  # due times never decrease: a queue suffices
        self._queue: list[tuple[int, int, V]] = []
        self._line: deque[tuple[int, V]] = deque()
        self._order = 0

    def push(self, send_substep: int, values: V) -> None:
        for due in self.impairment.deliveries(send_substep):
            if self._fifo:
                self._line.append((due, values))
            else:
                heapq.heappush(self._queue, (due, self._order, values))  # arrival order breaks ties
                self._order += 1

    def release(self, until_substep: int) -> list[tuple[int, V]]:
        """Every frame due at or before ``until_substep``, in arrival order."""
        out = []
        if self._fifo:
            line = self._line
            while line and line[0][0] <= until_substep:
                out.append(line.popleft())
            return out
        while self._queue and self._queue[0][0] <= until_substep:
            due, _, values = heapq.heappop(self._queue)
            out.append((due, values))
        return out


class MeasureOut:
    """Plant side: truth -> sensor -> volts -> plant-board DAC."""

    def __init__(self, specs: Sequence[MeasureSpec], profile: BoardProfile, dt_s: float,
                 rng: np.random.Generator) -> None:
        self.specs = specs
        self.ideal = all(s == MeasureSpec() for s in specs)
        self.sensors = [Sensor(s, dt_s, rng) for s in specs]
        self._sensing = not all(s.identity for s in self.sensors)
        self.dacs = [_maybe(profile.converter("dac", s.dac)) for s in specs]
        self.bank = ConverterBank(self.dacs, pre=[(s.volts_per_unit, s.offset_v) for s in specs])

    def __call__(self, truth: Sequence[float]) -> list[float]:
        if self.ideal:
            return list(truth)
        if self._sensing:
            truth = [x if sensor.identity else sensor(x) for x, sensor in zip(truth, self.sensors)]
        return self.bank(truth)


class MeasureIn:
    """Controller side: link -> ADC sampled at the tick -> units."""

    def __init__(self, specs: Sequence[MeasureSpec], profile: BoardProfile, link: ImpairmentSpec,
                 substeps: int, plant_rate_hz: int, rng: np.random.Generator) -> None:
        self.specs, self.substeps, self.link = specs, substeps, link
        self.ideal = link.ideal and all(s == MeasureSpec() for s in specs)
        self.inbox: Inbox[Sequence[float]] = Inbox(Impairment(link, plant_rate_hz, rng))
        self.adcs = [_maybe(profile.converter("adc", s.adc), rng) for s in specs]
        self.bank = ConverterBank(self.adcs, post=[(1.0 / s.volts_per_unit, s.offset_v) for s in specs])
        self.held: Sequence[float] = [s.safe_value * s.volts_per_unit + s.offset_v for s in specs]
        self.missing = 0

    def __call__(self, tick: int, wire: Sequence[float], lost: bool = False) -> list[float]:
        """What the law reads at ``tick``; ``lost``: the frame sent at ``tick`` never arrives
        (a link outage), and the last one holds (or the safe values, as ``on_missing`` says)."""
        if self.ideal:
            if lost:
                self.missing += 1
                if self.link.on_missing == "safe":
                    return [s.safe_value for s in self.specs]
                return list(self.held)
            self.held = wire
            return list(wire)
        now = tick * self.substeps
        if not lost:
            self.inbox.push(now, wire)
        released = self.inbox.release(now)
        if released:
            self.held = released[-1][1]
        else:
            self.missing += 1
            if self.link.on_missing == "safe":
                self.held = [s.safe_value * s.volts_per_unit + s.offset_v for s in self.specs]
        return self.bank(self.held)  # every tick: the ADC samples (and adds its noise) at the tick


class CommandOut:
    """Controller side: command -> DAC volts, PWM duty, or ESC pulse width."""

    def __init__(self, specs: Sequence[CommandSpec], profile: BoardProfile) -> None:
        self.specs = specs
        self.ideal = all(s.output == IDEAL for s in specs)
        self.dacs = [_maybe(profile.converter("dac", s.dac)) if s.output == "dac" else None
                     for s in specs]
        self.pwms = [Pwm(profile.pwm[s.pwm], s.carrier_hz, s.dead_time_s, s.alignment)
                     if s.output == "pwm" else None for s in specs]
        self.escs = [Esc(s.esc, s.unit_min, s.unit_max) if s.output == "esc" else None for s in specs]
        self.saturated = 0
        self.all_dac = all(s.output == "dac" for s in specs)
        self.bank = ConverterBank(self.dacs, pre=[(s.volts_per_unit, s.offset_v) for s in specs])

    def __call__(self, u: Sequence[float]) -> list[float]:
        if self.ideal:
            return list(u)
        if self.all_dac:
            return self.bank(u)
        out = []
        for x, s, dac, pwm, esc in zip(u, self.specs, self.dacs, self.pwms, self.escs):
            if dac is not None:
                out.append(dac(x * s.volts_per_unit + s.offset_v))
            elif pwm is not None:
                duty = (x - s.unit_min) / (s.unit_max - s.unit_min)
                if not 0.0 <= duty <= 1.0:
                    self.saturated += 1
                out.append(pwm.quantise(duty))
            elif esc is not None:
                out.append(esc.pulse_us(x))
            else:
                out.append(x)
        return out

    def saturations(self) -> int:
        return (self.saturated + sum(c.saturated for c in self.dacs if c)
                + sum(e.saturated for e in self.escs if e))


class CommandIn:
    """Plant side: link -> what the actuator gets, as a timeline over the tick's sub-steps."""

    def __init__(self, specs: Sequence[CommandSpec], profile: BoardProfile, link: ImpairmentSpec,
                 substeps: int, plant_rate_hz: int, initial: Sequence[float],
                 rng: np.random.Generator) -> None:
        self.specs, self.substeps, self.link, self.h = specs, substeps, link, 1.0 / plant_rate_hz
        self.ideal = link.ideal and all(s.output == IDEAL for s in specs)
        self.inbox: Inbox[Sequence[float]] = Inbox(Impairment(link, plant_rate_hz, rng))
        self.adcs = [_maybe(profile.converter("adc", s.adc), rng) if s.output == "dac" else None
                     for s in specs]
        self.pwms = [Pwm(profile.pwm[s.pwm], s.carrier_hz, s.dead_time_s, s.alignment)
                     if s.output == "pwm" else None for s in specs]
        self.escs = [Esc(s.esc, s.unit_min, s.unit_max) if s.output == "esc" else None for s in specs]
        self.esc_period = [round(plant_rate_hz / s.esc.rate_hz) if s.output == "esc" else 0
                           for s in specs]
        self.all_dac = all(s.output == "dac" for s in specs)
        self.bank = ConverterBank(self.adcs, post=[(1.0 / s.volts_per_unit, s.offset_v) for s in specs])
        self._switching = [s.output == "pwm" and s.pwm_mode == "switching" for s in specs]
        self.direct = not any(self._switching) and not any(self.esc_period)
        room = substeps + 2 * len(specs) + 4  # every sub-step an edge, plus each frame's first level
        self._cut = np.zeros(room, dtype=np.int64), np.zeros(room)
        self.wire: Sequence[float] | None = None  # the frame in force at the end of the last tick
        self.u = list(initial)
        self.missing = 0
        self._pending: Sequence[float] = list(initial)  # held until the first frame arrives
        switching = [i for i, sw in enumerate(self._switching) if sw]
        one = link.ideal and len(switching) == 1 and not any(self.esc_period)
        self._one_switching = switching[0] if one else -1
        """Over an ideal link with one switching PWM channel and no ESC (the shunt filter's case),
        each frame lands at sub-step 0 of its tick: :meth:`timeline` then needs no queue."""
        self._arrived: Sequence[float] | None = None

    def receive(self, tick: int, wire: Sequence[float]) -> None:
        if self.ideal:
            self._pending = wire
        elif self._one_switching >= 0:
            self.inbox.impairment.sent += 1
            self._arrived = wire
        else:
            self.inbox.push(tick * self.substeps, wire)

    def _read(self, i: int, w: float) -> float:
        """The actuator value that wire value ``w`` of channel ``i`` stands for."""
        s = self.specs[i]
        if s.output == "dac":
            adc = self.adcs[i]
            return ((adc(w) if adc is not None else w) - s.offset_v) / s.volts_per_unit
        if s.output == "pwm":
            return s.unit_min + w * (s.unit_max - s.unit_min)
        if s.output == "esc":
            esc = self.escs[i]
            assert esc is not None
            return esc.value(w)
        return w

    def _channel(self, i: int, wires: list[tuple[int, Sequence[float]]],
                 start: int) -> list[tuple[int, float]]:
        """Channel i's changes over the tick: [(offset, value)], from the wire's changes."""
        s, pwm, period = self.specs[i], self.pwms[i], self.esc_period[i]
        if period:  # the ESC latches the last pulse at its own frame instants
            out = []
            for j in range(self.substeps):
                if (start + j) % period == 0:
                    w = next((v for off, v in reversed(wires) if off <= j), None)
                    if w is not None:
                        out.append((j, self._read(i, w[i])))
            return out
        if pwm is not None and s.pwm_mode == "switching":
            offsets, values = self._cut
            n = 0
            for m, (off, w) in enumerate(wires):
                end = wires[m + 1][0] if m + 1 < len(wires) else self.substeps
                # from the level where a new duty takes over, each edge at its sub-step
                n = pwm_cut(w[i], start + off, start + end, start, self.substeps, self.h, pwm.params,
                            s.unit_min, s.unit_max, offsets, values, n)
            return list(zip(offsets[:n].tolist(), values[:n].tolist()))
        return [(off, self._read(i, w[i])) for off, w in wires]

    def timeline(self, tick: int) -> list[tuple[int, list[float]]]:
        """[(first sub-step offset, input)] covering the tick, in order, starting at offset 0."""
        if self.ideal:
            self.u = list(self._pending)
            return [(0, self.u)]
        start = tick * self.substeps
        if self._one_switching >= 0:
            return self._switched_timeline(start)
        released = self.inbox.release(start + self.substeps - 1)
        arrivals = [(max(due, start) - start, values) for due, values in released]
        if not released:
            self.missing += 1
            if self.link.on_missing == "safe":
                self.u = [s.safe_value for s in self.specs]
                return [(0, list(self.u))]
        changes: dict[int, dict[int, float]] = {0: {}}
        if self.direct and self.all_dac:  # the usual case: one pass through the plant's ADCs
            if not arrivals:
                return [(0, self.u)]  # held
            timeline = [(0, self.u)] if arrivals[0][0] > 0 else []
            for off, values in arrivals:
                u = self.bank(values)
                if timeline and timeline[-1][0] == off:
                    timeline[-1] = (off, u)
                else:
                    timeline.append((off, u))
            self.wire = released[-1][1]
            self.u = timeline[-1][1]
            return timeline
        if self.direct:  # every channel reads each arriving frame once, where it lands
            for off, values in arrivals:
                changes[off] = {i: self._read(i, w) for i, w in enumerate(values)}
        else:
            wires = ([] if self.wire is None else [(0, self.wire)]) + arrivals
            for i in range(len(self.specs)):
                reads = self._channel(i, wires, start)
                if self.esc_period[i] == 0 and not self._switching[i] and self.wire is not None:
                    reads = reads[1:]  # the carried-over frame was read when it arrived
                for off, value in reads:
                    changes.setdefault(off, {})[i] = value
        timeline = []
        u = list(self.u)
        for off in sorted(changes):
            for i, value in changes[off].items():
                u[i] = value
            timeline.append((off, list(u)))
        if released:
            self.wire = released[-1][1]
        self.u = u
        return timeline

    def _switched_timeline(self, start: int) -> list[tuple[int, list[float]]]:
        """:meth:`timeline` over an ideal link with one switching channel ``i``: what the general
        case computes, without its queue and merging. The other channels take this tick's frame
        at sub-step 0; channel ``i`` switches with the duty in force (the new frame's, else the
        last one's)."""
        wire, self._arrived = self._arrived, None
        if wire is None:
            self.missing += 1
            if self.link.on_missing == "safe":
                self.u = [s.safe_value for s in self.specs]
                return [(0, list(self.u))]
        base = list(self.u)
        i = self._one_switching
        if wire is not None:
            for c, w in enumerate(wire):
                if c != i:
                    base[c] = self._read(c, w)
            self.wire = wire
        if self.wire is None:
            return [(0, base)]
        s, pwm = self.specs[i], self.pwms[i]
        assert pwm is not None
        offsets, values = self._cut
        n = pwm_cut(self.wire[i], start, start + self.substeps, start, self.substeps, self.h, pwm.params,
                    s.unit_min, s.unit_max, offsets, values, 0)
        timeline = []
        for off, v in zip(offsets[:n].tolist(), values[:n].tolist()):
            u = list(base)
            u[i] = v
            timeline.append((off, u))
        self.u = timeline[-1][1]
        return timeline

    def saturations(self) -> int:
        return self.bank.saturations()


def ideal_chains(measure: Mapping[str, MeasureSpec], command: Mapping[str, CommandSpec],
                 up: ImpairmentSpec, down: ImpairmentSpec) -> bool:
    """Whether every signal crosses both boards and the link unchanged, in the tick it was sent:
    no sensor model, converter, PWM or ESC, and no delay, jitter, loss or duplication."""
    plain = MeasureSpec()
    return (all(replace(s, safe_value=0.0) == plain for s in measure.values())
            and all(s.output == IDEAL for s in command.values()) and up.ideal and down.ideal)
