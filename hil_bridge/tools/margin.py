"""``hil margin``: the largest value of a key (a delay, a jitter, a loss probability, a motor lag)
at which the nonlinear closed loop still meets a criterion, or the smallest where less is worse.

The search runs offline (:func:`hil_bridge.tools.sweep.run_task`): the config as it is (the
nominal run), then the ends of ``--range`` (or values doubling from the nominal one, to bracket
the margin), then it narrows the bracket (bisection; with several workers and one seed, a
k-section) until it is ``--tol`` wide. With ``--seeds N`` every value runs N seeds, and a value
fails when the failing fraction of its runs reaches ``--quantile Q`` (random impairments). The
search assumes the criterion changes once over the range (one margin each side of the nominal).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from hil_bridge import config
from hil_bridge.core.errors import ConfigError
from hil_bridge.core.exits import Exit
from hil_bridge.tools.sweep import Runner, Task, check_metric, connect_scheduler, point_config

MAX_DOUBLINGS = 30
"""Without ``--range``: how often the value may double from the nominal one before the search
gives up bracketing (2^30 times the nominal: beyond any meaningful impairment)."""
BISECTION_STEPS = 64
"""The default tolerance: the first bracket's width over this (six halvings)."""


@dataclass(frozen=True)
class Criterion:
    """When a run passes: it completed (not diverged, not failed) and, if ``metric`` is set, its
    value is at most ``factor`` times the nominal run's (``factor``) or at most ``limit``."""

    metric: str | None = None
    factor: float | None = None
    limit: float | None = None

    def __str__(self) -> str:
        if self.metric is None:
            return "diverged"
        return f"{self.metric}<={self.factor:g}*nominal" if self.factor is not None else \
            f"{self.metric}<={self.limit:g}"


_CRITERION = re.compile(r"^\s*([A-Za-z0-9_.]+)\s*<=\s*(?:([0-9.eE+-]+)\s*\*\s*nominal|([0-9.eE+-]+))\s*$")


def parse_criterion(text: str) -> Criterion:
    if text.strip() == "diverged":
        return Criterion()
    m = _CRITERION.match(text)
    try:
        factor = float(m.group(2)) if m and m.group(2) else None
        limit = float(m.group(3)) if m and m.group(3) else None
    except ValueError:
        m = None
    if m is None:
        raise ConfigError("command line", "--criterion", f"expected diverged, METRIC<=F*nominal or "
                          f"METRIC<=VALUE (e.g. metrics.z.itae<=2*nominal), got {text!r}")
    for v in (factor, limit):
        if v is not None and not math.isfinite(v):
            raise ConfigError("command line", "--criterion", f"expected a finite number, got {text!r}")
    return Criterion(m.group(1), factor, limit)


@dataclass
class Side:
    """One side of the nominal value: where the search stands."""

    direction: int
    """+1: more is worse (the margin is the largest passing value); -1: less is worse."""
    passing: float
    failing: float | None
    """None: no failing value found within the range (the margin is at least ``passing``)."""


@dataclass
class Search:
    """A margin search of one config: every run it took, and the margins it found."""

    config: str
    key: str
    criterion: str
    nominal: Any
    runs: list[dict[str, Any]] = field(default_factory=list)
    result: dict[str, Any] = field(default_factory=dict)


class MarginSearch:
    """The search of ``key`` for one config (``path`` with ``overrides``, over ``bench``)."""

    def __init__(self, path: str, overrides: Sequence[str], bench: str | None, key: str,
                 criterion: Criterion, seeds: int, quantile: float, workers: int, out: Path,
                 runner: Any = None) -> None:
        self.path, self.overrides, self.bench, self.key = path, tuple(overrides), bench, key
        self.criterion, self.seeds, self.quantile, self.workers, self.out = (criterion, seeds, quantile,
                                                                             workers, out)
        self.base = point_config(path, overrides, bench, ())
        try:
            self.nominal = config.lookup(self.base.resolved, key)
        except KeyError:
            raise ConfigError(path, key, "expected the dotted key of a numeric value of this config; "
                              "it names none (`hil check CONFIG --print` lists them)") from None
        if isinstance(self.nominal, bool) or not isinstance(self.nominal, (int, float)):
            raise ConfigError(path, key, f"expected a numeric value to search, but it is {self.nominal!r}")
        self.integer = isinstance(self.nominal, int)
        self.base_seed = self.base.run.seed
        self.cache: dict[float, float] = {}  # value -> failing fraction
        self.nominal_metric: dict[int, float] = {}
        self.search = Search(path, key, str(criterion), self.nominal)
        self.runner = runner if runner is not None else Runner(workers)
        self.own_runner = runner is None  # a scheduler given is the caller's to close

    def value(self, v: float) -> Any:
        return round(v) if self.integer else float(v)

    def check(self, v: float) -> str | None:
        """The config's objection to ``key = v`` (a sentence), or None."""
        try:
            point_config(self.path, self.overrides, self.bench, [(self.key, self.value(v))])
        except ConfigError as exc:
            return str(exc)
        return None

    def validate(self, span: tuple[float, float] | None) -> None:
        """ConfigError for a range the key cannot take or that leaves out the nominal value, no
        scale to bracket from, or a criterion metric this config's summary does not have."""
        for v in (span or (self.nominal,)):
            problem = self.check(v)
            if problem is not None:
                raise ConfigError(self.path, "--range", f"expected values {self.key} can take: {problem}")
        if span is not None and not span[0] <= self.nominal <= span[1]:
            raise ConfigError(self.path, "--range", f"expected LO <= nominal <= HI: {self.key} is "
                              f"{self.nominal:g} in this config")
        if span is None and self.nominal == 0:
            raise ConfigError(self.path, "--range", f"expected LO:HI: {self.key} is 0 in this config, "
                              "so there is no scale to bracket the margin from")
        if self.criterion.metric is not None:
            check_metric(self.criterion.metric, self.base, "offline", "--criterion")

    def _tasks(self, values: Sequence[float]) -> list[Task]:
        tasks: list[Task] = []
        for v in values:
            for s in range(self.seeds):
                i = len(self.search.runs) + len(tasks)
                seed = self.base_seed + s
                tasks.append(Task(i, self.path, self.overrides, self.bench,
                                  ((self.key, self.value(v)), ("run.seed", seed)), seed, "offline",
                                  str(self.out / "runs" / f"{Path(self.path).stem}-{i:04d}")))
        return tasks

    def _passes(self, row: dict[str, Any]) -> bool:
        code = row["exit_code"]
        if code not in (int(Exit.OK), int(Exit.DIVERGED)):
            raise RuntimeError(f"run {row['run']} ({self.key} = {row[self.key]}) failed: exit {code}: "
                               f"{row['exit_reason']}")
        if code != int(Exit.OK):
            return False
        c = self.criterion
        if c.metric is None:
            return True
        got = row.get(c.metric)
        if not isinstance(got, (int, float)) or not math.isfinite(got):
            return False
        bound = c.limit if c.limit is not None else (c.factor or 0.0) * self.nominal_metric[row["seed"]]
        return bool(got <= bound)

    def evaluate(self, values: Sequence[float]) -> list[float]:
        """The failing fraction (over the seeds) of each value; runs only the values not yet run."""
        new = [v for v in dict.fromkeys(values) if v not in self.cache]
        rows: list[dict[str, Any]] = []
        self.runner.run(self._tasks(new), rows.append)
        rows.sort(key=lambda r: int(r["run"]))
        metric = self.criterion.metric
        if metric is not None and not self.nominal_metric:
            for r in rows:  # the first call runs the nominal value: it tells a plugin's metrics
                if r[self.key] == self.value(self.nominal):
                    got = r.get(metric)
                    if metric not in r or (self.criterion.factor is not None
                                           and not isinstance(got, (int, float))):
                        raise ConfigError(self.path, "--criterion", f"expected a metric of this config's "
                                          f"summary; the nominal run's has no {metric!r} (or no value)")
                    self.nominal_metric[r["seed"]] = float(got) if isinstance(got, (int, float)) else math.nan
        for v in new:
            mine = [r for r in rows if r[self.key] == self.value(v)]
            verdicts = [self._passes(r) for r in mine]
            for r, ok in zip(mine, verdicts):
                self.search.runs.append({"value": r[self.key], "seed": r["seed"], "exit_code": r["exit_code"],
                                         "exit_reason": r["exit_reason"], "pass": ok, "run": r["run"],
                                         **({"metric": r.get(self.criterion.metric)}
                                            if self.criterion.metric else {})})
            self.cache[v] = verdicts.count(False) / len(verdicts)
        return [self.cache[v] for v in values]

    def fails(self, fraction: float) -> bool:
        return fraction >= self.quantile if self.seeds > 1 else fraction > 0

    def narrow(self, side: Side, tol: float) -> None:
        """Shrink ``side``'s bracket to at most ``tol`` (integers: to neighbours)."""
        k = max(1, self.workers // self.seeds)
        while side.failing is not None:
            width = abs(side.failing - side.passing)
            if width <= tol or (self.integer and width <= 1):
                return
            lo, hi = side.passing, side.failing
            points = [lo + (hi - lo) * (i + 1) / (k + 1) for i in range(k)]
            if self.integer:
                points = sorted(dict.fromkeys(round(p) for p in points if round(p) not in (lo, hi)),
                                key=lambda p: abs(p - lo)) or [round((lo + hi) / 2)]
            fractions = self.evaluate(points)
            for p, f in zip(points, fractions):  # from the passing end: the first failure bounds it
                if self.fails(f):
                    side.failing = p
                    break
                side.passing = p

    def run(self, span: tuple[float, float] | None, tol: float | None) -> Search:
        """Bracket, then narrow, each side of the nominal value that fails within ``span``."""
        try:
            return self._run(span, tol)
        except BaseException:
            if self.own_runner:
                self.runner.close(terminate=True)
            raise
        finally:
            if self.own_runner:
                self.runner.close()

    def _run(self, span: tuple[float, float] | None, tol: float | None) -> Search:
        v0 = float(self.nominal)
        started = time.perf_counter()
        sides: list[Side] = []
        if span is not None:
            lo, hi = span
            ends = [e for e in (lo, hi) if e != v0]
            if self.criterion.metric is not None:
                self.evaluate([v0])  # alone first: a metric of a plugin's is known from a run only
            f0, *fe = self.evaluate([v0, *ends])
            if self.fails(f0):
                return self._finish([], started, "the nominal config already fails the criterion")
            failed = {e: self.fails(f) for e, f in zip(ends, fe)}
            sides = [Side(+1, v0, hi)] if failed.get(hi) else []
            sides += [Side(-1, v0, lo)] if failed.get(lo) else []
            if not sides:  # the criterion holds over the whole range: the margin is beyond it
                sides = [Side(+1, hi, None) if hi != v0 else Side(-1, lo, None)]
        else:
            if self.fails(self.evaluate([v0])[0]):
                return self._finish([], started, "the nominal config already fails the criterion")
            side = Side(+1, v0, None)
            v = v0
            for _ in range(MAX_DOUBLINGS):
                nxt = v * 2
                if self.check(nxt) is not None:
                    break  # the config admits no larger value: the margin is at least v
                if self.fails(self.evaluate([nxt])[0]):
                    side.failing = nxt
                    break
                side.passing = v = nxt
            sides.append(side)
        for s in sides:
            if s.failing is not None:
                width = abs(s.failing - s.passing)
                self.narrow(s, tol if tol is not None else width / BISECTION_STEPS)
        return self._finish(sides, started, None)

    def _finish(self, sides: list[Side], started: float, problem: str | None) -> Search:
        r = self.search.result
        r["seconds"] = round(time.perf_counter() - started, 3)
        r["runs"] = len(self.search.runs)
        r["problem"] = problem
        for s in sides:
            name = "high" if s.direction > 0 else "low"
            r[name] = {"margin": self.value(s.passing),
                       "bracket": sorted([self.value(s.passing), self.value(s.failing)])
                       if s.failing is not None else None,
                       "within_range": s.failing is not None}
        return self.search


def parse_range(text: str) -> tuple[float, float]:
    lo_text, sep, hi_text = text.partition(":")
    try:
        lo, hi = float(lo_text), float(hi_text)
    except ValueError:
        lo = hi = math.nan
    if not sep or not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
        raise ConfigError("command line", "--range", f"expected LO:HI with numbers LO < HI, got {text!r}")
    return lo, hi


def describe(s: Search) -> str:
    """One line per side: the margin, its bracket and the runs it took."""
    r = s.result
    head = f"{s.config}: {s.key} (nominal {s.nominal:g}, criterion {s.criterion})"
    if r.get("problem"):
        return f"{head}: {r['problem']} ({r['runs']} runs)"
    parts = []
    for name, word in (("high", "largest"), ("low", "smallest")):
        side = r.get(name)
        if side is None:
            continue
        if side["within_range"]:
            lo, hi = side["bracket"]
            parts.append(f"{word} tolerated {side['margin']:.6g} (bracket [{lo:.6g}, {hi:.6g}])")
        else:
            bound = ">=" if name == "high" else "<="
            parts.append(f"tolerated over the whole range ({word} tried: {side['margin']:.6g}; the "
                         f"margin is {bound} it)")
    return f"{head}: " + "; ".join(parts) + f"; {r['runs']} runs in {r['seconds']:.1f} s"


def margin_value(s: Search) -> Any:
    """The tolerated value of a search for a table: the high side's, else the low side's."""
    side = s.result.get("high") or s.result.get("low")
    if side is None:
        return None
    bound = ">=" if s.result.get("high") else "<="
    return side["margin"] if side["within_range"] else f"{bound}{side['margin']:g}"


def linear_prediction(m: MarginSearch) -> dict[str, Any]:
    """``--linear``: the linear loop's tolerated value of the search's key, with both margins
    (:func:`hil_bridge.analysis.linear.predict`, the code of ``hil linear``). A ConfigError (exit 2)
    for a loop that cannot be linearised or a key without a linear counterpart."""
    from hil_bridge.analysis.linear import NotLinearisable, predict
    try:
        p = predict(m.base, m.key)
    except NotLinearisable as exc:
        raise ConfigError(m.path, "--linear", f"expected a loop that can be linearised about its "
                          f"operating point: {exc.what}") from None
    except ValueError as exc:
        raise ConfigError(m.path, "--linear", f"expected {exc}") from None
    lm = p.margins

    def finite(v: float) -> float | None:
        return v if math.isfinite(v) else None  # JSON has no inf: null is "unbounded"

    return {"value": finite(p.value_s), "how": p.how, "delay_margin_s": finite(lm.delay_margin_s),
            "jitter_margin_s": finite(lm.jitter_margin_s), "base_delay_s": lm.base_delay_s,
            "notes": list(lm.notes)}


def describe_linear(key: str, linear: dict[str, Any]) -> str:
    """The line ``--linear`` prints under a search's."""
    def ms(v: float | None) -> str:
        return "unbounded" if v is None else f"{v * 1e3:.6g} ms"

    value = "unbounded" if linear["value"] is None else f"{linear['value']:.6g}"
    return (f"  linear prediction: {key} tolerated up to {value} ({linear['how']}; delay margin "
            f"{ms(linear['delay_margin_s'])}, jitter margin {ms(linear['jitter_margin_s'])})")


def find(path: str, overrides: Sequence[str], bench: str | None, key: str, criterion: Criterion,
         span: tuple[float, float] | None, tol: float | None, seeds: int, quantile: float, workers: int,
         out: Path) -> Search:
    """Check, then search one config (a ConfigError before any run for bad input)."""
    m = MarginSearch(path, overrides, bench, key, criterion, seeds, quantile, workers, out)
    m.validate(span)
    return m.run(span, tol)


def main(args: argparse.Namespace) -> int:
    """``hil margin`` from its parsed arguments (hil_bridge.cli)."""
    criterion = parse_criterion(args.criterion)
    span = parse_range(args.range) if args.range else None
    if args.seeds < 1:
        raise ConfigError("command line", "--seeds", f"expected at least 1, got {args.seeds}")
    if not 0 < args.quantile <= 1:
        raise ConfigError("command line", "--quantile", f"expected 0 < Q <= 1, got {args.quantile:g}")
    if args.tol is not None and not args.tol > 0:
        raise ConfigError("command line", "--tol", f"expected a positive number, got {args.tol:g}")
    if args.workers < 1:
        raise ConfigError("command line", "--workers", f"expected at least 1, got {args.workers}")
    if args.scheduler:
        from hil_bridge.tools.scheduler import parse_scheduler
        parse_scheduler(args.scheduler)
    out = Path(args.out) if args.out else Path("runs") / f"margin-{time.strftime('%Y%m%d-%H%M%S')}"
    searches = [MarginSearch(p, args.set, args.with_bench, args.key, criterion, args.seeds, args.quantile,
                             args.workers, out) for p in args.configs]  # every config checked first
    for m in searches:
        m.validate(span)
    linear = [linear_prediction(m) for m in searches] if args.linear else None
    scheduler = connect_scheduler(args.scheduler)  # before the folder: exit 2 leaves none
    try:
        return _search_all(args, searches, scheduler, out, criterion, span, linear)
    finally:
        if scheduler is not None:
            scheduler.close()


def _search_all(args: argparse.Namespace, searches: list[MarginSearch], scheduler: Any, out: Path,
                criterion: Criterion, span: tuple[float, float] | None,
                linear: list[dict[str, Any]] | None) -> int:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(str(out), "--out", f"expected a folder that can be made: {exc.strerror}") from None
    if scheduler is not None:
        for m in searches:
            m.runner, m.own_runner = scheduler, False
    results = []
    code = int(Exit.OK)
    for i, m in enumerate(searches):
        try:
            s = m.run(span, args.tol)
        except RuntimeError as exc:
            print(f"hil margin: {m.path}: {exc}", file=sys.stderr)
            return int(Exit.FAILED)
        print(describe(s), flush=True)
        if linear is not None:
            s.result["linear"] = linear[i]
            print(describe_linear(m.key, linear[i]), flush=True)
        if s.result.get("problem"):
            code = int(Exit.FAILED)
        results.append(asdict(s))
    body = {"key": args.key, "criterion": str(criterion), "range": list(span) if span else None,
            "tol": args.tol, "seeds": args.seeds, "quantile": args.quantile, "searches": results}
    (out / "margin.json").write_text(json.dumps(body, indent=1) + "\n")
    print(f"written: {out / 'margin.json'}")
    return code
