"""The offline loop, defined once: both cores in one process, no sockets.

Everything an offline run is made of is written here, and every loop that flies one uses it: the
Python loop (:class:`PythonLoop`, behind ``hil sim`` and the tuner's one-by-one runs), the
compiled loops a pairing offers (``pairings.sapf``'s lane, ``pairings.quadrotor``'s lane and
swarm), and the tuner's cost.

- **Start** (the warm-up before tick 0): the generators come from the run's seed
  (:func:`node_rngs`, one stream per role); the model and the law are built with theirs
  (:func:`build_model`, :func:`build_law`), which loads their compiled kernels; the plant starts
  from ``initial_state()``, the law from its ``initial_state()``.
- **A tick** ``k`` at ``t = k / control_rate_hz``: the law steps on the plant's measurement of
  the state at the start of the tick; the plant then advances through the tick with the command
  its board delivers.
- **The record layout**: :func:`hil_bridge.core.records.plant_layout` and ``controller_layout``.
- **Divergence** (:func:`finite`, :class:`Diverged`): a tick whose command, or whose next plant
  state, has a left-to-right sum that is not finite ends the run. A diverging command leaves no
  row for its tick; a diverging plant leaves both rows of its tick (the state it started from).
- **The cost** (:func:`flight_cost`): the tuner's figure of one run; a run that diverged costs
  :data:`DIVERGED_COST`.
"""

from __future__ import annotations

import math
import os
from array import array
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from hil_bridge.analysis import metrics
from hil_bridge.config import Config, TuneSection
from hil_bridge.core import registry
from hil_bridge.core.exits import Exit
from hil_bridge.core.protocols import ControlLaw, PlantModel, law_extras
from hil_bridge.core.records import controller_layout, plant_layout
from hil_bridge.core.signals import SignalTable

if TYPE_CHECKING:
    from hil_bridge.run.cores import ControllerCore, PlantCore

DIVERGED_COST = 1e12
"""The cost of a run that diverged: far above any finite run's (an ITAE of a metre over 20 s
is about 200), so the swarm leaves it behind, and finite, so the PSO's arithmetic stays finite."""

BLOCK_TICKS = 10000
"""Ticks of rows a loop hands over at once: they reach the record at least this often."""

PLANT_MODEL, LAW, PLANT_BOARD, CONTROLLER_BOARD = range(4)
"""The generators :func:`node_rngs` spawns, by role."""


class Diverged(Exception):
    """The plant's state or the law's command is no longer finite: the loop went unstable."""

    exit_code = int(Exit.DIVERGED)

    @classmethod
    def plant(cls, tick: int, t: float, problem: str = "its state is no longer finite") -> Diverged:
        return cls(f"the plant diverged at tick {tick} (t = {t:g} s): {problem}")

    @classmethod
    def command(cls, tick: int, t: float) -> Diverged:
        return cls(f"the control law's command is not finite at tick {tick} (t = {t:g} s)")


def finite(values: Sequence[float]) -> bool:
    """The divergence rule: whether the left-to-right sum of ``values`` is finite (a NaN or an
    infinity anywhere, or an overflow of the sum, is not). Compiled loops apply the same rule
    with :func:`hil_bridge.core.compiled.finite_sum`."""
    return math.isfinite(sum(values))


def node_rngs(seed: int) -> tuple[np.random.Generator, ...]:
    """Independent generators derived from the run's seed, indexed by :data:`PLANT_MODEL`,
    :data:`LAW`, :data:`PLANT_BOARD` (the plant board's chain stages) and
    :data:`CONTROLLER_BOARD`."""
    return tuple(np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4))


def build_model(cfg: Config, rngs: Sequence[np.random.Generator]) -> PlantModel:
    """The run's plant model (its constructor loads its compiled kernels)."""
    return cfg.plant.cls(cfg.plant.parts, cfg.dt_s, cfg.substeps, rngs[PLANT_MODEL])


def build_law(cfg: Config, rngs: Sequence[np.random.Generator]) -> ControlLaw[object]:
    """The run's control law (its constructor loads its compiled kernels)."""
    return cfg.controller.cls(cfg.controller.parts, cfg.dt_s, rngs[LAW])


Write = Callable[[np.ndarray, np.ndarray], None]
"""Where a loop hands its rows: (plant rows, controller rows), as 2-D arrays in record layout."""


class Loop(Protocol):
    """An offline loop over a plant core and a controller core (this module's, or a pairing's
    compiled ``lane``)."""

    ticks: int
    """Ticks completed."""

    def run(self, n: int, write: Write) -> None:
        """Ticks 0 .. n - 1, the rows handed to ``write`` in blocks; raises :class:`Diverged`
        after writing the rows up to it."""


class PythonLoop:
    """The offline loop stepping the cores from Python, tick by tick: every chain, every plant
    and law. ``x`` is the plant state at the start of tick ``ticks``."""

    def __init__(self, plant: PlantCore, ctrl: ControllerCore,
                 on_event: Callable[[dict[str, Any]], None] | None = None,
                 changes: dict[int, list[tuple[str, float]]] | None = None) -> None:
        self.plant, self.ctrl = plant, ctrl
        self.x: list[float] = plant.model.initial_state()
        self.ticks = 0
        self.on_event = on_event
        """Where the faults' starts and ends go (``events.jsonl``), if anywhere."""
        self.changes = changes or {}
        """Parameter changes of the law, applied before the step of their tick (a live run's,
        replayed: ``hil sim --replay``)."""

    def run(self, n: int, write: Write) -> None:
        plant, ctrl = self.plant, self.ctrl
        widths = len(plant.columns), len(ctrl.columns)
        prows, crows = array("d"), array("d")

        def hand_over() -> None:
            nonlocal prows, crows
            write(np.frombuffer(prows).reshape(-1, widths[0]), np.frombuffer(crows).reshape(-1, widths[1]))
            prows, crows = array("d"), array("d")  # new buffers: a sink may keep the arrays it got

        x = self.x
        faulty = bool(plant.faults)
        changes = self.changes
        try:
            for k in range(n):
                if faulty:
                    for e in plant.begin(k):
                        if self.on_event is not None:
                            self.on_event(e)
                if changes and k in changes:
                    ctrl.retune(changes[k])
                wire_u, crow = ctrl.step(k, plant.outbound(x, k))
                _extend(crows, crow, widths[1], "controller")
                plant.inbound(k, wire_u)
                timeline = plant.timeline(k)
                _extend(prows, plant.row(k, x, timeline[0][1]), widths[0], "plant")
                x = self.x = plant.advance(x, timeline, k)
                self.ticks = k + 1
                if self.ticks % BLOCK_TICKS == 0:
                    hand_over()
        finally:
            if prows or crows:
                hand_over()


def _extend(rows: array[float], row: Sequence[float], width: int, record: str) -> None:
    if len(row) != width:
        raise ValueError(f"{record}: row of {len(row)} values, expected {width}")
    rows.extend(row)


def offline_loop(plant: PlantCore, ctrl: ControllerCore,
                 on_event: Callable[[dict[str, Any]], None] | None = None) -> Loop:
    """The compiled offline loop registered for this plant and law (a pairing's ``lane``), else
    the :class:`PythonLoop` (always with ``HIL_PYTHON_LOOP=1``, to compare the two, and with
    ``[[faults]]``, which the cores apply: ``on_event`` gets their starts and ends)."""
    fused = registry.pairing(type(plant.model), type(ctrl.law))
    if plant.faults:
        return PythonLoop(plant, ctrl, on_event)
    if fused is not None and fused.lane is not None and os.environ.get("HIL_PYTHON_LOOP") != "1":
        lane: Loop | None = fused.lane(plant, ctrl)
        if lane is not None:
            return lane
    return PythonLoop(plant, ctrl)


# ---------------------------------------------------------------------------------------------
# The cost of one run


def cost_references(law: Any) -> SignalTable:
    """What a flight's ``refs`` hold: the law's references, then its recorded extras (where
    the filter's current loop keeps ``i_c_ref``)."""
    refs: SignalTable = law.references + law_extras(law)
    return refs


def fly(plant: PlantCore, ctrl: ControllerCore, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An offline run without records, for its cost: (plant states, references + extras,
    commands), one row per tick, taken from the record rows of :func:`offline_loop`. Raises
    :class:`Diverged`."""
    p_layout, c_layout = plant_layout(plant.model), controller_layout(ctrl.law)
    state, refs = p_layout.span("state"), c_layout.span("references")
    outputs, extras = c_layout.span("outputs"), c_layout.span("extras")
    states = np.empty((n, state.stop - state.start))
    references = np.empty((n, refs.stop - refs.start + extras.stop - extras.start))
    commands = np.empty((n, outputs.stop - outputs.start))
    done = [0]

    def keep(prows: np.ndarray, crows: np.ndarray) -> None:
        k, m = done[0], len(crows)
        states[k:k + len(prows)] = prows[:, state]
        references[k:k + m] = np.hstack([crows[:, refs], crows[:, extras]])
        commands[k:k + m] = crows[:, outputs]
        done[0] += m

    offline_loop(plant, ctrl).run(n, keep)
    return states, references, commands


def flight_cost(cfg: Config, tune: TuneSection, states: np.ndarray, refs: np.ndarray,
                commands: np.ndarray) -> float:
    """The tuning cost of one run (rows: ticks; columns: the plant's state, the law's
    :func:`cost_references`, the law's outputs): the sum over ``tune.axes`` of the error
    integral ``tune.cost`` of ``AXIS`` against ``AXIS_ref``, plus the weighted penalties
    (chattering of the commands, the largest overshoot %, the THD % of the last window)."""
    t = np.arange(cfg.run.ticks) / cfg.run.control_rate_hz
    plant: Any = cfg.plant.cls
    ref_names = cost_references(cfg.controller.cls)
    total = 0.0
    overshoot = 0.0
    for axis in tune.axes:
        m = metrics.tracking(t, refs[:, ref_names.index(f"{axis}_ref")], states[:, plant.state.index(axis)])
        total += float(m[tune.cost] or 0.0)
        overshoot = max(overshoot, float(m["overshoot_pct"] or 0.0))
    if tune.thd_weight:
        from hil_bridge.analysis import power
        thd_x = states[:, plant.state.index(tune.thd_signal)]
        windows = power.thd_series(thd_x, cfg.run.control_rate_hz, tune.thd_fundamental_hz)
        total += tune.thd_weight * (float(windows[-1][1]) if windows else 100.0)
    if tune.chattering_weight:
        chat = np.mean([metrics.effort(t, commands[:, i])["chattering"] for i in range(commands.shape[1])])
        total += tune.chattering_weight * float(chat)
    if tune.overshoot_weight:
        total += tune.overshoot_weight * overshoot
    return total if math.isfinite(total) else DIVERGED_COST
