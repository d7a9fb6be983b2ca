"""Quadrotor flights in compiled code: one run (``hil sim``'s lane) or a whole swarm at once (the
tuner's batched evaluation, a sweep's points).

Each run is one configuration (any of its values may be a decision variable: gains, the vehicle
the law assumes, the plant's own parameters, the trajectory, the bench). :func:`fly_run` flies it
with the same compiled model, mixer, trajectory and cascade that the offline run and the two
nodes call tick by tick, in the same order, and with its board chains planned ahead
(:mod:`hil_bridge.board.plan`: every seeded draw taken in Python from the chains' own generators,
the conversions done by the kernel the chains call), so that its records equal the ordinary
loop's bit for bit (``tests/test_tune.py`` and ``tests/test_lane.py`` check this). :func:`fly_swarm`
flies many on the machine's cores (``prange``, one run per iteration). A run qualifies when
:func:`hil_bridge.board.plan.plan_chains` covers its chains (converters with noise, constant
delays, uniform or normal jitter, loss without jitter) and it has no ``[[faults]]``; any other
is flown by the ordinary loop.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from controller_node.quadrotor_kernels import cascade_step
from controller_node.quadrotor_pid import QuadrotorCascade
from controller_node.trajectories import PoseTrajectory, pose_reference
from hil_bridge.board.converters import convert_frame
from hil_bridge.board.plan import RX_IDEAL, RX_RAW, SAFE, ChainPlan, plan_chains
from hil_bridge.core.compiled import finite_sum, kernel, parallel_kernel, prange
from hil_bridge.core.protocols import Pairing, SwarmFlight, law_extras
from hil_bridge.core.records import controller_layout, plant_layout
from hil_bridge.run.offline import Diverged
from plant_node.quadrotor import QuadrotorPlant, advance_state, mix_speeds

DONE, LAW_DIVERGED, PLANT_DIVERGED = range(3)
"""How :func:`fly_run` ended."""
P_STATE, P_INPUTS, P_EXTRAS, C_INPUTS, C_REFS, C_OUTPUTS = range(6)
"""Where each group starts in a record row (``cols``, from the record layouts)."""
MEASURE_OUT, MEASURE_IN, COMMAND_OUT, COMMAND_IN = range(4)
"""The rows of ``counts``: each bank's saturations by signal."""


@kernel
def fly_run(plant_c: np.ndarray, mixer_c: np.ndarray, h: float, substeps: int, method: int,
            x0: np.ndarray, kind: int, gains: np.ndarray, model: np.ndarray, nominal: np.ndarray,
            traj_kind: int, traj_q: np.ndarray, rate_hz: int, dt: float, ticks: int,
            sensors: np.ndarray, mo_on: bool, mo: np.ndarray, mi_on: bool, mi: np.ndarray,
            up_src: np.ndarray, up_noise: np.ndarray, held0: np.ndarray, safe_up: np.ndarray,
            co_on: bool, co: np.ndarray, down_mode: int, down_first: np.ndarray, down_offset: np.ndarray,
            down_src: np.ndarray, down_noise: np.ndarray, down_missing: np.ndarray, ci: np.ndarray,
            safe_down: np.ndarray, u0: np.ndarray, cols: np.ndarray, prows: np.ndarray,
            crows: np.ndarray, counts: np.ndarray) -> tuple[int, int]:
    """One offline run (:mod:`hil_bridge.run.offline`) over its planned chains
    (:class:`hil_bridge.board.plan.ChainPlan`), its record rows into ``prows`` and ``crows``
    (column groups at ``cols``). Returns (ticks completed, :data:`DONE` or how it diverged): a
    diverging law leaves no rows for its tick, a diverging plant both."""
    n_meas, n_cmd = sensors.shape[0], safe_down.shape[0]
    n_refs = cols[C_OUTPUTS] - cols[C_REFS]
    x = x0.copy()
    integrals = np.zeros(gains.shape[0])  # one per loop (a PID's; the others keep none)
    wires_up = np.empty((ticks, n_meas))
    wires_down = np.empty((ticks, n_cmd))
    truth, y, held = np.empty(n_meas), np.empty(n_meas), held0.copy()
    no_noise = np.zeros(max(n_meas, n_cmd))
    seg_off = np.zeros(substeps + 1, dtype=np.int64)
    seg_u = np.empty((substeps + 1, n_cmd))
    u_now = u0.copy()
    for k in range(ticks):
        t = k / rate_hz
        # the plant board: sensors, DACs
        for i in range(n_meas):
            truth[i] = sensors[i, 1] * x[i] + sensors[i, 2] if mo_on and sensors[i, 0] != 0.0 else x[i]
        if mo_on:
            convert_frame(truth, mo, no_noise, counts[MEASURE_OUT], wires_up[k])
        else:
            wires_up[k] = truth
        # the controller board: the frame it holds, through its ADCs; the law
        if mi_on:
            src = up_src[k]
            if src >= 0:
                held[:] = wires_up[src]
            elif src == SAFE:
                held[:] = safe_up
            convert_frame(held, mi, up_noise[k] if up_noise.shape[0] else no_noise, counts[MEASURE_IN], y)
        else:
            y[:] = wires_up[k]
        ref = pose_reference(traj_kind, traj_q, t)
        u = cascade_step(kind, gains, model, nominal, integrals, y, ref, dt)
        crow = crows[k]
        crow[0], crow[1], crow[2] = k, t, 0.0
        crow[cols[C_INPUTS]:cols[C_INPUTS] + n_meas] = y
        crow[cols[C_REFS]:cols[C_REFS] + n_refs] = ref
        crow[cols[C_OUTPUTS]:cols[C_OUTPUTS] + n_cmd] = u
        if not finite_sum(u):
            return k, LAW_DIVERGED
        if co_on:
            convert_frame(u, co, no_noise, counts[COMMAND_OUT], wires_down[k])
        else:
            wires_down[k] = u
        # the plant board: what the actuators get over the tick
        n = 1
        seg_off[0] = 0
        if down_mode == RX_IDEAL:
            u_now[:] = wires_down[k]
            seg_u[0] = u_now
        elif down_first[k] == down_first[k + 1]:  # no frame: hold, or the safe values
            if down_missing[k] == SAFE:
                u_now[:] = safe_down
            seg_u[0] = u_now
        else:
            n = 0
            if down_offset[down_first[k]] > 0:
                seg_u[0] = u_now
                n = 1
            for a in range(down_first[k], down_first[k + 1]):
                off = down_offset[a]
                if n == 0 or seg_off[n - 1] != off:
                    seg_off[n] = off
                    n += 1
                if down_mode == RX_RAW:
                    seg_u[n - 1] = wires_down[down_src[a]]
                else:
                    noise = down_noise[a] if down_noise.shape[0] else no_noise
                    convert_frame(wires_down[down_src[a]], ci, noise, counts[COMMAND_IN], seg_u[n - 1])
            u_now[:] = seg_u[n - 1]
        prow = prows[k]
        prow[0], prow[1], prow[2], prow[3], prow[4] = k, t, 0.0, -1.0, 0.0
        prow[cols[P_STATE]:cols[P_STATE] + x.shape[0]] = x
        prow[cols[P_INPUTS]:cols[P_INPUTS] + n_cmd] = seg_u[0]
        prow[cols[P_EXTRAS]:cols[P_EXTRAS] + n_cmd] = mix_speeds(seg_u[0], mixer_c)
        for s in range(n):
            end = seg_off[s + 1] if s + 1 < n else substeps
            x = advance_state(x, mix_speeds(seg_u[s], mixer_c), plant_c, h, end - seg_off[s], method)
        if not finite_sum(x):
            return k, PLANT_DIVERGED
    return ticks, DONE


@parallel_kernel
def fly_swarm(plant_c: np.ndarray, mixer_c: np.ndarray, h: np.ndarray, substeps: int, method: np.ndarray,
              x0: np.ndarray, kind: int, gains: np.ndarray, model: np.ndarray, nominal: np.ndarray,
              traj_kind: np.ndarray, traj_q: np.ndarray, rate_hz: int, dt: float, ticks: int,
              sensors: np.ndarray, mo_on: np.ndarray, mo: np.ndarray, mi_on: np.ndarray, mi: np.ndarray,
              up_src: np.ndarray, up_noise: np.ndarray, held0: np.ndarray, safe_up: np.ndarray,
              co_on: np.ndarray, co: np.ndarray, down_mode: np.ndarray, down_first: np.ndarray,
              down_offset: np.ndarray, down_src: np.ndarray, down_noise: np.ndarray,
              down_missing: np.ndarray, ci: np.ndarray, safe_down: np.ndarray, u0: np.ndarray,
              cols: np.ndarray, prows: np.ndarray, crows: np.ndarray, counts: np.ndarray,
              done: np.ndarray, why: np.ndarray) -> None:
    """:func:`fly_run` for every run ``p`` (the first axis of each array), on the machine's
    cores; each run's ticks completed into ``done[p]``, how it ended into ``why[p]``."""
    for p in prange(x0.shape[0]):
        done[p], why[p] = fly_run(
            plant_c[p], mixer_c[p], h[p], substeps, method[p], x0[p], kind, gains[p], model[p], nominal[p],
            traj_kind[p], traj_q[p], rate_hz, dt, ticks, sensors[p], mo_on[p], mo[p], mi_on[p], mi[p],
            up_src[p], up_noise[p], held0[p], safe_up[p], co_on[p], co[p], down_mode[p], down_first[p],
            down_offset[p], down_src[p], down_noise[p], down_missing[p], ci[p], safe_down[p], u0[p], cols,
            prows[p], crows[p], counts[p])


class Flights:
    """Runs planned and flown at once: each run's record rows, how it ended, and its cores'
    statistics settled as the ordinary loop leaves them."""

    def __init__(self, cores: Sequence[tuple[Any, Any]], plans: Sequence[ChainPlan]) -> None:
        self.cores, self.plans = list(cores), list(plans)
        plant, ctrl = self.cores[0]
        self.cfg = plant.cfg
        p_layout, c_layout = plant_layout(plant.model), controller_layout(ctrl.law)
        self.p_layout, self.c_layout = p_layout, c_layout
        self.cols = np.array([p_layout.span("state").start, p_layout.span("inputs").start,
                              p_layout.span("extras").start, c_layout.span("inputs").start,
                              c_layout.span("references").start, c_layout.span("outputs").start])
        runs, ticks = len(cores), self.cfg.run.ticks
        self.prows = np.empty((runs, ticks, len(plant.columns)))  # rows past a run's end: unset
        self.crows = np.empty((runs, ticks, len(ctrl.columns)))
        width = max(len(plant.model.outputs), len(plant.model.inputs))
        self.counts = np.zeros((runs, 4, width), dtype=np.int64)
        self.done = np.zeros(runs, dtype=np.int64)
        self.why = np.zeros(runs, dtype=np.int64)

    def _args(self, p: int) -> tuple[Any, ...]:
        """The arguments of :func:`fly_run` for run ``p`` (without the outputs)."""
        plant, ctrl = self.cores[p]
        m, law, c, pl = plant.model, ctrl.law, plant.cfg, self.plans[p]
        n_meas, n_cmd = len(m.outputs), len(m.inputs)
        empty_bank = np.zeros((max(n_meas, n_cmd), 11))
        return (m.coefficients, m.mixer, m.h, c.substeps, m.method, np.array(m.initial_state()), law.law_kind,
                law.gains, law.model, law.nominal, law.trajectory.code, law.trajectory.q,
                c.run.control_rate_hz, c.dt_s, c.run.ticks, pl.sensors, pl.measure_out is not None,
                empty_bank[:n_meas] if pl.measure_out is None else pl.measure_out, pl.measure_in is not None,
                empty_bank[:n_meas] if pl.measure_in is None else pl.measure_in, pl.up_src, pl.up_noise,
                pl.held0, pl.safe_up, pl.command_out is not None,
                empty_bank[:n_cmd] if pl.command_out is None else pl.command_out, pl.down_mode,
                pl.down_first, pl.down_offset, pl.down_src, pl.down_noise, pl.down_missing,
                empty_bank[:n_cmd] if pl.command_in is None else pl.command_in, pl.safe_down,
                np.array(plant.command_in.u, dtype=float))

    def fly(self, parallel: bool) -> None:
        """Fly every run: on the machine's cores (``parallel``), or one after another here."""
        one: Callable[..., tuple[int, int]] = fly_run  # called with its arguments unpacked
        many: Callable[..., None] = fly_swarm
        if not parallel:
            for p in range(len(self.cores)):
                self.done[p], self.why[p] = one(*self._args(p), self.cols, self.prows[p], self.crows[p],
                                                self.counts[p])
        else:
            per_run = [self._args(p) for p in range(len(self.cores))]
            shared = {3, 6, 12, 13, 14}  # substeps, law kind, rate, dt, ticks: one for all runs
            args = [per_run[0][i] if i in shared else _stacked([a[i] for a in per_run])
                    for i in range(len(per_run[0]))]
            many(*args, self.cols, self.prows, self.crows, self.counts, self.done, self.why)
        for p, (plant, ctrl) in enumerate(self.cores):
            k, why = int(self.done[p]), int(self.why[p])
            up = k + (why != DONE)  # the controller board took the diverging tick's frame too
            down = k + (why == PLANT_DIVERGED)
            n_meas, n_cmd = len(plant.model.outputs), len(plant.model.inputs)
            c = self.counts[p]
            self.plans[p].settle(plant, ctrl, up, down, {
                "measure_out": c[MEASURE_OUT, :n_meas], "measure_in": c[MEASURE_IN, :n_meas],
                "command_out": c[COMMAND_OUT, :n_cmd], "command_in": c[COMMAND_IN, :n_cmd]})

    def rows(self, p: int) -> tuple[np.ndarray, np.ndarray]:
        """Run ``p``'s record rows (plant, controller), as the ordinary loop writes them."""
        k, why = int(self.done[p]), int(self.why[p])
        n = k + (why == PLANT_DIVERGED)  # a diverging plant's tick is recorded, a law's is not
        return self.prows[p, :n], self.crows[p, :n]

    def loop(self, p: int) -> Flown:
        """Run ``p`` as an offline loop (:class:`hil_bridge.run.offline.Loop`)."""
        return Flown(self, p)


class Flown:
    """One run of :class:`Flights`, already flown: :meth:`run` hands all its rows over at once
    (views of the flights' arrays, not copies), and raises as the ordinary loop does where the run
    diverged."""

    def __init__(self, flights: Flights, p: int) -> None:
        self.flights, self.p = flights, p
        self.ticks = 0

    def run(self, n: int, write: Callable[[np.ndarray, np.ndarray], None]) -> None:
        f, p = self.flights, self.p
        if n != f.cfg.run.ticks:
            raise ValueError(f"a compiled run flies all its {f.cfg.run.ticks} ticks, not {n}")
        prows, crows = f.rows(p)
        if len(prows) or len(crows):
            write(prows, crows)
        k, why = int(f.done[p]), int(f.why[p])
        self.ticks = k
        t = k / f.cfg.run.control_rate_hz
        if why == PLANT_DIVERGED:
            raise Diverged.plant(k, t)
        if why == LAW_DIVERGED:
            raise Diverged.command(k, t)


def _qualifies(plant: Any, ctrl: Any) -> ChainPlan | None:
    """The chains' plan when this pairing can fly the run, else None."""
    law = ctrl.law
    if type(plant.model) is not QuadrotorPlant or not isinstance(law, QuadrotorCascade):
        return None
    if law_extras(law):
        return None  # a law that records extras: the kernel does not compute them
    if plant.faults or ctrl.faults:
        return None  # ``[[faults]]``: scheduled in Python, tick by tick
    cls, trajectory = type(law), type(law.trajectory)
    if (cls.step is not QuadrotorCascade.step or cls.reference is not QuadrotorCascade.reference
            or any(law.initial_state()) or trajectory.reference is not PoseTrajectory.reference):
        return None  # a subclass with a step, a reference or a start of its own: flown as written
    return plan_chains(plant, ctrl)


def _plans(cores: Sequence[tuple[Any, Any]]) -> list[ChainPlan] | None:
    """The chains' plans of these fresh cores (:class:`hil_bridge.run.cores.PlantCore`,
    ``ControllerCore``), or None if any of them needs the ordinary loop: another plant, another
    law than the first's, a different tick layout, or chains the plan does not cover."""
    first_plant, first_ctrl = cores[0]
    layout = (first_plant.cfg.run.ticks, first_plant.cfg.run.control_rate_hz, first_plant.cfg.substeps)
    plans = []
    for plant, ctrl in cores:
        c = plant.cfg
        same = (c.run.ticks, c.run.control_rate_hz, c.substeps) == layout
        if type(ctrl.law) is not type(first_ctrl.law) or not same:
            return None
        plan = _qualifies(plant, ctrl)
        if plan is None:
            return None
        plans.append(plan)
    return plans


def fly_cores(cores: Sequence[tuple[Any, Any]], parallel: bool = True) -> Flights | None:
    """Fly the runs of these fresh cores at once, or None if any of them needs the ordinary
    loop (:func:`_plans`)."""
    plans = _plans(cores)
    if plans is None:
        return None
    flights = Flights(cores, plans)
    flights.fly(parallel)
    return flights


def simulate_swarm(cfgs: Sequence[Any]) -> SwarmFlight | None:
    """The offline runs of ``cfgs`` (Config objects) at once, or None if any of them needs the
    ordinary loop (:func:`fly_cores`)."""
    from hil_bridge.run.cores import ControllerCore, PlantCore
    first = cfgs[0]
    if first.plant.cls is not QuadrotorPlant or law_extras(first.controller.cls):
        return None
    flights = fly_cores([(PlantCore(c), ControllerCore(c)) for c in cfgs])
    if flights is None:
        return None
    p, c = flights.p_layout, flights.c_layout
    states = flights.prows[:, :, p.span("state")]
    refs = flights.crows[:, :, c.span("references")]
    commands = flights.crows[:, :, c.span("outputs")]
    for r in range(len(cfgs)):  # a run's record ends where it diverged
        plant_rows, ctrl_rows = flights.rows(r)
        states[r, len(plant_rows):] = np.nan
        refs[r, len(ctrl_rows):] = np.nan
        commands[r, len(ctrl_rows):] = np.nan
    return SwarmFlight(states, refs, commands, flights.why != DONE)


class Lane:
    """The compiled loop of one offline run (``hil sim``, and each of a sweep's points):
    :func:`fly_run` called once, from the thread that runs the loop, when it runs (the kernel
    lets go of the GIL: other threads' Python goes on meanwhile)."""

    def __init__(self, plant: Any, ctrl: Any, plan: ChainPlan) -> None:
        self.plant, self.ctrl, self.plan = plant, ctrl, plan
        self.ticks = 0

    def run(self, n: int, write: Callable[[np.ndarray, np.ndarray], None]) -> None:
        flights = Flights([(self.plant, self.ctrl)], [self.plan])
        flights.fly(parallel=False)
        flown = flights.loop(0)
        try:
            flown.run(n, write)
        finally:
            self.ticks = flown.ticks


def lane(plant: Any, ctrl: Any) -> Lane | None:
    """The compiled loop for this offline run, or None if its chains are not ones it knows."""
    plan = _qualifies(plant, ctrl)
    return None if plan is None else Lane(plant, ctrl, plan)


def lanes(cores: Sequence[tuple[Any, Any]]) -> list[Lane] | None:
    """Each run's compiled loop (:class:`Lane`), or None if any of them needs the ordinary loop
    (:func:`_plans`, all checked before any flies). Their caller runs them on threads, each
    flight with its record writing and summary (``hil_bridge.run.cores.simulate_many``): the
    flights, outside the GIL, overlap the others' Python (one ``prange`` call over all of them
    left the cores idle while the Python before and after it ran)."""
    plans = _plans(cores)
    return None if plans is None else [Lane(plant, ctrl, plan) for (plant, ctrl), plan in zip(cores, plans)]


PAIRING = Pairing(swarm=simulate_swarm, lane=lane, lanes=lanes)
"""Registered in ``hil.pairings`` for the quadrotor and every cascade (PID, SC, SMC)."""


def _stacked(values: list[Any]) -> np.ndarray:
    """One argument of every run as one array along a new first axis: scalars, or arrays of one
    kind, zero-padded where their lengths differ (a trajectory's parameters, a link's arrivals)."""
    if not isinstance(values[0], np.ndarray):
        return np.array(values)
    if all(v.shape == values[0].shape for v in values):
        return np.stack(values)
    return _padded(values)


def _padded(rows: list[np.ndarray]) -> np.ndarray:
    """Arrays of one kind but different lengths along their first axis as one array, zero-padded."""
    shape = (len(rows), max(r.shape[0] for r in rows), *rows[0].shape[1:])
    out = np.zeros(shape, dtype=rows[0].dtype)
    for i, r in enumerate(rows):
        out[i, :r.shape[0]] = r
    return out
