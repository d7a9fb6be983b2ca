"""``summary.json`` of a run folder, built from its records and node outcomes."""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil_bridge.analysis import metrics
from hil_bridge.core.records import Record, load_record, read_blocks, record_rows

BLOCK_ROWS = 1 << 13
"""Rows read at a time: the summary streams the records, so a long run needs no more memory."""


@dataclass(frozen=True)
class _Header:
    """A record's layout (its ``.json``) and its whole rows: on disk, or ``data`` in memory."""

    base: Path
    columns: tuple[str, ...]
    units: tuple[str, ...]
    timing: tuple[str, ...]
    groups: dict[str, tuple[str, ...]]
    rows: int
    data: np.ndarray | None = None

    def col(self, name: str) -> int:
        return self.columns.index(name)

    def blocks(self, stop: int) -> Iterator[np.ndarray]:
        """Rows 0 to ``stop`` in blocks of :data:`BLOCK_ROWS` (the same blocks from memory)."""
        if self.data is None:
            return read_blocks(self.base, len(self.columns), 0, stop, BLOCK_ROWS)
        data = self.data
        return (data[a:min(a + BLOCK_ROWS, stop)] for a in range(0, stop, BLOCK_ROWS))

    def record(self) -> Record:
        """The whole record, mapped read-only from disk (not read into memory), or in memory."""
        if self.data is None:
            return load_record(self.base, mmap=True)
        return Record(self.base.name, self.columns, self.units, self.timing, self.data, self.groups)


def _header(run_dir: Path, name: str, data: np.ndarray | None = None) -> _Header | None:
    path = run_dir / f"{name}.json"
    if not path.exists():
        return None
    h = json.loads(path.read_text())
    columns = tuple(h["columns"])
    groups = {k: tuple(v) for k, v in h.get("groups", {}).items()}
    rows = record_rows(run_dir / name) if data is None else len(data)
    return _Header(run_dir / name, columns, tuple(h.get("units", ())), tuple(h.get("timing", ())),
                   groups, rows, data)


def _node(run_dir: Path, role: str) -> dict[str, Any] | None:
    path = run_dir / f"{role}.node.json"
    return json.loads(path.read_text()) if path.exists() else None


def plant_class(run_dir: Path) -> type | None:
    """The plant class of a run folder's ``config.toml`` (None if it names none we can load)."""
    path = run_dir / "config.toml"
    if not path.exists():
        return None
    import tomllib

    from hil_bridge.core import registry
    try:
        return registry.resolve("plant", tomllib.loads(path.read_text())["plant"]["model"])
    except (LookupError, KeyError, tomllib.TOMLDecodeError):
        return None


def _plant_analysis(run_dir: Path, plant: _Header | None, ctrl: _Header | None,
                    ticks: int, cls: type | None = None) -> dict[str, Any]:
    """A plant's own summary sections (the optional :class:`~hil_bridge.core.protocols.Summarizes`),
    given the records mapped read-only, not read into memory; ``cls``: the plant class, if known
    (else read from the folder's config)."""
    from hil_bridge.core.protocols import Summarizes, hook
    summarizes = hook(cls or plant_class(run_dir), Summarizes)
    if summarizes is None or plant is None or ticks < 2:
        return {}
    import tomllib
    resolved = tomllib.loads((run_dir / "config.toml").read_text())
    p = plant.record()
    c = ctrl.record() if ctrl is not None else None
    return summarizes.summarize(p, c, resolved, min(ticks, len(p)))


def _tracking(ctrl: _Header, truth: _Header, ticks: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """Tracking metrics of every referenced axis and effort of every command, block by block.

    Taken at the controller's rows. A real-time controller that jumped over ticks has no row
    for them, so the truth is then read at the ticks of its rows, not row for row."""
    limit = min(ticks, truth.rows)  # a killed node's record ends at its last flush
    tick_i = ctrl.col("tick")
    c_ticks = ctrl.record().data[:, tick_i] if ctrl.rows else np.zeros(0)
    rows = int(np.searchsorted(c_ticks, limit))  # the controller's rows whose tick the truth has
    gaps = rows > 0 and c_ticks[rows - 1] != rows - 1
    truth_rows = truth.record().data if gaps else None
    axes = {}
    for col in ctrl.groups.get("references", ()):
        axis = col[: -len("_ref")] if col.endswith("_ref") else None
        if axis and axis in truth.columns:
            axes[axis] = (ctrl.col(col), truth.col(axis), metrics.Tracking(rows))
    commands = {col: (ctrl.col(col), metrics.Effort()) for col in ctrl.groups.get("outputs", ())}
    ti = ctrl.col("t_s")
    same = truth.base == ctrl.base
    truths = truth.blocks(rows)  # row for row, when the controller has a row for every tick
    for c in ctrl.blocks(rows):
        if same:
            tr = c
        elif truth_rows is not None:
            tr = truth_rows[c[:, tick_i].astype(np.int64)]
        else:
            tr = next(truths)
        t = c[:, ti]
        for ri, yi, acc in axes.values():
            acc.feed(t, c[:, ri], tr[:, yi])
        for ui, eff in commands.values():
            eff.feed(t, c[:, ui])
    return ({a: acc.result() for a, (_, _, acc) in axes.items()},
            {k: eff.result() for k, (_, eff) in commands.items()})


def _link(plant: _Header, ctrl: _Header | None, rows: int, mode: str) -> dict[str, Any]:
    """Round trip, lateness, wire time (exact percentiles over several passes) and misses."""
    rtt_i, late_i, miss_i = plant.col("rtt_ns"), plant.col("lateness_ns"), plant.col("missed")
    wire = ctrl is not None and "compute_ns" in ctrl.columns and ctrl.rows >= rows
    stats = {"rtt": metrics.Percentiles()}
    if mode == "realtime":
        stats["lateness"] = metrics.Percentiles()
    if wire:
        stats["wire"] = metrics.Percentiles()
    missed = 0.0
    first = True
    while any([p.begin_pass() for p in stats.values()]):
        ctrl_blocks = ctrl.blocks(rows) if wire and ctrl is not None else None
        for p in plant.blocks(rows):
            rtt = p[:, rtt_i]
            if first:
                missed += float(p[:, miss_i].sum())
            stats["rtt"].feed(rtt)
            if "lateness" in stats:
                stats["lateness"].feed(p[:, late_i])
            if ctrl_blocks is not None and ctrl is not None:
                compute = next(ctrl_blocks)[:, ctrl.col("compute_ns")]
                stats["wire"].feed(np.where(rtt >= 0, rtt - compute, -1.0))
        first = False
    link: dict[str, Any] = {"rtt": stats["rtt"].result(), "missed": int(missed),
                            "miss_rate": int(missed) / rows}
    if "lateness" in stats:
        link["lateness"] = stats["lateness"].result()
    if "wire" in stats:
        link["wire"] = stats["wire"].result()
    return link


def _security_warnings(run_dir: Path) -> list[str]:
    """A warning for each node whose link crossed a network in clear (``link.insecure``): from the
    run's config and the endpoints its nodes' ``started`` events name."""
    import tomllib

    from hil_bridge.link.auth import insecure_warning
    config, log = run_dir / "config.toml", run_dir / "events.jsonl"
    if not (config.exists() and log.exists()):
        return []
    try:
        link = tomllib.loads(config.read_text()).get("link", {})
    except tomllib.TOMLDecodeError:
        return []
    out: list[str] = []
    with open(log) as f:
        for line in f:
            if '"started"' not in line:
                continue
            event = json.loads(line)
            if event.get("event") == "started":
                warning = insecure_warning(link, str(event.get("endpoint", "")))
                if warning is not None and warning not in out:
                    out.append(warning)
    return out


def _faults(run_dir: Path) -> list[dict[str, Any]]:
    """The faults the run went through (``[[faults]]``), from the ``fault_start`` and
    ``fault_end`` events of the node that applied them (the plant, or the offline run): each
    fault's fields, with ``start_tick`` and ``end_tick`` (None if the run ended first)."""
    log = run_dir / "events.jsonl"
    if not log.exists():
        return []
    faults: dict[int, dict[str, Any]] = {}
    with open(log) as f:
        for line in f:
            if '"fault_' not in line:
                continue
            e = json.loads(line)
            if e.get("source") not in ("plant", "offline") or e.get("event") not in ("fault_start",
                                                                                     "fault_end"):
                continue
            fields = {k: v for k, v in e.items() if k not in ("wall_time", "source", "pid", "event", "tick")}
            entry = faults.setdefault(int(e["fault"]), {**fields, "end_tick": None})
            entry["start_tick" if e["event"] == "fault_start" else "end_tick"] = e["tick"]
    return [faults[i] for i in sorted(faults)]


def summarize(run_dir: Path, mode: str, rate_hz: int, name: str = "", config_hash: str = "",
              verdict: tuple[int, str] | None = None,
              records: Mapping[str, np.ndarray] | None = None,
              plant_cls: type | None = None) -> dict[str, Any]:
    """Compute the summary of ``run_dir`` and write it as ``summary.json``.

    ``verdict`` (exit code, reason) is the supervisor's, when it knows more than the nodes wrote
    (a node killed by a signal writes nothing). ``records``: the rows of records held in memory
    (by name, with their headers in ``run_dir``: ``Outcome.records``), read instead of files.
    ``plant_cls``: the run's plant class (``cfg.plant.cls``), when the caller has it: otherwise
    it is read from the folder's ``config.toml`` (a TOML parse: a few ms a run).
    """
    held = records or {}
    plant, ctrl = _header(run_dir, "plant", held.get("plant")), _header(run_dir, "controller",
                                                                          held.get("controller"))
    nodes = {r: n for r in ("plant", "controller", "offline") if (n := _node(run_dir, r)) is not None}
    ticks = min((n["ticks"] for n in nodes.values()), default=0)
    wall = max((n["wall_s"] for n in nodes.values()), default=0.0)
    sim_s = ticks / rate_hz
    out: dict[str, Any] = {
        "name": name, "mode": mode, "config_hash": config_hash, "ticks": ticks, "sim_s": sim_s,
        "wall_s": wall, "realtime_factor": sim_s / wall if wall > 0 else None,
        "metrics": {}, "commands": {}, "link": {},
    }
    if ctrl is not None and ticks > 1:
        out["metrics"], out["commands"] = _tracking(ctrl, plant if plant is not None else ctrl, ticks)
    analysis = _plant_analysis(run_dir, plant, ctrl, ticks, plant_cls)
    if analysis:
        out.update(analysis)
    # The plant's rows, not the ticks: a node started by hand into one folder with its peer
    # summarises at its end, perhaps before the peer's record has a row.
    if plant is not None and min(ticks, plant.rows) > 0 and mode != "offline":
        out["link"] = _link(plant, ctrl, min(ticks, plant.rows), mode)
    if mode != "offline":
        out["link"]["frames"] = {r: n.get("frames", {}) for r, n in nodes.items()}
    chains: dict[str, Any] = {}
    for n in nodes.values():
        chains.update(n.get("chains", {}))
    out["chains"] = chains
    failed = {r: n for r, n in nodes.items() if n["exit_code"] != 0}
    first = next(iter(failed.items()), None)
    out["exit"] = {
        "code": first[1]["exit_code"] if first else 0,
        "reason": f"{first[0]}: {first[1]['reason']}" if first else "completed",
        "nodes": {r: {"code": n["exit_code"], "reason": n["reason"]} for r, n in nodes.items()},
    }
    if verdict is not None:
        out["exit"]["code"], out["exit"]["reason"] = verdict
    from hil_bridge.analysis.flight import flight_figures
    flight = flight_figures(run_dir)
    if flight is not None:  # an autopilot flown by our ground station (hil px4)
        out["flight"] = flight
    faults = _faults(run_dir)
    if faults:
        out["faults"] = faults
    warnings = _security_warnings(run_dir)
    if warnings:
        out["warnings"] = warnings
    out = metrics.as_jsonable(out)
    (run_dir / "summary.json").write_text(json.dumps(out, indent=1) + "\n")
    return out


def _fmt(v: Any, unit: str = "") -> str:
    return "-" if v is None else f"{v:.4g}{unit}"


def _fault_text(f: dict[str, Any]) -> str:
    kind = f["kind"]
    if kind == "motor":
        return f"motor {f['motor']} at {f['efficiency']:g}"
    if kind == "sensor":
        return f"{f['sensor']} {f['mode']}"
    if kind == "link":
        return f"link {f['direction']} out"
    if kind == "gps_jump":
        return f"GPS jump {f['offset_ned_m']} m NED"
    return str(kind)


def format_summary(s: dict[str, Any]) -> str:
    lines = [f"run {s.get('name') or '?'}: {s['mode']}, {s['ticks']} ticks = {s['sim_s']:g} s simulated "
             f"in {s['wall_s']:.3f} s (real-time factor {_fmt(s.get('realtime_factor'))})"]
    if s["metrics"]:
        lines.append("tracking    max|e|      rms        IAE        ITAE       ss-error")
        for axis, m in s["metrics"].items():
            lines.append(f"  {axis:<8}{_fmt(m['max_abs_error']):>9}  {_fmt(m['rms_error']):>9}  "
                         f"{_fmt(m['iae']):>9}  {_fmt(m['itae']):>9}  {_fmt(m['steady_state_error']):>9}")
    steps = {a: m for a, m in s["metrics"].items() if m.get("overshoot_pct") is not None}
    if steps:
        lines.append("step        rise (s)   settle (s)  overshoot")
        for axis, m in steps.items():
            lines.append(f"  {axis:<8}{_fmt(m['rise_time_s']):>9}  {_fmt(m['settling_time_s']):>10}  "
                         f"{_fmt(m['overshoot_pct'], ' %'):>9}")
    p = s.get("power")
    if p and p.get("windows"):
        ieee = p["ieee519"]
        lines.append(f"source current THD {p['thd_pct']:.3g} % (IEC 61000-4-7, last of {p['windows']} "
                     f"10-cycle windows), TDD {p['tdd_pct']:.3g} %; "
                     f"IEEE 519 (Isc/IL {p['isc_over_il']:.3g}): "
                     + ("pass" if ieee["pass"] else "FAIL" + (f" at orders {ieee['failing_orders']}"
                                                             if ieee["failing_orders"] else " on TDD")))
        others = ", ".join(f"{k} {v:.3g} %" for k, v in p.get("thd_other_pct", {}).items())
        sw = p.get("switching_frequency_hz")
        lines.append(f"  THD of {others}; switching frequency {_fmt(sw, ' Hz')}")
        for seg in p.get("dc_link", {}).get("segments", []):
            lines.append(f"  DC link from {seg['from_s']:g} s to {seg['reference_v']:g} V: overshoot "
                         f"{seg['overshoot_pct']:.3g} %, settling {_fmt(seg['settling_time_s'], ' s')}, "
                         f"ripple {seg['ripple_v']:.3g} V p-p, mean {seg['mean_v']:.4g} V")
    link = s.get("link", {})
    if "rtt" in link:
        r = link["rtt"]
        lines.append(f"link round trip: p50 {_fmt(r['p50_us'], ' us')}, p99 {_fmt(r['p99_us'], ' us')}, "
                     f"max {_fmt(r['max_us'], ' us')}; missed ticks {link['missed']}")
    if "lateness" in link:
        r = link["lateness"]
        lines.append(f"tick lateness: p50 {_fmt(r['p50_us'], ' us')}, p99 {_fmt(r['p99_us'], ' us')}, "
                     f"max {_fmt(r['max_us'], ' us')}, miss rate {link['miss_rate']:.3%}")
    ch = s.get("chains", {})
    for direction in ("up", "down"):
        st = ch.get(direction)
        if st and (st.get("delay_mean_s") is not None or st.get("lost")):
            mean_us = st["delay_mean_s"] * 1e6 if st["delay_mean_s"] is not None else None
            max_us = st["delay_max_s"] * 1e6 if st["delay_max_s"] is not None else None
            lines.append(f"link {direction}: delay mean {_fmt(mean_us, ' us')}, max {_fmt(max_us, ' us')}; "
                         f"lost {st['lost']}/{st['sent']} ({st['loss_rate']:.2%}), mean burst "
                         f"{_fmt(st['mean_burst'])}, duplicated {st['duplicated']}; "
                         f"ticks with no new frame: {ch.get(direction + '_missing', 0)}")
    sats = {k.removesuffix("_saturations"): v for k, v in ch.items() if k.endswith("saturations") and v}
    if sats:
        lines.append("saturations: " + ", ".join(f"{k} {v}" for k, v in sats.items()))
    dropped = {f"{r}.{k}": v for r, c in link.get("frames", {}).items() for k, v in c.items() if v}
    if dropped:
        lines.append("dropped frames: " + ", ".join(f"{k}={v}" for k, v in sorted(dropped.items())))
    if "flight" in s:
        from hil_bridge.analysis.flight import format_flight
        lines.extend(format_flight(s["flight"]))
    for f in s.get("faults", ()):
        end = "the end" if f["end_tick"] is None else f"tick {f['end_tick']}"
        lines.append(f"fault {f['fault']}: {_fault_text(f)}, tick {f['start_tick']} to {end}")
    lines.extend(f"warning: {w}" for w in s.get("warnings", ()))
    lines.append(f"exit {s['exit']['code']}: {s['exit']['reason']}")
    return "\n".join(lines)
