"""The boards' signal stages: sensor, conditioning, ADC/DAC, PWM unit, ESC pulse output.

Each stage is a small object built from its parameters and (when noisy) a seeded generator; it
holds only the state its physics needs (a filter's output, a saturation count). All work on one
float at a time: a chain of them runs per signal, per tick.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from hil_bridge.core.compiled import kernel

CONVERTER_BITS = {"min": 1, "max": 32}


@dataclass(frozen=True)
class ConverterSpec:
    """An ADC or a DAC: ``bits`` over [min_v, max_v] (LSB = range / 2**bits)."""

    bits: int = field(default=16, metadata=CONVERTER_BITS)
    min_v: float = -10.0
    max_v: float = 10.0
    channels: int = field(default=0, metadata={"min": 0})
    """How many signals the board can route through this converter (0: no limit)."""
    noise_v: float = field(default=0.0, metadata={"min": 0.0})
    """Input-referred white noise, volts rms (ADC)."""
    offset_v: float = 0.0
    gain_error: float = 0.0
    """Relative gain error: the converter sees (1 + gain_error) v."""


class Draws:
    """Draws from a generator taken 4096 at a time (a numpy call per draw costs more than the
    rest of a converter); the same generator gives the same sequence. ``kind`` is a Generator
    method taking ``size``: ``standard_normal``, ``random``, ..."""

    BLOCK = 4096

    def __init__(self, rng: np.random.Generator, kind: str = "standard_normal", *args: float) -> None:
        self._draw = getattr(rng, kind)
        self._args = args
        self._buf: list[float] = []
        self._i = 0

    def next(self) -> float:
        i = self._i
        if i == len(self._buf):
            self._buf = self._draw(*self._args, size=self.BLOCK).tolist()
            i = 0
        self._i = i + 1
        return self._buf[i]

    def take(self, n: int) -> np.ndarray:
        """The next ``n`` draws at once, each block fetched from the generator at the draw that
        :meth:`next` would fetch it at (a compiled loop's draws, taken ahead in the same order).
        A block fetched here is kept as an array: :meth:`next` then hands out its values as
        numpy floats (the same values)."""
        parts = []
        while n > 0:
            if self._i == len(self._buf):
                self._buf = self._draw(*self._args, size=self.BLOCK)
                self._i = 0
            m = min(n, len(self._buf) - self._i)
            parts.append(np.asarray(self._buf[self._i:self._i + m]))
            self._i += m
            n -= m
        return np.concatenate(parts) if parts else np.empty(0)


def Normals(rng: np.random.Generator) -> Draws:
    return Draws(rng, "standard_normal")


class Converter:
    """Quantise with saturation (counted), after gain error, offset and noise."""

    def __init__(self, spec: ConverterSpec, rng: np.random.Generator | None = None) -> None:
        if spec.min_v >= spec.max_v:
            raise ValueError(f"min_v {spec.min_v} must be below max_v {spec.max_v}")
        self.spec = spec
        self.lsb = (spec.max_v - spec.min_v) / 2.0**spec.bits
        self.top = 2**spec.bits - 1
        self._counts: list[tuple[np.ndarray, int]] = []
        """(a bank's saturation counts, this converter's index in it), for every bank it is in."""
        self._min, self._inv_lsb = spec.min_v, 1.0 / self.lsb
        self._gain, self._offset = 1.0 + spec.gain_error, spec.offset_v
        self._affine = spec.gain_error != 0.0 or spec.offset_v != 0.0
        self._sigma = spec.noise_v
        self.noise = Normals(rng) if spec.noise_v and rng is not None else None
        """The noise's draws (None: noiseless), standard normal, scaled by ``noise_v``."""
        self._bank = ConverterBank([self])
        """This converter alone, built once: the same arithmetic as the chains' banks."""

    @property
    def saturated(self) -> int:
        """Conversions clipped to the range so far (in every bank this converter is in)."""
        return sum(int(counts[i]) for counts, i in self._counts)

    def __call__(self, v: float) -> float:
        """One value (the chains convert whole frames through a :class:`ConverterBank`)."""
        return self._bank([v])[0]


# A bank's row of parameters per signal, as :func:`convert_frame` takes them.
CB_PRE_SCALE, CB_PRE_OFFSET, CB_POST_SCALE, CB_POST_OFFSET, CB_QUANTISED = range(5)
CB_MIN_V, CB_INV_LSB, CB_LSB, CB_TOP, CB_SIGMA, CB_NOISY = range(5, 11)
CB_WIDTH = 11


@kernel
def convert_frame(values: np.ndarray, params: np.ndarray, noise: np.ndarray, counts: np.ndarray,
                  out: np.ndarray) -> None:
    """One frame through a bank (rows of ``params``, one per signal: :class:`ConverterBank`):
    ``out[i] = (q(values[i] * pre_scale + pre_offset) - post_offset) * post_scale``, where ``q``
    adds ``sigma * noise[i]`` (volts; ``noise`` standard normal draws) when the converter is
    noisy, then rounds to the nearest code (half up), clipping to [0, top] (each clip counted in
    ``counts[i]``). A value that is not finite passes ``q`` unchanged (the loop then stops on it)."""
    for i in range(values.shape[0]):
        p = params[i]
        v = values[i] * p[CB_PRE_SCALE] + p[CB_PRE_OFFSET]
        if p[CB_QUANTISED] != 0.0:
            if p[CB_NOISY] != 0.0:
                v += p[CB_SIGMA] * noise[i]
            f = (v - p[CB_MIN_V]) * p[CB_INV_LSB] + 0.5
            if math.isfinite(f):
                if f < 0.0:
                    counts[i] += 1
                    code = 0.0
                elif f >= p[CB_TOP] + 1.0:
                    counts[i] += 1
                    code = p[CB_TOP]
                else:
                    code = math.floor(f)
                v = p[CB_MIN_V] + code * p[CB_LSB]
        out[i] = (v - p[CB_POST_OFFSET]) * p[CB_POST_SCALE]


class ConverterBank:
    """One frame's signals, each through its own affine map and converter, in one compiled call
    (:func:`convert_frame`, which compiled loops call with :attr:`params` too).

    Signal i becomes ``(q(v * pre_scale + pre_offset) - post_offset) * post_scale``, where ``q``
    is converter i (or the identity for None): the conditioning of a chain end (units to volts
    before a DAC, volts to units after an ADC) folded into the conversion itself.
    """

    def __init__(self, converters: Sequence[Converter | None],
                 pre: Sequence[tuple[float, float]] | None = None,
                 post: Sequence[tuple[float, float]] | None = None) -> None:
        n = len(converters)
        self.converters = list(converters)
        pre = pre or [(1.0, 0.0)] * n
        post = post or [(1.0, 0.0)] * n
        self.params = np.zeros((n, CB_WIDTH))
        """The bank's parameters, a row per signal (``CB_PRE_SCALE`` ... ``CB_NOISY``)."""
        self.counts = np.zeros(n, dtype=np.int64)
        """Saturations so far, per signal."""
        self.noises = [c.noise if c is not None else None for c in converters]
        """Each signal's noise draws (None: none)."""
        self._noisy = [(i, d) for i, d in enumerate(self.noises) if d is not None]
        self._noise = np.zeros(n)
        for i, (c, (ps, po), (qs, qo)) in enumerate(zip(converters, pre, post)):
            if c is not None and c._affine:  # the converter's gain and offset errors, folded in
                ps, po = ps * c._gain, po * c._gain + c._offset
            row = self.params[i]
            row[CB_PRE_SCALE], row[CB_PRE_OFFSET], row[CB_POST_SCALE], row[CB_POST_OFFSET] = ps, po, qs, qo
            if c is not None:
                row[CB_QUANTISED], row[CB_MIN_V] = 1.0, c._min
                row[CB_INV_LSB], row[CB_LSB] = c._inv_lsb, c.lsb
                row[CB_TOP], row[CB_SIGMA] = c.top, c._sigma
                row[CB_NOISY] = float(c.noise is not None)
                c._counts.append((self.counts, i))

    def __call__(self, values: Sequence[float]) -> list[float]:
        noise = self._noise
        for i, draws in self._noisy:
            noise[i] = draws.next()
        out = np.empty(len(self.converters))
        convert_frame(np.asarray(values, dtype=float), self.params, noise, self.counts, out)
        result: list[float] = out.tolist()
        return result

    def saturations(self) -> int:
        return sum(c.saturated for c in self.converters if c is not None)


@dataclass(frozen=True)
class SensorSpec:
    gain: float = 1.0
    bias: float = 0.0
    noise_std: float = field(default=0.0, metadata={"min": 0.0})
    """White noise added to the measurement, in the signal's units (rms)."""
    filter_tau_s: float = field(default=0.0, metadata={"min": 0.0})
    """First-order low-pass time constant (0: none), discretised exactly at the tick."""


class Sensor:
    def __init__(self, spec: SensorSpec, dt_s: float, rng: np.random.Generator) -> None:
        self.spec = spec
        self.identity = spec == SensorSpec()
        self.alpha = math.exp(-dt_s / spec.filter_tau_s) if spec.filter_tau_s > 0 else 0.0
        self.state: float | None = None
        self._noise = Normals(rng) if spec.noise_std else None

    def __call__(self, x: float) -> float:
        s = self.spec
        y = s.gain * x + s.bias
        if self._noise is not None:
            y += s.noise_std * self._noise.next()
        if self.alpha:
            self.state = y if self.state is None else self.alpha * self.state + (1.0 - self.alpha) * y
            return self.state
        return y


@dataclass(frozen=True)
class PwmSpec:
    clock_hz: float = field(default=10e6, metadata={"min_exclusive": 0.0})
    """Counter clock: the timer resolution is 1 / clock_hz."""
    channels: int = field(default=0, metadata={"min": 0})


# A PWM unit's parameters as its kernels take them (``Pwm.params``).
PWM_COUNTS, PWM_PERIOD, PWM_DEAD, PWM_CENTER = range(4)


@kernel
def pwm_quantise(duty: float, counts: float) -> float:
    """The duty the counter can express closest to ``duty`` (clipped to [0, 1])."""
    d = min(max(duty, 0.0), 1.0)
    return math.floor(d * counts + 0.5) / counts


@kernel
def pwm_level(duty: float, t: float, pwm: np.ndarray) -> int:
    """The high side's state (1 on, 0 off) at time ``t`` for a duty held since the last edge."""
    p, dead = pwm[PWM_PERIOD], pwm[PWM_DEAD]
    on_time = pwm_quantise(duty, pwm[PWM_COUNTS]) * p
    if on_time <= dead:
        return 0
    phase = t - math.floor(t / p) * p
    if pwm[PWM_CENTER] != 0.0:
        return int((p - on_time) / 2.0 + dead <= phase < (p + on_time) / 2.0)
    return int(dead <= phase < on_time)


@kernel
def pwm_edges(duty: float, t0: float, t1: float, pwm: np.ndarray, times: np.ndarray,
              states: np.ndarray) -> int:
    """The high side's switching instants in [t0, t1) into ``times`` / ``states`` (1 on, 0 off),
    which must hold 2 (whole periods + 2) of them; returns how many. The dead time delays each
    turn-on edge; the complementary low side (not returned) turns on ``dead`` after each turn-off."""
    p, dead = pwm[PWM_PERIOD], pwm[PWM_DEAD]
    on_time = pwm_quantise(duty, pwm[PWM_COUNTS]) * p
    n = 0
    if on_time <= dead:
        return n
    k = math.floor(t0 / p)
    while k * p < t1:
        start = k * p
        if pwm[PWM_CENTER] != 0.0:
            rise, fall = start + (p - on_time) / 2.0, start + (p + on_time) / 2.0
        else:
            rise, fall = start, start + on_time
        for e in range(2):
            t = rise + dead if e == 0 else fall
            if t0 <= t < t1:
                times[n], states[n] = t, 1 - e
                n += 1
        k += 1
    return n


@kernel
def pwm_cut(duty: float, first: int, stop: int, start: int, substeps: int, h: float, pwm: np.ndarray,
            low: float, high: float, offsets: np.ndarray, values: np.ndarray, n: int) -> int:
    """The switched output over sub-steps ``first .. stop - 1`` of the tick that begins at
    sub-step ``start``, appended to (``offsets``, ``values``) from entry ``n``: the level at
    ``first``, then each edge at the first sub-step at or after it (within the tick), an entry at
    the offset of the one before replacing it. ``low`` / ``high``: the output's two values.
    Returns the new number of entries."""
    t0, t1 = first * h, stop * h
    level = high if pwm_level(duty, t0, pwm) else low
    if n > 0 and offsets[n - 1] == first - start:
        values[n - 1] = level
    else:
        offsets[n], values[n] = first - start, level
        n += 1
    room = 2 * (int((t1 - t0) / pwm[PWM_PERIOD]) + 2)
    times, states = np.empty(room), np.empty(room, dtype=np.int64)
    for e in range(pwm_edges(duty, t0, t1, pwm, times, states)):
        j = min(max(math.ceil(times[e] / h - 1e-9) - start, 0), substeps - 1)
        v = high if states[e] else low
        if offsets[n - 1] == j:
            values[n - 1] = v
        else:
            offsets[n], values[n] = j, v
            n += 1
    return n


class Pwm:
    """A PWM unit: duty quantised to whole counter ticks; switching instants with dead time.

    ``duty`` is in [0, 1], the fraction of the carrier period the high-side switch is on.
    Edge-aligned: on at the start of each period. Centre-aligned: on-time centred in the period.
    Dead time delays each turn-on edge of the complementary pair by ``dead_time_s``. The work is
    done by the kernels above, which compiled loops call directly with :attr:`params`.
    """

    def __init__(self, spec: PwmSpec, carrier_hz: float, dead_time_s: float = 0.0,
                 alignment: str = "center") -> None:
        if carrier_hz <= 0 or carrier_hz > spec.clock_hz / 2:
            raise ValueError(f"carrier {carrier_hz} Hz must be in (0, clock/2 = {spec.clock_hz / 2:g} Hz]")
        self.spec, self.carrier_hz = spec, carrier_hz
        self.dead_time_s, self.alignment = dead_time_s, alignment
        self.period_counts = round(spec.clock_hz / carrier_hz)
        self.period_s = self.period_counts / spec.clock_hz
        self.params = np.array([self.period_counts, self.period_s, dead_time_s, float(alignment == "center")])
        """(counts per period, period, dead time, centre-aligned), indexed by ``PWM_COUNTS`` ..."""

    def quantise(self, duty: float) -> float:
        """The duty the counter can express closest to ``duty`` (clipped to [0, 1])."""
        return pwm_quantise(duty, self.period_counts)

    def level(self, duty: float, t: float) -> int:
        """The high side's state (1 on, 0 off) at time ``t`` for a duty held since the last edge."""
        return pwm_level(duty, t, self.params)

    def edges(self, duty: float, t0: float, t1: float) -> list[tuple[float, int]]:
        """Switching instants of the high side in [t0, t1): (time, state 1 on / 0 off)."""
        room = 2 * (int((t1 - t0) / self.period_s) + 2)
        times, states = np.empty(room), np.empty(room, dtype=np.int64)
        n = pwm_edges(duty, t0, t1, self.params, times, states)
        return list(zip(times[:n].tolist(), states[:n].tolist()))


@dataclass(frozen=True)
class EscSpec:
    rate_hz: float = field(default=400.0, metadata={"min_exclusive": 0.0})
    """Pulse repetition rate: the ESC reads a new command this often."""
    resolution_us: float = field(default=1.0, metadata={"min_exclusive": 0.0})
    min_us: float = 1000.0
    max_us: float = 2000.0


class Esc:
    """A hobby-ESC pulse output: the command range maps onto min_us..max_us pulses."""

    def __init__(self, spec: EscSpec, unit_min: float, unit_max: float) -> None:
        if unit_min >= unit_max:
            raise ValueError(f"unit_min {unit_min} must be below unit_max {unit_max}")
        self.spec, self.unit_min, self.unit_max = spec, unit_min, unit_max
        self.saturated = 0

    def pulse_us(self, value: float) -> float:
        s = self.spec
        frac = (value - self.unit_min) / (self.unit_max - self.unit_min)
        if frac < 0.0 or frac > 1.0:
            self.saturated += 1
            frac = min(max(frac, 0.0), 1.0)
        width = s.min_us + frac * (s.max_us - s.min_us)
        return math.floor(width / s.resolution_us + 0.5) * s.resolution_us

    def value(self, pulse_us: float) -> float:
        s = self.spec
        frac = (pulse_us - s.min_us) / (s.max_us - s.min_us)
        return self.unit_min + frac * (self.unit_max - self.unit_min)
