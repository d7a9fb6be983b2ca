"""The tick loops: offline (one process), plant node and controller node.

The same two cores step in every setting, in the same order, with the same float64 values, so an
ideal lockstep run records exactly what the offline run records. The nodes are thin shells around
the cores: configure -> handshake -> loop(receive, step, send, record) -> terminate.
"""

from __future__ import annotations

import gc
import itertools
import json
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from hil_bridge.board.chains import CommandIn, CommandOut, CommandSpec, MeasureIn, MeasureOut
from hil_bridge.board.faults import FaultSchedule, SignalFaults, fault_rng
from hil_bridge.board.impair import ImpairmentSpec
from hil_bridge.config import Config
from hil_bridge.core import registry
from hil_bridge.core.constants import NS_PER_S
from hil_bridge.core.exits import Exit
from hil_bridge.core.protocols import (
    AdvancesTimeline,
    ControlLaw,
    MotorFaults,
    PlantModel,
    RecordsExtras,
    SensorFaults,
    Timeline,
    Tunes,
    hook,
)
from hil_bridge.core.records import (
    CONTROLLER_CLOCK,
    REALTIME_FLUSH_BYTES,
    EventLog,
    Recorder,
    controller_layout,
    plant_layout,
)
from hil_bridge.core.records import CONTROLLER_TIMING as CONTROLLER_TIMING  # re-exported for the nodes
from hil_bridge.core.records import PLANT_TIMING as PLANT_TIMING
from hil_bridge.core.signals import SignalTable
from hil_bridge.link.base import Interrupted, LinkError, PeerCompleted
from hil_bridge.run.clock import START_DELAY_NS, PlacementError, apply_placement, wait_until
from hil_bridge.run.offline import (
    CONTROLLER_BOARD,
    PLANT_BOARD,
    Loop,
    PythonLoop,
    build_law,
    build_model,
    finite,
    node_rngs,
    offline_loop,
)
from hil_bridge.run.offline import Diverged as Diverged  # re-exported: the nodes raise it too

if TYPE_CHECKING:
    from hil_bridge.link.session import Link
    from hil_bridge.live.tap import NodeTap

COMPUTE_NS = CONTROLLER_CLOCK.index("compute_ns")
"""The controller row's column for the law's compute time (filled in once the frame is sent)."""


class PlantCore:
    """The plant model with its board: measurements out through the DACs, commands in."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        rngs = node_rngs(cfg.run.seed)
        self.model: PlantModel = build_model(cfg, rngs)
        m = self.model
        self.measure_out = MeasureOut([cfg.measure[n] for n in m.outputs.names], cfg.profile,
                                      cfg.dt_s, rngs[PLANT_BOARD])
        self.command_in = CommandIn([cfg.command[n] for n in m.inputs.names], cfg.profile, cfg.link.down,
                                    cfg.substeps, cfg.plant.rate_hz, m.safe_input(), rngs[PLANT_BOARD])
        layout = plant_layout(m)
        self.columns = layout.columns
        """The record's columns, in the order :meth:`row` writes them."""
        self.groups = layout.meta
        self._stretches = hook(m, AdvancesTimeline)
        """Optional: the model's own step through a tick cut into stretches (one call, not one each)."""
        self.faults = FaultSchedule(cfg.faults)
        """``[[faults]]``: every loop calls :meth:`begin` at the top of each tick."""
        self._motors = hook(m, MotorFaults) if self.faults.motors else None
        self._sensing: SignalFaults | None = None
        sensors = hook(m, SensorFaults)
        # Over MAVLink and ArduPilot's JSON path the autopilot loop applies the sensor faults to
        # what it sends (run/px4.py, run/ardupilot.py), not to our measurement chain.
        if self.faults.sensing and sensors is not None and cfg.link.transport not in ("mavlink", "ardupilot"):
            names = m.outputs.names
            groups = {s: [names.index(n) for n in sig] for s, sig in sensors.sensor_signals.items()}
            east, north, up = (names.index(n) for n in sensors.position_enu)
            self._sensing = SignalFaults(self.faults, groups, [(north, 1.0), (east, 1.0), (up, -1.0)],
                                         fault_rng(cfg.run.seed))
            self._safe = [cfg.measure[n].safe_value for n in names]

    def begin(self, tick: int) -> list[dict[str, Any]]:
        """The faults that start or end at ``tick`` (for events.jsonl), a motor fault already
        applied to the model for the tick's step."""
        if not self.faults:
            return []
        if self._motors is not None:
            eff = self.faults.motor_efficiency(tick, self._motors.motor_count)
            if eff is not None:
                self._motors.set_motor_efficiency(eff)
        return self.faults.changes(tick)

    def outbound(self, x: Sequence[float], tick: int) -> list[float]:
        """What the plant board puts on the wire at ``tick``: measurements through its chain
        (after the sensor faults in force)."""
        y = self.model.measure(x, tick)
        if self._sensing is not None:
            y, dropped = self._sensing(tick, y)
            for sensor in dropped:
                for j in self._sensing.groups[sensor]:
                    y[j] = self._safe[j]
        wire: list[float] = self.measure_out(y)
        return wire

    def inbound(self, tick: int, wire: Sequence[float]) -> None:
        """A command frame from the controller (for the link's impairment to deliver; lost in a
        ``down`` link outage)."""
        if self.faults.links and self.faults.link_out(tick, "down"):
            return
        self.command_in.receive(tick, wire)

    def timeline(self, tick: int) -> Timeline:
        """The inputs the actuators get over ``tick``, with every change at its sub-step."""
        return self.command_in.timeline(tick)

    def advance(self, x: Sequence[float], timeline: Timeline, tick: int) -> list[float]:
        """The model's step through the tick's timeline, refusing a state that is not finite."""
        try:
            if len(timeline) == 1:
                nxt: list[float] = self.model.advance(x, timeline[0][1], tick)
            elif self._stretches is not None:
                nxt = self._stretches.advance_timeline(x, timeline, tick)
            else:
                nxt = list(x)
                for n, (first, u) in enumerate(timeline):
                    end = timeline[n + 1][0] if n + 1 < len(timeline) else self.cfg.substeps
                    nxt = self.model.advance(nxt, u, tick, first, end - first)
            problem = None if finite(nxt) else "its state is no longer finite"
        except (ArithmeticError, ValueError) as exc:  # math.cos(inf), overflow in x**2, ...
            problem = str(exc)
        if problem is not None:
            raise Diverged.plant(tick, tick / self.cfg.run.control_rate_hz, problem)
        return nxt

    def chain_stats(self) -> dict[str, Any]:
        return {"down": self.command_in.inbox.impairment.stats(), "down_missing": self.command_in.missing,
                "plant_dac_saturations": sum(d.saturated for d in self.measure_out.dacs if d),
                "plant_adc_saturations": self.command_in.saturations()}

    def row(self, tick: int, x: Sequence[float], u: Sequence[float],
            lateness_ns: int = 0, rtt_ns: int = -1, missed: int = 0) -> list[float]:
        """A record row (:func:`hil_bridge.core.records.plant_layout`); ``rtt_ns`` -1 means no
        round trip was measured (offline, safe-state row)."""
        return [tick, tick / self.cfg.run.control_rate_hz, lateness_ns, rtt_ns, missed,
                *x, *u, *self.model.extras_row(x, u, tick)]


class ControllerCore:
    """The control law with its board: measurements in through the ADCs, commands out."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        rngs = node_rngs(cfg.run.seed)
        self.law: ControlLaw[object] = build_law(cfg, rngs)
        law = self.law
        # Over MAVLink the plant applies the up link (and its faults) to what it sends, so that a
        # foreign autopilot meets them too (hil_bridge.run.px4): here it is ideal.
        mavlink = cfg.link.transport == "mavlink"
        self.measure_in = MeasureIn([cfg.measure[n] for n in law.inputs.names], cfg.profile,
                                    ImpairmentSpec() if mavlink else cfg.link.up,
                                    cfg.substeps, cfg.plant.rate_hz, rngs[CONTROLLER_BOARD])
        self.faults = FaultSchedule(() if mavlink else cfg.faults)
        # Commands that are not the plant's inputs (over MAVLink our controller mixes its U1..U4
        # to PX4's motor outputs) have no chain of their own: ideal.
        self.command_out = CommandOut([cfg.command.get(n, CommandSpec()) for n in law.outputs.names],
                                      cfg.profile)
        self._extras = hook(law, RecordsExtras)
        layout = controller_layout(law)
        self.extras: SignalTable = layout.group("extras")
        """Internal values a law records (optional: ``extras`` and ``extras_row(state)``)."""
        self.columns = layout.columns
        """The record's columns, in the order :meth:`step` writes them."""
        self.groups = layout.meta
        self.state = law.initial_state()

    def step(self, tick: int, wire: Sequence[float]) -> tuple[list[float], list[float]]:
        """(tick, measurement frame) -> (command frame, record row with compute time 0:
        :func:`hil_bridge.core.records.controller_layout`)."""
        y = self.measure_in(tick, wire, bool(self.faults.links) and self.faults.link_out(tick, "up"))
        t = tick / self.cfg.run.control_rate_hz
        ref = self.law.reference(t)
        try:
            self.state, u = self.law.step(self.state, y, ref, t)
            ok = finite(u)
        except (ArithmeticError, ValueError) as exc:
            raise Diverged(f"the control law failed at tick {tick} (t = {t:g} s): {exc}") from None
        if not ok:
            raise Diverged.command(tick, t)
        extras = self._extras.extras_row(self.state) if self._extras is not None and self.extras else []
        return self.command_out(u), [tick, t, 0, *y, *ref, *u, *extras]

    def retune(self, changes: Sequence[tuple[str, float]]) -> None:
        """Parameter changes recorded by a live run (:class:`hil_bridge.core.protocols.Tunes`),
        applied before a tick's step as the controller node applied them."""
        tunes = hook(self.law, Tunes)
        if tunes is None:
            raise ValueError(f"{type(self.law).__name__} has no tunable parameters (protocols.Tunes)")
        for name, value in changes:
            tunes.set_tunable(name, value)

    def chain_stats(self) -> dict[str, Any]:
        return {"up": self.measure_in.inbox.impairment.stats(), "up_missing": self.measure_in.missing,
                "controller_adc_saturations": sum(a.saturated for a in self.measure_in.adcs if a),
                "controller_output_saturations": self.command_out.saturations()}


def check_cores(cfg: Config) -> None:
    """Build both cores once, so that a plugin's own checks fail before anything starts."""
    p, c = PlantCore(cfg), ControllerCore(cfg)
    if cfg.link.transport in ("mavlink", "ardupilot"):
        return  # our controller mixes to PX4's motor outputs (hil_bridge/px4.py); ArduPilot flies alone
    for table, other, what in ((p.model.outputs, c.law.inputs, "plant outputs / controller inputs"),
                               (c.law.outputs, p.model.inputs, "controller outputs / plant inputs")):
        diff = table.difference(other.to_wire())
        if diff:
            raise ValueError(f"{what} do not match: {diff}")


@dataclass
class Outcome:
    """How one loop ended: written as ``ROLE.node.json`` beside its record. It says ``completed``
    only once the loop has said so (:meth:`completed`): until then a run that stops for any
    reason is not mistaken for a finished one."""

    role: str
    code: int = int(Exit.FAILED)
    reason: str = "did not finish"
    ticks: int = 0
    wall_s: float = 0.0
    frames: dict[str, int] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    records: dict[str, np.ndarray] = field(default_factory=dict)
    """The rows of the records held in memory (by record name: ``plant``, ``controller``), when
    they were not written (:func:`simulate_many` with ``write_records`` False); not in the file."""

    def completed(self) -> None:
        self.code, self.reason = int(Exit.OK), "completed"

    def crashed(self, exc: BaseException) -> str:
        """Record an unexpected exception (its traceback goes to stderr, the node's log); returns
        the reason: the exception's last line."""
        traceback.print_exc(file=sys.stderr)
        last = traceback.format_exception_only(type(exc), exc)[-1].strip()
        self.code, self.reason = int(Exit.FAILED), f"internal error: {last}"
        return self.reason

    def write(self, out_dir: Path) -> None:
        body = {"role": self.role, "exit_code": self.code, "reason": self.reason, "ticks": self.ticks,
                "wall_s": self.wall_s, "frames": self.frames, **self.extra}
        (out_dir / f"{self.role}.node.json").write_text(json.dumps(body, indent=1) + "\n")


def simulate(cfg: Config, out_dir: Path,
             changes: dict[int, list[tuple[str, float]]] | None = None) -> Outcome:
    """The offline run (:mod:`hil_bridge.run.offline`) with its records: the compiled loop a
    pairing registers for the plant and the law when it knows the run's chains, else the
    Python loop; both record the same rows. ``changes`` (tick -> [(parameter, value)], a live
    run's, :func:`hil_bridge.live.tap.recorded_changes`) are applied before the law's step of
    their tick, by the Python loop."""
    return _simulate(cfg, out_dir, PlantCore(cfg), ControllerCore(cfg), None, changes)


R = TypeVar("R")


def simulate_many(runs: Iterable[tuple[Config, Path]], write_records: bool = True,
                  then: Callable[[int, Outcome], R] | None = None) -> list[R] | None:
    """The offline runs of ``runs`` (config, folder) flown by the compiled loops a pairing
    registers for their plant and law (``Pairing.lanes``), on threads (one per CPU), each
    recorded as :func:`simulate` records it. ``runs`` is taken one at a time: a run starts on a
    thread once its cores and loop are made, and its flight (outside the GIL) goes on while the
    next one is taken and made here. None where the pairing cannot fly one of them: the runs
    started before it finish and are dropped (the caller runs them all its own way).

    Without ``write_records`` the records' headers are written but their rows are left in
    memory (``Outcome.records``), for a caller that summarises them and would remove them.
    ``then(i, outcome)`` is called on the run's thread as it ends (a summary, a row), and its
    results are returned in the order of ``runs``; without it, the outcomes."""
    if os.environ.get("HIL_PYTHON_LOOP") == "1":
        return None  # (before any run is taken)
    todo = iter(runs)
    first = next(todo, None)
    if first is None:
        return []
    fused = registry.pairing(first[0].plant.cls, first[0].controller.cls)
    if fused is None or fused.lanes is None:
        return None
    lanes = fused.lanes

    def one(i: int, cfg: Config, out_dir: Path, plant: PlantCore, ctrl: ControllerCore, loop: Loop) -> Any:
        out = _simulate(cfg, out_dir, plant, ctrl, loop, in_memory=not write_records)
        return out if then is None else then(i, out)

    from concurrent.futures import Future, ThreadPoolExecutor
    with ThreadPoolExecutor(len(os.sched_getaffinity(0))) as pool:
        started: list[Future[Any]] = []
        for i, (cfg, out_dir) in enumerate(itertools.chain([first], todo)):
            cores = (PlantCore(cfg), ControllerCore(cfg))
            loops = lanes([cores])
            if loops is None:
                for run in started:
                    run.cancel()
                return None
            started.append(pool.submit(one, i, cfg, out_dir, *cores, loops[0]))
        return [run.result() for run in started]


def _simulate(cfg: Config, out_dir: Path, plant: PlantCore, ctrl: ControllerCore,
              loop: Loop | None, changes: dict[int, list[tuple[str, float]]] | None = None,
              in_memory: bool = False) -> Outcome:
    """:func:`simulate` with its cores made, and its loop (None: :func:`offline_loop`'s, or the
    Python loop with ``changes``); ``in_memory``: the records' rows into ``Outcome.records``."""
    model = plant.model
    prec = Recorder(out_dir / "plant", plant.columns, PLANT_TIMING, plant.groups, in_memory=in_memory)
    crec = Recorder(out_dir / "controller", ctrl.columns, CONTROLLER_TIMING, ctrl.groups,
                    in_memory=in_memory)
    out = Outcome("offline")
    events = EventLog(out_dir / "events.jsonl", "offline")
    if loop is None:
        loop = (offline_loop(plant, ctrl, lambda e: events.emit(**e)) if not changes
                else PythonLoop(plant, ctrl, lambda e: events.emit(**e), changes))
    for tick, applied in sorted((changes or {}).items()):
        for name, value in applied:
            events.emit("param", tick=tick, name=name, value=value, replayed=True)

    def write(prows: np.ndarray, crows: np.ndarray) -> None:
        prec.write_block(prows)
        crec.write_block(crows)

    start = time.perf_counter()
    try:
        try:
            loop.run(cfg.run.ticks, write)
        finally:
            out.ticks = loop.ticks
        out.completed()
    except Diverged as exc:
        out.code, out.reason = exc.exit_code, str(exc)
    except Exception as exc:  # a fault in a plugin or in the bench: a crash, never a completion
        events.emit("crashed", reason=out.crashed(exc), tick=out.ticks)
        if isinstance(loop, PythonLoop):  # a compiled loop keeps its state to itself
            safe = model.safe_input()
            prec.write(plant.row(out.ticks, loop.x, safe))
            events.emit("safe_state", inputs=dict(zip(model.inputs.names, safe)), reason=out.reason)
    finally:
        out.extra["chains"] = {**plant.chain_stats(), **ctrl.chain_stats()}
        out.wall_s = time.perf_counter() - start
        prec.close()
        crec.close()
        if in_memory:
            out.records = {"plant": prec.data(), "controller": crec.data()}
        out.write(out_dir)
    return out


class StopFlag:
    """Set by SIGINT/SIGTERM; the loops check it every tick and every wait slice."""

    def __init__(self) -> None:
        self.set = False
        self.signal = ""

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handler)

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        self.set = True
        self.signal = signal.Signals(signum).name

    def __call__(self) -> bool:
        return self.set


def start_node(role: str, cfg: Config, out_dir: Path, cpu: int) -> tuple[EventLog, Outcome, StopFlag]:
    """What every node does first, whatever its transport: event log, outcome, signal handlers,
    placement. A placement the OS refuses is recorded (exit 2, a ``refused`` event): the caller
    checks ``outcome.code`` before going on."""
    events = EventLog(out_dir / "events.jsonl", role)
    out = Outcome(role)
    stop = StopFlag()
    stop.install()
    node_cfg = cfg.plant if role == "plant" else cfg.controller
    try:
        out.extra["placement"] = apply_placement(role, cpu, node_cfg.rt_priority)
    except PlacementError as exc:
        out.code, out.reason = int(Exit.CONFIG), str(exc)
        events.emit("refused", reason=out.reason)
    # Everything start-up built (modules, numba's and numpy's tables, the cores) is moved out of
    # the collector's reach: a full collection of it took about 20 ms here, several lost ticks
    # in a real-time run; the loop's own short-lived objects are still collected.
    gc.collect()
    gc.freeze()
    return events, out, stop


def _run_node(role: str, cfg: Config, endpoint: str, out_dir: Path, cpu: int,
              loop: Callable[[Link, Outcome, StopFlag], None], rx: SignalTable, tx: SignalTable,
              on_fault: Callable[[str], None], stats: Callable[[], dict[str, Any]],
              tap: NodeTap | None = None, tap_extra: Callable[[], dict[str, Any]] = dict) -> Outcome:
    """The shell both nodes share: placement, link, handshake, loop, the agreed end (the live
    view's ``tap``, if any, told how it ended)."""
    events, out, stop = start_node(role, cfg, out_dir, cpu)
    if out.code == int(Exit.CONFIG):
        out.write(out_dir)
        return out
    from hil_bridge.link.session import open_link  # the transports: only the nodes need them
    try:
        link = open_link(role, endpoint, cfg.link, rx=rx, tx=tx, stop=stop,
                         realtime=cfg.run.mode == "realtime")
    except LinkError as exc:
        out.code, out.reason = exc.exit_code, str(exc)
        events.emit("link_failed", reason=out.reason)
        out.write(out_dir)
        return out
    events.emit("started", endpoint=endpoint, mode=cfg.run.mode, config_hash=cfg.hash)
    bye: str | None = None
    if tap is not None:
        tap.stats = lambda: {"link": dict(link.counters), "chains": stats(), **tap_extra()}
        tap.set_state("handshake")
    try:
        link.handshake(cfg.resolved_shared, cfg.hash)
        events.emit("handshake", peer=link.peer_role)
        loop(link, out, stop)
        events.emit("ticks_done", ticks=out.ticks)
        confirmed = link.finish(out.ticks)
        events.emit("end", ticks=out.ticks, peer_ticks=link.peer_ended, confirmed=confirmed)
        out.completed()
    except (LinkError, Diverged) as exc:
        out.code, out.reason = exc.exit_code, str(exc)
        if isinstance(exc, Interrupted) and stop.signal:
            out.reason = f"interrupted by {stop.signal}"
        bye = out.reason
        on_fault(out.reason)
        events.emit("stopped", reason=out.reason, tick=out.ticks)
    except Exception as exc:  # an internal fault must still leave a safe, readable run
        bye = out.crashed(exc)
        on_fault(out.reason)
        events.emit("crashed", reason=out.reason, tick=out.ticks)
    finally:
        out.frames = dict(link.counters)
        out.extra["chains"] = stats()
        link.close(reason=bye)
        if tap is not None:
            out.extra["tap"] = dict(tap.counters)
            tap.close("ended", out.reason, out.ticks)
        out.write(out_dir)
        events.emit("exit", code=out.code, reason=out.reason, ticks=out.ticks, wall_s=out.wall_s)
    return out


def node_recorder(cfg: Config, base: Path, columns: SignalTable, timing: Sequence[str],
                  meta: dict[str, Any]) -> Recorder:
    """A node's record; in real time written in small pieces (:data:`REALTIME_FLUSH_BYTES`), so
    that no tick carries the write of half a second of rows."""
    flush = REALTIME_FLUSH_BYTES if cfg.run.mode == "realtime" else 0
    return Recorder(base, columns, timing, meta, flush_bytes=flush)


def node_tap(cfg: Config, role: str, prefix: str | None, columns: SignalTable, groups: dict[str, Any],
             events: EventLog, tunes: Tunes | None = None) -> NodeTap | None:
    """The live view's tap of a node (:mod:`hil_bridge.live.tap`), if ``prefix`` is given."""
    if prefix is None:
        return None
    from hil_bridge.live.tap import NodeTap, every_ticks  # (its socket library: only a tapped node)
    meta = {"columns": list(columns.names), "units": list(columns.units), "name": cfg.run.name,
            "plant": cfg.resolved["plant"]["model"], "rate_hz": cfg.run.control_rate_hz,
            "ticks": cfg.run.ticks, "mode": cfg.run.mode, **groups}
    return NodeTap(prefix, role, meta, every_ticks(cfg.run.control_rate_hz), events, tunes,
                   lockstep=cfg.run.mode == "lockstep")


def run_plant(cfg: Config, endpoint: str, out_dir: Path, cpu: int, tap_prefix: str | None = None) -> Outcome:
    core = PlantCore(cfg)
    model = core.model
    rec = node_recorder(cfg, out_dir / "plant", core.columns, PLANT_TIMING, core.groups)
    events = EventLog(out_dir / "events.jsonl", "plant")
    state: dict[str, Any] = {"x": model.initial_state(), "tick": 0, "missed": 0}
    tap = node_tap(cfg, "plant", tap_prefix, core.columns, core.groups, events)

    def loop(link: Link, out: Outcome, stop: StopFlag) -> None:
        rate, substeps, ticks = cfg.run.control_rate_hz, cfg.substeps, cfg.run.ticks
        realtime = cfg.run.mode == "realtime"
        spin_ns = cfg.run.spin_us * 1000
        faults = bool(core.faults)
        x = state["x"]
        start = time.monotonic_ns() + START_DELAY_NS
        t0 = time.perf_counter()
        try:
            for k in range(ticks):
                if stop.set:
                    raise Interrupted("interrupted")
                if faults:  # (a run without faults makes no call for them)
                    for e in core.begin(k):
                        events.emit(**e)
                lateness = missed = 0
                next_deadline = None
                if realtime:
                    deadline = start + k * NS_PER_S // rate
                    next_deadline = start + (k + 1) * NS_PER_S // rate
                    lateness = wait_until(deadline, spin_ns)
                sent = link.send(k, k * substeps, core.outbound(x, k))
                frame = link.wait_data(k, next_deadline)
                if frame is None:  # realtime: the answer missed its deadline; the chain holds
                    missed, rtt = 1, -1
                else:
                    rtt = time.monotonic_ns() - sent
                    core.inbound(k, frame.values)
                    if realtime and lateness > NS_PER_S // rate:
                        missed = 1
                timeline = core.timeline(k)
                row = core.row(k, x, timeline[0][1], lateness, rtt, missed)
                rec.write(row)
                if missed:
                    state["missed"] += 1
                x = core.advance(x, timeline, k)
                state["x"], state["tick"] = x, k + 1
                out.ticks = k + 1
                if tap is not None and k + 1 >= tap.next:  # the live view: never waits, unless paused
                    tap.after(k + 1, row, link.hold)
        finally:
            out.wall_s = time.perf_counter() - t0

    def on_fault(reason: str) -> None:
        safe = model.safe_input()
        rec.write(core.row(state["tick"], state["x"], safe))
        events.emit("safe_state", inputs=dict(zip(model.inputs.names, safe)), reason=reason)

    try:
        return _run_node("plant", cfg, endpoint, out_dir, cpu, loop, rx=model.inputs, tx=model.outputs,
                         on_fault=on_fault, stats=core.chain_stats, tap=tap,
                         tap_extra=lambda: {"missed": state["missed"]})
    finally:
        rec.close()


def run_controller(cfg: Config, endpoint: str, out_dir: Path, cpu: int,
                   tap_prefix: str | None = None) -> Outcome:
    core = ControllerCore(cfg)
    law = core.law
    rec = node_recorder(cfg, out_dir / "controller", core.columns, CONTROLLER_TIMING, core.groups)
    events = EventLog(out_dir / "events.jsonl", "controller")
    tap = node_tap(cfg, "controller", tap_prefix, core.columns, core.groups, events, hook(law, Tunes))

    def loop(link: Link, out: Outcome, stop: StopFlag) -> None:
        # In real time the controller answers the newest frame: one the plant could not send,
        # or ticks this node fell behind by, are jumped over (counted ``skipped``), not waited for.
        newest = cfg.run.mode == "realtime"
        t0 = time.perf_counter()
        k = 0
        try:
            while k < cfg.run.ticks:
                if stop.set:
                    raise Interrupted("interrupted")
                frame = link.wait_data(k, newest=newest)
                assert frame is not None  # no deadline: wait_data returns a frame or raises
                k = frame.tick
                begin = time.monotonic_ns()
                u, row = core.step(k, frame.values)
                sent = link.send(k, frame.due, u, echo_ns=frame.send_ns)
                row[COMPUTE_NS] = sent - begin
                rec.write(row)
                k += 1
                out.ticks = k
                if tap is not None and k >= tap.next:  # the live view; a change applies from tick k
                    tap.after(k, row)
        except PeerCompleted as end:
            # The plant ran all its ticks while this node was behind: the run is complete, and
            # its ticks are the plant's (the ticks it jumped over have no row in its record).
            out.ticks = max(out.ticks, end.ticks)
        finally:
            out.wall_s = time.perf_counter() - t0

    def on_fault(reason: str) -> None:
        events.emit("safe_state", outputs="no further commands", reason=reason)

    try:
        return _run_node("controller", cfg, endpoint, out_dir, cpu, loop, rx=law.inputs, tx=law.outputs,
                         on_fault=on_fault, stats=core.chain_stats, tap=tap)
    finally:
        rec.close()
