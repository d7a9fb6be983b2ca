"""``hil sweep``: every combination of some config values, for several configs and seeds, as one
tidy table (``sweep.csv``), its specification (``sweep.json``) and plots.

A task is one whole run, ``(config, overrides, seed) -> its row`` (:class:`Task`,
:func:`run_task`), so that any executor can run it: here a process pool of offline runs, or one
run at a time over two processes (``--hil``, ``--mode realtime``). Rows are appended to
``rows.jsonl`` as runs finish, so an interrupted sweep keeps them and ``--resume DIR`` runs only
the missing ones.
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import itertools
import json
import math
import multiprocessing
import shutil
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil_bridge import config
from hil_bridge.analysis.summary import summarize
from hil_bridge.core.errors import ConfigError
from hil_bridge.core.exits import Exit
from hil_bridge.run.cores import ControllerCore, Outcome, PlantCore, check_cores, simulate

SPEC_FILE = "sweep.json"
ROWS_FILE = "sweep.csv"
JOURNAL_FILE = "rows.jsonl"
SPEC_VERSION = 1
NOT_METRICS = frozenset({"name", "mode", "wall_s", "realtime_factor", "exit"})
"""Summary entries that are not metrics of the loop: labels, the wall clock (it differs from run
to run, and rows must not), and the exit (its own columns)."""
DEFAULT_PLOTS = ("max_abs_error", "itae", "chattering", "thd_pct")
"""Metric families drawn by default: the last part of a dotted name (``metrics.z.itae``)."""
HOW = ("offline", "lockstep", "realtime")


# ---------------------------------------------------------------------------------------------
# The specification


@dataclass(frozen=True)
class Axis:
    """One swept key and its values (in the order they are run)."""

    key: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class SweepSpec:
    """What a sweep runs: written as ``sweep.json`` beside its rows, read back by ``--resume``."""

    configs: tuple[str, ...]
    axes: tuple[Axis, ...]
    seeds: int = 1
    overrides: tuple[str, ...] = ()
    """``--set`` KEY=VALUE applied to every config before the bench and the grid."""
    bench: str | None = None
    how: str = "offline"
    plots: tuple[str, ...] = DEFAULT_PLOTS
    hashes: tuple[str, ...] = ()
    """Each config's hash (with ``overrides`` and the bench) when the sweep began: a resumed sweep
    refuses a config that has changed since."""

    def to_json(self) -> dict[str, Any]:
        return {"version": SPEC_VERSION, **asdict(self)}

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> SweepSpec:
        return cls(configs=tuple(body["configs"]),
                   axes=tuple(Axis(a["key"], tuple(a["values"])) for a in body["axes"]),
                   seeds=int(body["seeds"]), overrides=tuple(body["overrides"]), bench=body["bench"],
                   how=body["how"], plots=tuple(body["plots"]), hashes=tuple(body["hashes"]))


def parse_grid(text: str, log: bool = False) -> Axis:
    """``KEY=V1,V2,...`` (each value read as TOML) or ``KEY=START:STOP:N`` (N values, linear, or
    logarithmic with ``log``) -> an :class:`Axis`. ConfigError naming ``--grid`` if malformed."""
    key, sep, rest = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError("--grid", text, "expected KEY=V1,V2,... or KEY=START:STOP:N")
    parts = rest.split(":")
    if "," not in rest and len(parts) == 3:
        try:
            start, stop, n = float(parts[0]), float(parts[1]), int(parts[2])
        except ValueError:
            raise ConfigError("--grid", key, f"expected START:STOP:N with numbers and a whole N, "
                              f"got {rest!r}") from None
        if n < 1:
            raise ConfigError("--grid", key, f"expected at least one value (N >= 1), got N = {n}: "
                              "an empty grid")
        if log and not (start > 0 and stop > 0):
            raise ConfigError("--grid", key, f"expected START and STOP above 0 for --log, got {rest!r}")
        values = np.geomspace(start, stop, n) if log else np.linspace(start, stop, n)
        return Axis(key, tuple(float(v) for v in values))
    values_text = [v.strip() for v in rest.split(",")]
    if not any(values_text):
        raise ConfigError("--grid", key, "expected at least one value: an empty grid")
    if not all(values_text):
        raise ConfigError("--grid", key, f"expected values separated by single commas, got {rest!r}")
    return Axis(key, tuple(config.parse_override(f"v={v}")[1] for v in values_text))


# ---------------------------------------------------------------------------------------------
# One task: one whole run


@dataclass(frozen=True)
class Task:
    """One whole run of a sweep or a margin search: ``config`` with ``overrides`` (the sweep's
    ``--set``), the bench file's board and link, then ``point`` (the swept values and the seed)."""

    index: int
    config: str
    overrides: tuple[str, ...]
    bench: str | None
    point: tuple[tuple[str, Any], ...]
    """(key, value) pairs applied last, ``run.seed`` among them."""
    seed: int
    how: str
    run_dir: str
    keep_records: bool = False


def point_config(path: str, overrides: Sequence[str], bench: str | None,
                 point: Sequence[tuple[str, Any]]) -> config.Config:
    """The configuration of one point: ``path`` with ``overrides``, ``bench``'s sections, then
    ``point``'s values (after the bench, so a swept link value is not replaced by the bench's)."""
    return at_point(base_config(path, overrides, bench), point)


def base_config(path: str, overrides: Sequence[str], bench: str | None) -> config.Config:
    """``path`` with ``overrides`` and ``bench``'s sections: what every point of it starts from."""
    from hil_bridge.tools.table import with_bench
    cfg = config.load(path, overrides)
    return with_bench(cfg, Path(bench)) if bench else cfg


def at_point(cfg: config.Config, point: Sequence[tuple[str, Any]]) -> config.Config:
    """``cfg`` (:func:`base_config`, not changed) with ``point``'s values."""
    if not point:
        return cfg
    tree = copy.deepcopy(dict(cfg.resolved))
    for key, value in point:
        config.set_key(tree, key, value, cfg.source)
    return config.from_dict(tree, cfg.source)


def _scalars(tree: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _scalars(v, f"{prefix}{k}.")
    elif tree is None or isinstance(tree, (bool, int, float, str)):
        yield prefix[:-1], tree


def flatten(summary: dict[str, Any]) -> dict[str, Any]:
    """Every scalar of a summary (lists left out), with dotted names: ``metrics.z.itae``."""
    return dict(_scalars({k: v for k, v in summary.items() if k not in NOT_METRICS}))


def _fresh(task: Task) -> Path:
    """The task's folder, emptied."""
    run_dir = Path(task.run_dir)
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    return run_dir


def run_task(task: Task) -> dict[str, Any]:
    """Run ``task`` in its own folder (emptied first) and return its row. The records are removed
    afterwards unless ``keep_records``; the config, outcome and summary stay."""
    from hil_bridge.run.launcher import launch, write_config
    run_dir = _fresh(task)
    cfg = point_config(task.config, task.overrides, task.bench, task.point)
    if task.how == "offline":
        write_config(cfg, run_dir)
        simulate(cfg, run_dir)
        s = summarize(run_dir, "offline", cfg.run.control_rate_hz, cfg.run.name, cfg.hash)
    else:
        if task.how == "realtime":
            cfg = point_config(task.config, task.overrides, task.bench,
                               [*task.point, ("run.mode", "realtime")])
        code = launch(cfg, run_dir, verbose=False)
        if code == int(Exit.INTERRUPTED):
            raise KeyboardInterrupt
        s = json.loads((run_dir / "summary.json").read_text())
    return task_row(task, run_dir, s)


def task_row(task: Task, run_dir: Path, s: dict[str, Any]) -> dict[str, Any]:
    """The row of a run of ``task`` whose summary is ``s``; its records removed unless kept."""
    if not task.keep_records:
        for f in run_dir.glob("*.f64"):
            f.unlink()
    row: dict[str, Any] = {"run": task.index, "config": task.config,
                           "setting": "bench" if task.bench else "ideal"}
    row.update({k: v for k, v in task.point if k != "run.seed"})
    row.update({"seed": task.seed, "exit_code": s["exit"]["code"], "exit_reason": s["exit"]["reason"]})
    row.update(flatten(s))
    return row


def run_or_report(task: Task) -> dict[str, Any]:
    """:func:`run_task`, with an unexpected fault of the bench (not of the run: those are in its
    summary) turned into a row of its own, exit 1, so that one broken point does not end a sweep."""
    try:
        return run_task(task)
    except Exception as exc:
        return failed_row(task, exc)


def failed_row(task: Task, exc: Exception) -> dict[str, Any]:
    last = traceback.format_exception_only(type(exc), exc)[-1].strip()
    return {"run": task.index, "config": task.config, "setting": "bench" if task.bench else "ideal",
            **{k: v for k, v in task.point if k != "run.seed"}, "seed": task.seed,
            "exit_code": int(Exit.FAILED), "exit_reason": f"internal error: {last}"}


BATCH_RUNS = 32
"""Offline runs of one config given to one :func:`run_batch` at most."""


def run_batch(tasks: Sequence[Task]) -> list[dict[str, Any]] | None:
    """The rows of these offline tasks (points of one config, overrides and bench) flown at once
    by a pairing's compiled loops (:func:`hil_bridge.run.cores.simulate_many`): the same records,
    so the same rows, as :func:`run_task` one by one; None where the pairing cannot fly them
    all, or a point does not load (:func:`run_task` then runs each again, in a fresh folder).
    Each point's config is made as the points before it fly. Records that are not kept are
    summarised from memory, never written (the folders end the same: :func:`task_row` would
    remove them)."""
    from hil_bridge.run.cores import simulate_many
    from hil_bridge.run.launcher import write_config
    cfgs: list[config.Config] = []
    dirs: list[Path] = []

    def points() -> Iterator[tuple[config.Config, Path]]:
        try:
            base = base_config(tasks[0].config, tasks[0].overrides, tasks[0].bench)  # the same for all
        except Exception as exc:
            raise _Unloadable from exc
        for t in tasks:
            try:
                cfg = at_point(base, t.point)
            except Exception as exc:
                raise _Unloadable from exc
            run_dir = _fresh(t)
            write_config(cfg, run_dir)
            cfgs.append(cfg)
            dirs.append(run_dir)
            yield cfg, run_dir

    def row(i: int, o: Outcome) -> dict[str, Any]:
        t, c, d = tasks[i], cfgs[i], dirs[i]
        try:
            return task_row(t, d, summarize(d, "offline", c.run.control_rate_hz, c.run.name, c.hash,
                                            records=o.records or None, plant_cls=c.plant.cls))
        except Exception as exc:
            return failed_row(t, exc)

    try:
        return simulate_many(points(), write_records=any(t.keep_records for t in tasks), then=row)
    except _Unloadable:
        return None  # a point that does not load: reported by run_task, one by one


class _Unloadable(Exception):
    """A point of :func:`run_batch` whose config does not load."""


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what an interrupt means


class Runner:
    """Runs tasks: offline ones over a process pool of ``workers`` (made once, on first need, and
    kept for every later batch: a worker loads the compiled loops once), runs over two processes
    one at a time in this process."""

    def __init__(self, workers: int, batch: bool = True) -> None:
        self.workers = workers
        self.batch = batch
        """Fly the points of one config together where a pairing can (False: one run per task, as
        a scheduler runs them; the bench compares the two)."""
        self.pool: Any = None

    def __enter__(self) -> Runner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close(terminate=exc[0] is not None)

    def run(self, tasks: Sequence[Task], on_row: Callable[[dict[str, Any]], None]) -> None:
        """Call ``on_row`` with each row as its run finishes. KeyboardInterrupt propagates (the
        rows already given to ``on_row`` are all that finished). With more than one worker,
        offline points of one config are flown by a pairing's compiled loops on threads here
        where it can (:func:`run_batch`); the others run over the pool."""
        if self.batch and self.workers > 1 and len(tasks) > 1 and tasks[0].how == "offline":
            tasks = self._batched(tasks, on_row)
        if self.workers <= 1 or not tasks or tasks[0].how != "offline" or (len(tasks) == 1 and not self.pool):
            for t in tasks:
                on_row(run_or_report(t))
            return
        if self.pool is None:
            self.pool = multiprocessing.get_context("fork").Pool(self.workers, initializer=_ignore_sigint)
        for row in self.pool.imap_unordered(run_or_report, tasks):
            on_row(row)

    def _batched(self, tasks: Sequence[Task], on_row: Callable[[dict[str, Any]], None]) -> list[Task]:
        """Run what :func:`run_batch` can fly; returns the tasks left for the pool."""
        from hil_bridge.core.compiled import set_threads
        groups: dict[tuple[Any, ...], list[Task]] = {}
        for t in tasks:
            groups.setdefault((t.config, t.overrides, t.bench), []).append(t)
        left: list[Task] = []
        for group in groups.values():
            for i in range(0, len(group), BATCH_RUNS):
                chunk = group[i:i + BATCH_RUNS]
                if len(chunk) < 2:
                    left.extend(chunk)
                    continue
                set_threads(self.workers)
                rows = run_batch(chunk)
                if rows is None:
                    left.extend(group[i:])
                    break
                for row in rows:
                    on_row(row)
        return left

    def close(self, terminate: bool = False) -> None:
        if self.pool is not None:
            if terminate:
                self.pool.terminate()
            else:
                self.pool.close()
            self.pool.join()
            self.pool = None


# ---------------------------------------------------------------------------------------------
# Checks before anything runs


def summary_names(cfg: config.Config, how: str = "offline") -> tuple[set[str], bool]:
    """The dotted metric names a run of ``cfg`` will have in its summary, known without running
    it (tracking of each referenced axis, effort of each command, chain statistics), and whether
    a plugin adds sections of its own that only a run tells (a plant's ``summarize`` hook)."""
    from hil_bridge.analysis import metrics
    plant, ctrl = PlantCore(cfg), ControllerCore(cfg)
    tracking = metrics.Tracking(0).result()
    effort = metrics.Effort().result()
    names = {f"metrics.{r[:-4]}.{m}" for r in ctrl.law.references.names
             if r.endswith("_ref") and r[:-4] in plant.model.state.names for m in tracking}
    names |= {f"commands.{u}.{m}" for u in ctrl.law.outputs.names for m in effort}
    names |= set(dict(_scalars({"chains": {**plant.chain_stats(), **ctrl.chain_stats()}})))
    names |= {"ticks", "sim_s", "config_hash"}
    return names, how != "offline" or hasattr(plant.model, "summarize")


def check_metric(name: str, cfg: config.Config, how: str, what: str) -> None:
    """ConfigError naming ``what`` unless a run of ``cfg`` can report metric ``name``."""
    names, open_ended = summary_names(cfg, how)
    bridge = ("metrics", "commands", "chains", "ticks", "sim_s", "config_hash")
    if name in names or (open_ended and name.split(".")[0] not in bridge):
        return
    family = name.rsplit(".", 1)[-1]
    near = sorted(n for n in names if n.rsplit(".", 1)[-1] == family) or sorted(
        n for n in names if n.startswith("metrics."))[:8]
    raise ConfigError(cfg.source, what, f"expected a metric of this config's summary, e.g. "
                      f"{', '.join(near[:8])}; it has no {name!r}")


def integral(values: Iterable[Any], current: Any) -> tuple[Any, ...]:
    """Grid values of an integer key as integers when they are whole (a range gives floats), and
    of a float key as floats (``0`` in a list is an integer to TOML)."""
    if isinstance(current, bool):
        return tuple(values)
    if isinstance(current, int):
        return tuple(int(v) if isinstance(v, float) and v.is_integer() else v for v in values)
    if isinstance(current, float):
        return tuple(float(v) if isinstance(v, int) and not isinstance(v, bool) else v for v in values)
    return tuple(values)


def resolve_axes(spec: SweepSpec) -> SweepSpec:
    """``spec`` with every key checked against the first config and integer keys' values made
    integers. ConfigError (naming the file and the key) for a key that names no value."""
    cfg = point_config(spec.configs[0], spec.overrides, spec.bench, ())
    axes = []
    for axis in spec.axes:
        try:
            current = config.lookup(cfg.resolved, axis.key)
        except KeyError:
            current = None  # a key absent from the resolved tree: the config load names it
        if isinstance(current, dict):
            raise ConfigError(cfg.source, axis.key, "expected the dotted key of a value; this is a table")
        axes.append(Axis(axis.key, integral(axis.values, current)))
    hashes = tuple(point_config(p, spec.overrides, spec.bench, ()).hash for p in spec.configs)
    return dataclasses.replace(spec, axes=tuple(axes), hashes=hashes)


def check_spec(spec: SweepSpec) -> None:
    """Every point of every config loaded and checked, and each plotted metric known: a
    ConfigError for the first problem, before anything runs."""
    if not spec.configs:
        raise ConfigError("command line", "CONFIG", "expected at least one config file")
    if not spec.axes:
        raise ConfigError("command line", "--grid", "expected at least one --grid KEY=V1,V2,...")
    keys = [a.key for a in spec.axes]
    for key in keys:
        if keys.count(key) > 1:
            raise ConfigError("--grid", key, "expected each key in one --grid only")
        if key == "run.seed":
            raise ConfigError("--grid", key, "expected another key: seeds are swept with --seeds N")
    if spec.seeds < 1:
        raise ConfigError("command line", "--seeds", f"expected at least 1, got {spec.seeds}")
    if spec.bench:
        config.load(spec.bench)
    for path in spec.configs:
        base = point_config(path, spec.overrides, spec.bench, ())
        try:
            check_cores(base)
        except ValueError as exc:
            raise ConfigError(path, "(plant/controller)", str(exc)) from None
        for values in itertools.product(*(a.values for a in spec.axes)):
            point_config(path, spec.overrides, spec.bench, list(zip(keys, values)))
        for name in spec.plots:
            if "." in name:
                check_metric(name, base, spec.how, "--plot")


def tasks_of(spec: SweepSpec, out: Path, keep_records: bool = False) -> list[Task]:
    """Every run of ``spec``, in a fixed order (configs, then the grid, then seeds): the index of
    a run names its folder ``runs/NNNNN`` and its row, so a resumed sweep finds what is missing."""
    tasks: list[Task] = []
    keys = [a.key for a in spec.axes]
    for path in spec.configs:
        base_seed = config.load(path, spec.overrides).run.seed
        for values in itertools.product(*(a.values for a in spec.axes)):
            for s in range(spec.seeds):
                seed = base_seed + s
                i = len(tasks)
                tasks.append(Task(i, path, spec.overrides, spec.bench,
                                  (*zip(keys, values), ("run.seed", seed)), seed, spec.how,
                                  str(out / "runs" / f"{i:05d}"), keep_records))
    return tasks


# ---------------------------------------------------------------------------------------------
# Rows on disk


def read_journal(out: Path) -> list[dict[str, Any]]:
    """The rows of the runs that finished (a line cut short by a kill is left out)."""
    path = out / JOURNAL_FILE
    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows


def write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    """``rows`` sorted by run, one column per name any row has (empty where a row has none)."""
    rows = sorted(rows, key=lambda r: int(r["run"]))
    columns = list(dict.fromkeys(k for r in rows for k in r))
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        w.writerows({k: ("" if v is None else v) for k, v in r.items()} for r in rows)
    tmp.replace(path)


def _cell(text: str) -> Any:
    if text == "":
        return None
    if text in ("True", "False"):
        return text == "True"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def load_sweep(folder: str | Path) -> Any:
    """The rows of a sweep's ``sweep.csv``: a pandas DataFrame when pandas is installed, else a
    list of dicts (numbers as numbers, empty cells as None)."""
    path = Path(folder) / ROWS_FILE
    try:
        import pandas
    except ImportError:
        with open(path, newline="") as f:
            return [{k: _cell(v) for k, v in r.items()} for r in csv.DictReader(f)]
    return pandas.read_csv(path)


# ---------------------------------------------------------------------------------------------
# Plots


def _family(name: str) -> str:
    return name.rsplit(".", 1)[-1]


def plotted(spec: SweepSpec, rows: list[dict[str, Any]]) -> list[str]:
    """The metric names drawn: those of the rows in a family (or named) in ``spec.plots``."""
    names = dict.fromkeys(k for r in rows for k, v in r.items()
                          if isinstance(v, (int, float)) and not isinstance(v, bool))
    wanted = set(spec.plots)
    return [n for n in names if "." in n and (n in wanted or _family(n) in wanted)]


def _label(row: dict[str, Any], spec: SweepSpec) -> str:
    stem = Path(str(row["config"])).stem
    return f"{stem} ({row['setting']})" if spec.bench else stem


def _numeric(values: Sequence[Any]) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def plot_sweep(spec: SweepSpec, rows: list[dict[str, Any]], folder: Path) -> list[Path]:
    """Each plotted metric family against each swept key (median line, min-max band over seeds
    and the other keys, one line per config, diverged runs marked with x); two swept keys: a heat
    map of the median per config. Returns the files written."""
    from hil_bridge.analysis.plots import plt, save_figure
    folder.mkdir(exist_ok=True)
    names = plotted(spec, rows)
    families = list(dict.fromkeys(_family(n) for n in names))
    labels = list(dict.fromkeys(_label(r, spec) for r in rows))
    made: list[Path] = []

    def value(r: dict[str, Any], name: str) -> float:
        v = r.get(name)
        return float(v) if isinstance(v, (int, float)) and v is not None else math.nan

    for fam in families:
        members = [n for n in names if _family(n) == fam]
        cols = min(2, len(members))
        nrows = math.ceil(len(members) / cols)
        if len(spec.axes) == 2:
            kx, ky = spec.axes
            for label in labels:
                mine = [r for r in rows if _label(r, spec) == label]
                fig, subs = plt.subplots(nrows, cols, figsize=(5.2 * cols, 3.8 * nrows), squeeze=False)
                for ax, name in zip(subs.flat, members):
                    grid = np.full((len(ky.values), len(kx.values)), math.nan)
                    lost = np.zeros(grid.shape, bool)
                    for i, vy in enumerate(ky.values):
                        for j, vx in enumerate(kx.values):
                            cell = [r for r in mine if r.get(kx.key) == vx and r.get(ky.key) == vy]
                            got = [value(r, name) for r in cell]
                            if got:
                                grid[i, j] = float(np.nanmedian(got)) if not all(map(math.isnan, got)) \
                                    else math.nan
                            lost[i, j] = any(r["exit_code"] == int(Exit.DIVERGED) for r in cell)
                    finite = grid[np.isfinite(grid)]
                    norm = None
                    if finite.size and finite.min() > 0 and finite.max() / finite.min() > 1e3:
                        from matplotlib.colors import LogNorm
                        norm = LogNorm(finite.min(), finite.max())
                    im = ax.imshow(grid, origin="lower", aspect="auto", norm=norm, cmap="viridis")
                    fig.colorbar(im, ax=ax)
                    for i, j in zip(*np.nonzero(lost)):
                        ax.text(j, i, "x", ha="center", va="center", color="red", fontsize=12)
                    ax.set_xticks(range(len(kx.values)), [f"{v:.4g}" if _numeric([v]) else str(v)
                                                          for v in kx.values], fontsize=7, rotation=45)
                    ax.set_yticks(range(len(ky.values)), [f"{v:.4g}" if _numeric([v]) else str(v)
                                                          for v in ky.values], fontsize=7)
                    ax.set_xlabel(kx.key)
                    ax.set_ylabel(ky.key)
                    ax.set_title(f"{name} (median; x: diverged)", fontsize=8)
                for ax in list(subs.flat)[len(members):]:
                    ax.set_visible(False)
                fig.suptitle(label, fontsize=9)
                stem = Path(label.split(" ")[0]).name + ("-bench" if "(bench)" in label else "")
                made.append(save_figure(fig, folder / f"{fam}-{stem}-heatmap.png"))
            continue
        for axis in spec.axes:
            numeric = _numeric(axis.values)
            xs = list(axis.values) if numeric else list(range(len(axis.values)))
            fig, subs = plt.subplots(nrows, cols, figsize=(5.2 * cols, 3.4 * nrows), squeeze=False)
            for ax, name in zip(subs.flat, members):
                positive = True
                for label in labels:
                    mine = [r for r in rows if _label(r, spec) == label]
                    med, lo, hi = [], [], []
                    for v in axis.values:
                        got = [value(r, name) for r in mine if r.get(axis.key) == v]
                        got = [g for g in got if math.isfinite(g)]
                        med.append(float(np.median(got)) if got else math.nan)
                        lo.append(min(got) if got else math.nan)
                        hi.append(max(got) if got else math.nan)
                        positive = positive and all(g > 0 for g in got)
                    line = ax.plot(xs, med, "o-", ms=3, lw=1.2, label=label)[0]
                    ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
                    gone = [(xs[axis.values.index(r.get(axis.key))], value(r, name)) for r in mine
                            if r["exit_code"] == int(Exit.DIVERGED) and r.get(axis.key) in axis.values]
                    gone = [(x, y) for x, y in gone if math.isfinite(y)]
                    if gone:
                        ax.plot(*zip(*gone), "x", color="red", ms=7, label=f"{label}: diverged")
                finite = [value(r, name) for r in rows if math.isfinite(value(r, name))]
                if positive and finite and min(finite) > 0 and max(finite) / min(finite) > 1e3:
                    ax.set_yscale("log")
                if not numeric:
                    ax.set_xticks(xs, [str(v) for v in axis.values])
                ax.set_xlabel(axis.key)
                ax.set_title(name, fontsize=8)
                ax.grid(alpha=0.3)
                ax.legend(fontsize=6)
            for ax in list(subs.flat)[len(members):]:
                ax.set_visible(False)
            made.append(save_figure(fig, folder / f"{fam}-vs-{axis.key}.png"))
    return made


# ---------------------------------------------------------------------------------------------
# The sweep


def sweep(spec: SweepSpec, out: Path, workers: int, resume: bool = False, quiet: bool = False,
          keep_records: bool = False, scheduler: Any = None) -> int:
    """Run every missing run of ``spec`` into ``out``; returns the exit code of ``hil sweep``
    (0 when every run ran, whatever each run's own exit code: that is in its row). ``scheduler``:
    a connected :class:`hil_bridge.tools.scheduler.DaskRunner` to run them on (closed here), else
    a pool of ``workers``."""
    from tqdm import tqdm
    out.mkdir(parents=True, exist_ok=True)
    if not resume:
        (out / SPEC_FILE).write_text(json.dumps(spec.to_json(), indent=1) + "\n")
    tasks = tasks_of(spec, out, keep_records)
    rows = [r for r in read_journal(out) if int(r["run"]) < len(tasks)]
    done = {int(r["run"]) for r in rows}
    todo = [t for t in tasks if t.index not in done]
    if resume and not quiet:
        print(f"hil sweep: {len(done)} of {len(tasks)} runs already done; running {len(todo)}",
              file=sys.stderr)
    started = time.perf_counter()
    bar = tqdm(total=len(tasks), initial=len(done), unit="run", disable=quiet, file=sys.stderr,
               dynamic_ncols=True)
    with open(out / JOURNAL_FILE, "a") as journal:
        def keep(row: dict[str, Any]) -> None:
            journal.write(json.dumps(row) + "\n")
            journal.flush()
            rows.append(row)
            bar.update()

        try:
            with scheduler or Runner(workers) as runner:
                runner.run(todo, keep)
        except KeyboardInterrupt:
            bar.close()
            write_csv(rows, out / ROWS_FILE)
            print(f"hil sweep: interrupted; {len(rows)} of {len(tasks)} runs kept in {out / ROWS_FILE}; "
                  f"`hil sweep --resume {out}` runs the others", file=sys.stderr)
            return int(Exit.INTERRUPTED)
    bar.close()
    write_csv(rows, out / ROWS_FILE)
    figures = plot_sweep(spec, rows, out / "plots")
    if not quiet:
        diverged = sum(1 for r in rows if r["exit_code"] == int(Exit.DIVERGED))
        failed = sum(1 for r in rows if r["exit_code"] not in (0, int(Exit.DIVERGED)))
        print(f"{len(tasks)} runs ({len(todo)} now, in {time.perf_counter() - started:.1f} s): "
              f"{len(tasks) - diverged - failed} completed, {diverged} diverged, {failed} failed")
        print(f"written: {out / ROWS_FILE}, {out / SPEC_FILE}, {len(figures)} plots in {out / 'plots'}")
    return int(Exit.OK)


def main(args: argparse.Namespace) -> int:
    """``hil sweep`` from its parsed arguments (hil_bridge.cli)."""
    how = "realtime" if args.mode == "realtime" else "lockstep" if args.hil else "offline"
    plots = tuple(p for p in args.plot.split(",") if p) if args.plot else DEFAULT_PLOTS
    given = SweepSpec(tuple(args.configs), tuple(parse_grid(g, args.log) for g in args.grid),
                      args.seeds, tuple(args.set), args.with_bench, how, plots)
    if args.workers < 1:
        raise ConfigError("command line", "--workers", f"expected at least 1, got {args.workers}")
    if args.scheduler:
        from hil_bridge.tools.scheduler import parse_scheduler
        parse_scheduler(args.scheduler)
    if args.resume:
        out = Path(args.resume)
        try:
            spec = SweepSpec.from_json(json.loads((out / SPEC_FILE).read_text()))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(str(out / SPEC_FILE), "--resume", f"expected the folder of a sweep, with "
                              f"its {SPEC_FILE}: {getattr(exc, 'strerror', None) or exc}") from None
        if args.configs or args.grid:
            if dataclasses.replace(resolve_axes(given), hashes=()) != dataclasses.replace(spec, hashes=()):
                raise ConfigError(str(out / SPEC_FILE), "--resume", "expected the same configs, grids, "
                                  "seeds and settings as the sweep in this folder (or none: "
                                  "`hil sweep --resume DIR` alone)")
        check_spec(spec)
        now = resolve_axes(spec).hashes
        for path, then, hash_now in zip(spec.configs, spec.hashes, now):
            if then != hash_now:
                raise ConfigError(path, "--resume", f"expected the config the sweep began with (hash "
                                  f"{then}); it has changed since (hash {hash_now}): start a new sweep")
    else:
        if not args.out:
            raise ConfigError("command line", "--out", "expected the sweep's folder (or --resume DIR)")
        out = Path(args.out)
        if not given.configs:
            raise ConfigError("command line", "CONFIG", "expected at least one config file")
        if not given.axes:
            raise ConfigError("command line", "--grid", "expected at least one --grid KEY=V1,V2,...")
        spec = resolve_axes(given)
        check_spec(spec)
        try:
            if out.exists() and any(out.iterdir()):
                raise ConfigError(str(out), "--out", "expected an empty or new folder (or --resume "
                                  "to finish the sweep in it)")
        except OSError as exc:
            raise ConfigError(str(out), "--out", f"expected a folder that can be made: {exc.strerror}") \
                from None
    scheduler = connect_scheduler(args.scheduler, spec.how)  # before the folder: exit 2 leaves none
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        if scheduler is not None:
            scheduler.close()
        raise ConfigError(str(out), "--out", f"expected a folder that can be made: {exc.strerror}") from None
    workers = 1 if spec.how == "realtime" else args.workers
    return sweep(spec, out, workers, resume=bool(args.resume), keep_records=args.keep_records,
                 scheduler=scheduler)


def connect_scheduler(address: str | None, how: str = "offline") -> Any:
    """``--scheduler``: a connected DaskRunner, or None for the local pool. ConfigError (exit 2) for
    a bad address, an unreachable scheduler, or real-time runs (one at a time, on this machine)."""
    if address is None:
        return None
    from hil_bridge.tools.scheduler import DaskRunner, parse_scheduler
    parse_scheduler(address)
    if how == "realtime":
        raise ConfigError("command line", "--scheduler", "expected none with --mode realtime: real-time "
                          "runs run one at a time on this machine")
    return DaskRunner(address)
