"""A run's board chains planned ahead, for a compiled loop: every seeded draw taken in Python,
from the chains' own generators and in the order the chains take them tick by tick.

The draws of a link's impairment and of a board's noisy converters do not depend on the plant's
state: which frame a receiver holds at each tick, where each command frame lands in its tick,
and the noise each conversion adds are fixed by the seed alone. :func:`plan_chains` computes
them from a run's two cores (:class:`hil_bridge.run.cores.PlantCore` and ``ControllerCore``)
before the run; a compiled loop then applies the deterministic rest (the conversions, with
:func:`hil_bridge.board.converters.convert_frame`, the kernel the chains call) and gives the
ordinary loop's rows bit for bit. After the run, :meth:`ChainPlan.settle` leaves the cores'
statistics (frames sent and lost, realised delays, missing ticks, saturations) as the ordinary
loop would have left them.

What it covers (:func:`plan_chains` returns None otherwise): sensors that only scale, any ADC
and DAC with its noise, commands that are all ``dac`` or all ``ideal``, and per direction a link
with a constant delay, uniform or normal jitter (correlated or not), or one of the loss models
without jitter; no duplication, no reordering. Each impairment draws from one of its streams a
fixed number of values per frame, so each draw block's place among the other stages' is known.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil_bridge.board.chains import IDEAL, CommandIn, MeasureIn, MeasureOut
from hil_bridge.board.converters import ConverterBank, Draws
from hil_bridge.board.impair import Impairment, ImpairmentSpec

# How a receiver reads a tick's frames (:attr:`ChainPlan.down_mode`).
RX_IDEAL, RX_RAW, RX_BANK = 0, 1, 2
"""Ideal chain (the frame of the tick, as sent); a link only (frames as they arrive); a link and
the receiving board's converters (each arriving frame through its bank)."""
HOLD, SAFE = -1, -2
"""``up_src`` and ``down_missing``: no frame this tick (hold the last one), or the safe values."""


@dataclass
class LinkDraws:
    """One direction's impairment over ``ticks`` frames (one sent per tick, at its first
    sub-step): each frame's due sub-step, -1 if lost, and the realised delays of the others."""

    due: np.ndarray
    delays_s: np.ndarray
    ideal: bool
    """An ideal link: its frames are counted, no delay is drawn or kept."""


def _impairment_stream(spec: ImpairmentSpec, imp: Impairment) -> tuple[Draws | None, int] | None:
    """The one stream an impairment draws from and how many values per frame; None if it
    draws from several, or a number per frame that depends on the draws."""
    if spec.duplicate or spec.reorder:
        return None
    if spec.loss == "none":
        if spec.jitter_s == 0.0:
            return None, 0
        if spec.jitter_dist == "uniform":
            return imp._uniform, 1
        if spec.jitter_dist == "normal":
            return imp._normal, 1
        return None
    if spec.jitter_s != 0.0:
        return None  # the jitter's draws would follow the losses
    return imp._uniform, 2 if spec.loss == "gilbert-elliott" else 1


def _link(spec: ImpairmentSpec, imp: Impairment, values: np.ndarray, frames: int, substeps: int,
          rate_hz: int) -> LinkDraws:
    """The dues of frames 0 .. frames - 1 from the impairment's draws ``values`` (the
    arithmetic of :meth:`Impairment.deliveries`, a frame sent at sub-step ``k * substeps``)."""
    send = np.arange(frames, dtype=np.int64) * substeps
    lost = np.zeros(frames, dtype=np.bool_)
    if spec.loss == "random":
        lost = values[:frames] < spec.loss_p
    elif spec.loss != "none":  # the loss model's states walk in the impairment's own code
        walker = copy.copy(imp)
        walker.state = 1
        feed = iter(values.tolist())
        walker._uniform = _Feed(feed)  # type: ignore[assignment]
        lost = np.array([walker._lost() for _ in range(frames)], dtype=np.bool_)
    if spec.jitter_s == 0.0:
        delay = np.full(frames, spec.delay_s + 0.0)
    else:
        e = 2.0 * values[:frames] - 1.0 if spec.jitter_dist == "uniform" else values[:frames]
        rho = spec.jitter_correlation
        if rho:
            z, c, walk = 0.0, math.sqrt(1.0 - rho * rho), e.tolist()
            for i, ei in enumerate(walk):
                z = rho * z + c * ei
                walk[i] = z
            e = np.array(walk)
        delay = spec.delay_s + spec.jitter_s * e
    delay = np.where(delay > 0.0, delay, 0.0)  # max(0.0, d): 0.0 unless d > 0
    due = send + np.ceil(delay * rate_hz - 1e-9).astype(np.int64)
    due = np.where(lost, -1, due)
    kept = ~lost
    due[kept] = np.maximum.accumulate(due[kept]) if kept.any() else due[kept]  # a FIFO wire
    return LinkDraws(due, np.where(kept, delay, np.nan), spec.ideal)


class _Feed:
    """Values drawn ahead, handed out as :class:`Draws` hands out its own."""

    def __init__(self, values: Any) -> None:
        self._values = values

    def next(self) -> float:
        return float(next(self._values))


def _draw_in_order(stream: Draws | None, per_frame: int, ticks: int, converters: Sequence[Draws],
                   uses: Callable[[np.ndarray, int], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Take one board's draws in the order its chains take them: each tick, the impairment's
    (``per_frame`` values of ``stream`` for the frame sent), then each noisy converter's (one
    value per use, in the converters' order). ``uses(values, known)`` gives the tick of each
    conversion up to tick ``known`` (exclusive) from the impairment's values so far. Returns
    (the impairment's values, the converters' values: one row per use)."""
    block = Draws.BLOCK
    total = ticks * per_frame if stream is not None else 0
    parts: list[np.ndarray] = []
    taken = 0  # the impairment's values taken
    noise: list[list[np.ndarray]] = [[] for _ in converters]
    used = 0  # conversions whose draws are taken
    while True:
        known = ticks if taken >= total else taken // per_frame  # frames whose values are all taken
        values = np.concatenate(parts) if parts else np.empty(0)
        at = uses(values, known)
        if converters and used < np.count_nonzero(at < known):
            for d, rows in zip(converters, noise):  # each converter's next block, in their order
                rows.append(d.take(block))
            used += block
        elif taken < total:
            assert stream is not None
            parts.append(stream.take(block))
            taken += block
        else:  # the impairment's values all taken: every use was known, and taken above
            break
    values = np.concatenate(parts) if parts else np.empty(0)
    n_uses = len(uses(values, ticks))
    table = (np.stack([np.concatenate(r)[:n_uses] for r in noise], axis=1) if converters
             else np.zeros((n_uses, 0)))
    return values, table


def _noise_table(bank: ConverterBank, draws: np.ndarray) -> np.ndarray:
    """The converters' draws (one column per noisy converter) as a (uses, signals) table; no
    rows when no converter is noisy."""
    if draws.shape[1] == 0:
        return np.zeros((0, len(bank.converters)))
    out = np.zeros((draws.shape[0], len(bank.converters)))
    for col, i in enumerate(i for i, d in enumerate(bank.noises) if d is not None):
        out[:, i] = draws[:, col]
    return out


def _noisy(bank: ConverterBank) -> list[Draws]:
    return [d for d in bank.noises if d is not None]


@dataclass
class ChainPlan:
    """Everything a compiled loop needs of one run's chains (arrays over its ``ticks``)."""

    measure_out: np.ndarray | None
    """The plant board's bank parameters (None: ideal, the state as measured goes out)."""
    sensors: np.ndarray
    """(measurements, 3): whether the sensor stage applies, its gain and bias (``gain x + bias``)."""
    measure_in: np.ndarray | None
    """The controller board's bank parameters (None: ideal: the frame of the tick, as sent)."""
    up_src: np.ndarray
    """(ticks,) the frame the controller holds after tick k's releases, HOLD or SAFE."""
    up_noise: np.ndarray
    """(ticks, measurements) the controller ADCs' standard normal draws (0: noiseless; no rows
    when none is noisy)."""
    held0: np.ndarray
    """What the controller holds before any frame came (volts), and its safe values."""
    safe_up: np.ndarray
    command_out: np.ndarray | None
    """The controller board's DAC bank (None: ideal)."""
    down_mode: int
    down_first: np.ndarray
    """(ticks + 1,) tick k's arrivals are entries down_first[k] .. down_first[k + 1] - 1."""
    down_offset: np.ndarray
    down_src: np.ndarray
    down_noise: np.ndarray
    """Per arrival: its sub-step within the tick, the tick it was sent at, its ADCs' draws (no
    rows when none is noisy)."""
    down_missing: np.ndarray
    """(ticks,) 0: frames arrived; HOLD or SAFE: none did."""
    command_in: np.ndarray | None
    safe_down: np.ndarray
    up: LinkDraws | None
    down: LinkDraws | None

    def settle(self, plant: Any, ctrl: Any, up_frames: int, down_frames: int,
               counts: dict[str, np.ndarray]) -> None:
        """Leave the cores' statistics as the ordinary loop leaves them after the controller
        board received ``up_frames`` frames and the plant board ``down_frames``; ``counts`` holds
        each bank's saturations by signal (``measure_out``, ``measure_in``, ``command_out``,
        ``command_in``)."""
        banks = {"measure_out": plant.measure_out.bank, "measure_in": ctrl.measure_in.bank,
                 "command_out": ctrl.command_out.bank, "command_in": plant.command_in.bank}
        for name, got in counts.items():
            banks[name].counts += got
        if self.up is not None:
            _settle_link(ctrl.measure_in.inbox.impairment, self.up, up_frames)
            ctrl.measure_in.missing += int(np.count_nonzero(self.up_src[:up_frames] < 0))
        if self.down is not None:
            _settle_link(plant.command_in.inbox.impairment, self.down, down_frames)
            plant.command_in.missing += int(np.count_nonzero(self.down_missing[:down_frames] != 0))


def _settle_link(imp: Impairment, link: LinkDraws, frames: int) -> None:
    """The impairment's counters after ``frames`` frames, as :meth:`Impairment.deliveries` keeps them."""
    imp.sent += frames
    if link.ideal:
        return
    lost = link.due[:frames] < 0
    imp.lost += int(lost.sum())
    imp.delays_s.extend(link.delays_s[:frames][~lost].tolist())
    if lost.any():  # each run of lost frames is a burst, closed by the next frame delivered
        edges = np.diff(np.concatenate([[0], lost.view(np.int8), [0]]))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        lengths = (ends - starts).tolist()
        if ends[-1] == frames:  # still open
            imp._burst = lengths.pop()
        imp.bursts.extend(lengths)


def plan_chains(plant: Any, ctrl: Any) -> ChainPlan | None:
    """The plan of the chains of a run's cores (fresh: nothing drawn yet), or None if they have
    a stage this plan does not cover (module docstring)."""
    cfg = plant.cfg
    ticks, substeps, rate = cfg.run.ticks, cfg.substeps, cfg.plant.rate_hz
    mo: MeasureOut = plant.measure_out
    mi: MeasureIn = ctrl.measure_in
    ci: CommandIn = plant.command_in
    if not mo.ideal and any(s.noise_std or s.filter_tau_s for s in mo.specs):
        return None  # a sensor's noise or filter: draws and state this plan does not take
    outs = {s.output for s in ctrl.command_out.specs}
    if outs - {IDEAL, "dac"} or len(outs) > 1 or {s.output for s in ci.specs} != outs:
        return None
    up_spec, down_spec = cfg.link.up, cfg.link.down
    up_imp, down_imp = mi.inbox.impairment, ci.inbox.impairment
    up_stream = _impairment_stream(up_spec, up_imp) if not mi.ideal else (None, 0)
    down_stream = _impairment_stream(down_spec, down_imp) if not ci.ideal else (None, 0)
    if up_stream is None or down_stream is None:
        return None

    # The controller board: the up link's draws, then each ADC's, every tick.
    if mi.ideal:
        up, up_src, up_noise = None, np.zeros(ticks, dtype=np.int64), np.zeros((0, len(mi.specs)))
    else:
        def every_tick(values: np.ndarray, known: int) -> np.ndarray:
            return np.arange(ticks)
        values, draws = _draw_in_order(*up_stream, ticks, _noisy(mi.bank), every_tick)
        up = _link(up_spec, up_imp, values, ticks, substeps, rate)
        up_src = _held(up.due, ticks, substeps, up_spec.on_missing == "safe")
        up_noise = _noise_table(mi.bank, draws)

    # The plant board: the down link's draws each tick, then its ADCs' for each frame arriving.
    mode = RX_IDEAL if ci.ideal else RX_BANK if outs == {"dac"} else RX_RAW
    if ci.ideal:
        down = None
        first = np.arange(ticks + 1, dtype=np.int64)
        offset, src = np.zeros(ticks, dtype=np.int64), np.arange(ticks, dtype=np.int64)
        down_noise, missing = np.zeros((0, len(ci.specs))), np.zeros(ticks, dtype=np.int64)
    else:
        def arrivals(values: np.ndarray, known: int) -> np.ndarray:
            due = _link(down_spec, down_imp, values, min(ticks, known), substeps, rate).due
            at: np.ndarray = due[due >= 0] // substeps
            inside: np.ndarray = at[at < ticks]
            return inside
        noisy = _noisy(ci.bank) if mode == RX_BANK else []
        values, draws = _draw_in_order(*down_stream, ticks, noisy, arrivals)
        down = _link(down_spec, down_imp, values, ticks, substeps, rate)
        kept = np.flatnonzero(down.due >= 0)
        at = down.due[kept] // substeps
        keep = at < ticks
        kept, at = kept[keep], at[keep]
        first = np.searchsorted(at, np.arange(ticks + 1), side="left").astype(np.int64)
        offset, src = down.due[kept] - at * substeps, kept.astype(np.int64)
        down_noise = _noise_table(ci.bank, draws) if mode == RX_BANK else np.zeros((0, len(ci.specs)))
        empty = np.diff(first) == 0
        missing = np.where(empty, SAFE if down_spec.on_missing == "safe" else HOLD, 0).astype(np.int64)

    return ChainPlan(
        measure_out=None if mo.ideal else mo.bank.params,
        sensors=np.array([(float(mo._sensing and not sensor.identity), sensor.spec.gain, sensor.spec.bias)
                          for sensor in mo.sensors]).reshape(-1, 3),
        measure_in=None if mi.ideal else mi.bank.params,
        up_src=up_src, up_noise=up_noise, held0=np.array(mi.held, dtype=float),
        safe_up=np.array([s.safe_value * s.volts_per_unit + s.offset_v for s in mi.specs]),
        command_out=None if ctrl.command_out.ideal else ctrl.command_out.bank.params,
        down_mode=mode, down_first=first, down_offset=offset, down_src=src, down_noise=down_noise,
        down_missing=missing, command_in=ci.bank.params if mode == RX_BANK else None,
        safe_down=np.array([s.safe_value for s in ci.specs], dtype=float), up=up, down=down)


def _held(due: np.ndarray, ticks: int, substeps: int, safe: bool) -> np.ndarray:
    """The frame a receiver that releases at each tick's first sub-step holds after tick k's
    releases (the last frame due by then, in the FIFO's order), or HOLD / SAFE when none came."""
    kept = np.flatnonzero(due >= 0)
    release = -(-due[kept] // substeps)  # the first tick k with due <= k * substeps
    out = np.full(ticks, SAFE if safe else HOLD, dtype=np.int64)
    last = np.flatnonzero(np.diff(np.append(release, np.iinfo(np.int64).max)) != 0)  # of each tick
    last = last[release[last] < ticks]
    out[release[last]] = kept[last]
    return out
