"""Tuning: particle swarm optimisation (and scipy's differential evolution as a baseline) of any
config values, on offline runs.

The PSO is a general tool (:func:`pso` minimises any batch cost over a box). ``hil tune`` uses
it on the cost the config's ``[tune]`` section names: the sum over ``axes`` of ITAE, ISE or IAE
of the tracking error, plus penalties. A swarm is evaluated at once: in one compiled call when the
law can fly its configurations that way (the quadrotor cascades, on the benches the compiled
lane covers: :mod:`hil_bridge.board.plan`), else over a process pool. A run that diverges costs
:data:`hil_bridge.run.offline.DIVERGED_COST`.
"""

from __future__ import annotations

import copy
import math
import multiprocessing
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from hil_bridge import config
from hil_bridge.config import Config, TuneSection
from hil_bridge.core import registry
from hil_bridge.core.compiled import set_threads
from hil_bridge.run.cores import ControllerCore, PlantCore
from hil_bridge.run.offline import DIVERGED_COST, Diverged, flight_cost, fly


@dataclass(frozen=True)
class PsoResult:
    best_x: np.ndarray
    best_cost: float
    history: list[float]
    """The best cost after each iteration (index 0: the initial swarm)."""
    evaluations: int


def pso(cost: Callable[[np.ndarray], np.ndarray], lo: Sequence[float], hi: Sequence[float],
        particles: int, iterations: int, rng: np.random.Generator, *,
        inertia: tuple[float, float] = (0.9, 0.4), c1: float = 1.5, c2: float = 1.5,
        constriction: bool = False, velocity_limit: float = 0.2,
        on_iteration: Callable[[int, np.ndarray, float], None] | None = None) -> PsoResult:
    """Minimise ``cost`` (a batch of positions, shape (particles, n) -> costs) inside [lo, hi].

    ``v <- w v + c1 r1 (pbest - x) + c2 r2 (gbest - x)``, ``x <- x + v``, with w falling
    linearly from ``inertia[0]`` to ``inertia[1]`` (or the constriction form chi = 0.7298,
    c1 = c2 = 1.49618), speeds clamped to ``velocity_limit`` of each range, positions clipped to
    the box (a coordinate that hits a bound stops there).
    """
    lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
    span = hi_a - lo_a
    vmax = velocity_limit * span
    x = lo_a + rng.random((particles, lo_a.size)) * span
    v = (rng.random(x.shape) * 2 - 1) * vmax
    f = np.asarray(cost(x), float)
    pbest, pbest_f = x.copy(), f.copy()
    g = int(np.argmin(f))
    history = [float(f[g])]
    if on_iteration:
        on_iteration(0, pbest[g], float(pbest_f[g]))
    for it in range(1, iterations + 1):
        r1, r2 = rng.random(x.shape), rng.random(x.shape)
        if constriction:
            v = 0.7298 * (v + 1.49618 * r1 * (pbest - x) + 1.49618 * r2 * (pbest[g] - x))
        else:
            w = inertia[0] + (inertia[1] - inertia[0]) * (it - 1) / max(1, iterations - 1)
            v = w * v + c1 * r1 * (pbest - x) + c2 * r2 * (pbest[g] - x)
        v = np.clip(v, -vmax, vmax)
        x = x + v
        hit = (x < lo_a) | (x > hi_a)
        x = np.clip(x, lo_a, hi_a)
        v[hit] = 0.0
        f = np.asarray(cost(x), float)
        better = f < pbest_f
        pbest[better], pbest_f[better] = x[better], f[better]
        g = int(np.argmin(pbest_f))
        history.append(float(pbest_f[g]))
        if on_iteration:
            on_iteration(it, pbest[g], float(pbest_f[g]))
    return PsoResult(pbest[g].copy(), float(pbest_f[g]), history, particles * (iterations + 1))


# ---------------------------------------------------------------------------------------------
# The cost of one configuration: an offline run without records


def run_cost(cfg: Config, tune: TuneSection) -> float:
    """The tuning cost of ``cfg`` (:func:`hil_bridge.run.offline.flight_cost` of its offline
    run): sum over the axes of the error integral, plus penalties.

    An axis is a plant state whose reference ``AXIS_ref`` is one of the law's references or
    recorded extras (the filter's current loop: ``i_c`` against ``i_c_ref``).
    """
    try:
        states, refs, commands = fly(PlantCore(cfg), ControllerCore(cfg), cfg.run.ticks)
    except Diverged:
        return DIVERGED_COST
    return flight_cost(cfg, tune, states, refs, commands)


def with_values(resolved: dict[str, Any], keys: Sequence[str], values: Sequence[float], src: str) -> Config:
    """The configuration ``resolved`` with ``keys`` set to ``values``."""
    tree = copy.deepcopy(resolved)
    for key, value in zip(keys, values):
        node = tree
        *path, last = key.split(".")
        for part in path:
            node = node[part]
        node[last] = float(value)
    return config.from_dict(tree, src)


def _evaluate(job: tuple[dict[str, Any], list[str], list[float], str]) -> float:
    resolved, keys, values, src = job
    cfg = with_values(resolved, keys, values, src)
    return run_cost(cfg, cfg.tune)


class SwarmEvaluator:
    """Costs of a whole swarm at once: flown in one compiled call where the law offers it
    (a pairing's ``swarm``, on ``workers`` threads), else over a process pool of ``workers``
    (or in this process with 1 worker). ``batched = False`` forces the pool. ``scheduler`` (a
    :class:`hil_bridge.tools.scheduler.DaskRunner`) takes the pool's place, one task per particle's
    run, and the compiled swarm's too: whoever asks for a cluster wants the runs spread on it."""

    def __init__(self, cfg: Config, workers: int, batched: bool = True, scheduler: Any = None) -> None:
        self.resolved = dict(copy.deepcopy(dict(cfg.resolved)))
        if cfg.tune.duration_s > 0:  # tune on a shorter scenario than the run's
            self.resolved["run"]["duration_s"] = cfg.tune.duration_s
        self.keys = list(cfg.tune.variables)
        self.src = cfg.source
        self.workers = workers
        self.scheduler = scheduler
        fused = registry.pairing(cfg.plant.cls, cfg.controller.cls) if batched and scheduler is None else None
        self.batch = fused.swarm if fused is not None else None
        self.pool: Any = None
        self.evaluations = 0
        self.batched_evaluations = 0

    def __call__(self, xs: np.ndarray) -> np.ndarray:
        rows = [[float(v) for v in x] for x in np.atleast_2d(xs)]
        self.evaluations += len(rows)
        if self.batch is not None:
            cfgs = [with_values(self.resolved, self.keys, r, self.src) for r in rows]
            set_threads(self.workers)
            flight = self.batch(cfgs)
            if flight is not None:
                self.batched_evaluations += len(rows)
                return np.array([DIVERGED_COST if flight.diverged[i] else
                                 flight_cost(c, c.tune, flight.states[i], flight.references[i],
                                             flight.commands[i]) for i, c in enumerate(cfgs)])
        jobs = [(self.resolved, self.keys, r, self.src) for r in rows]
        if self.scheduler is not None:
            return np.asarray(self.scheduler.map(_evaluate, jobs))
        if self.workers > 1 and self.pool is None:
            self.pool = multiprocessing.get_context("fork").Pool(self.workers)
        costs = self.pool.map(_evaluate, jobs) if self.pool else [_evaluate(j) for j in jobs]
        return np.asarray(costs)

    def close(self) -> None:
        if self.scheduler is not None:
            self.scheduler.close()
        if self.pool:
            self.pool.terminate()
            self.pool.join()


def tuned_paths(config_path: Path, out: Path | None = None) -> tuple[Path, Path]:
    """Where the tuned config and its cost history go: ``out`` (default NAME-tuned.toml)."""
    target = out or Path(f"{config_path.with_suffix('')}-tuned.toml")
    return target, Path(f"{target.with_suffix('')}-history.csv")


def write_result(cfg: Config, config_path: Path, keys: Sequence[str], best: Sequence[float], cost: float,
                 history: list[float], method: str, out: Path | None = None) -> tuple[Path, Path]:
    out_cfg, out_hist = tuned_paths(config_path, out)
    tuned = with_values(dict(cfg.resolved), keys, best, cfg.source)
    body = dict(copy.deepcopy(dict(tuned.resolved)))
    body["run"]["name"] = out_cfg.stem
    header = (f"# Tuned by `hil tune {config_path}` ({method}, seed {cfg.tune.seed}): cost {cost:.6g}\n"
              f"# after {len(history) - 1} iterations; history in {out_hist.name}.\n")
    # Written whole or not at all: an interrupt mid-write must not leave half a config behind.
    _atomic_write(out_cfg, header + tomli_w.dumps(body))
    lines = ["iteration,best_cost", *(f"{i},{c!r}" for i, c in enumerate(history))]
    _atomic_write(out_hist, "\n".join(lines) + "\n")
    return out_cfg, out_hist


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def tune(cfg: Config, config_path: Path, method: str | None = None, quiet: bool = False,
         out: Path | None = None, scheduler: Any = None) -> tuple[Path, Path, float]:
    """Tune ``cfg``'s variables; writes the tuned config and the cost history after every
    iteration, so an interrupted run keeps its best result so far. ``scheduler``: a connected
    DaskRunner to run the swarm's runs on (closed here)."""
    t = cfg.tune
    method = method or t.method
    keys = list(t.variables)
    lo = [t.variables[k][0] for k in keys]
    hi = [t.variables[k][1] for k in keys]
    rng = np.random.default_rng(t.seed)
    evaluator = SwarmEvaluator(cfg, t.workers, scheduler=scheduler)
    history: list[float] = []
    paths: tuple[Path, Path] = tuned_paths(config_path, out)
    best_cost = math.inf

    from tqdm import tqdm
    bar = tqdm(total=t.iterations, unit="it", disable=quiet, file=sys.stderr, dynamic_ncols=True,
               desc=method)

    def progress(it: int, best: np.ndarray, cost: float) -> None:
        nonlocal paths, best_cost
        history.append(cost)
        best_cost = cost
        paths = write_result(cfg, config_path, keys, list(best), cost, history, method, out)
        how = ("compiled swarm" if evaluator.batched_evaluations == evaluator.evaluations
               else f"Dask, {scheduler.address}" if scheduler is not None
               else f"{t.workers} process{'es' if t.workers > 1 else ''}")
        bar.set_postfix_str(f"best {cost:.6g} ({how})", refresh=False)
        bar.update(it - bar.n)  # the iteration reached (0 is the initial swarm's best)

    try:
        if method == "pso":
            pso(evaluator, lo, hi, t.particles, t.iterations, rng, inertia=(t.inertia_start, t.inertia_end),
                c1=t.c1, c2=t.c2, constriction=t.constriction, velocity_limit=t.velocity_limit,
                on_iteration=progress)
        else:
            from scipy.optimize import differential_evolution
            it_count = [0]

            def callback(intermediate_result: Any) -> None:
                progress(it_count[0], intermediate_result.x, float(intermediate_result.fun))
                it_count[0] += 1

            differential_evolution(lambda x: float(evaluator(np.asarray([x]))[0]), list(zip(lo, hi)),
                                   maxiter=t.iterations, popsize=max(1, math.ceil(t.particles / len(keys))),
                                   seed=t.seed, polish=False, updating="deferred", callback=callback,
                                   workers=lambda f, xs: list(evaluator(np.asarray(list(xs)))), init="random")
    finally:
        evaluator.close()
        bar.close()
    return paths[0], paths[1], best_cost
