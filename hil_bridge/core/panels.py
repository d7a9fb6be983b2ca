"""The page's panels: a title and the signals it draws, each ``ROLE.COLUMN`` of a node's record
row (or ``ROLE.*GROUP``, every column of that record group).

A config chooses them with ``[[live.panels]]`` tables (:class:`PanelSpec`), checked like every
other section (:func:`checked_panels`). With no ``[live]`` section the plant's defaults apply,
kept here and nowhere else (:data:`PANELS`, :data:`GENERIC` for any other plant); a default
signal a run does not have is left out.

Kinds: ``lines`` (strip charts against time), ``xy`` (pairs of signals drawn as a path: a top
view), and ``thd``: the THD of each signal (%) over its last ``cycles`` whole cycles of the
fundamental, computed by the view's server from contiguous rows it asks the node for
(:mod:`hil_bridge.live.tap`, op ``window``) with the summary's own code
(:mod:`hil_bridge.analysis.power`), shown as a number and a strip against ``limit_pct``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from hil_bridge.core.errors import ConfigError
from hil_bridge.core.tables import build

ROLES = ("plant", "controller")
KINDS = ("lines", "xy", "thd")
MAX_SIGNALS = 12
"""Signals one panel draws at most (beyond that a chart is unreadable)."""
MAX_PANELS = 32
THD_MAX_SAMPLES = 1 << 16
"""Values of one THD window ((signals + the tick) x ticks) at most: the node sends them in one message
(8 bytes each, 512 KiB), once per window, off its tick's regular path."""


@dataclass(frozen=True)
class PanelSpec:
    """One ``[[live.panels]]`` table."""

    title: str
    signals: tuple[str, ...]
    """``ROLE.COLUMN`` (ROLE: plant or controller) or ``ROLE.*GROUP``; for ``xy``, pairs (x, y)."""
    kind: str = field(default="lines", metadata={"choices": KINDS})
    fundamental_hz: float = field(default=0.0, metadata={"min": 0.0})
    """``thd``: the fundamental's frequency (Hz); 0: the plant's ``plant.source.frequency_hz``."""
    cycles: int = field(default=10, metadata={"min": 1, "max": 100})
    """``thd``: whole cycles of the fundamental per window (IEC 61000-4-7: 10 at 50 Hz)."""
    limit_pct: float = field(default=5.0, metadata={"min_exclusive": 0.0})
    """``thd``: the limit line drawn on the strip (%); IEEE 519's 5 % TDD limit by default."""


_QUAD_AXES = ("x", "y", "z")

PANELS: dict[str, list[dict[str, Any]]] = {
    "quadrotor": [
        {"title": "position against reference (m)",
         "signals": [f"plant.{a}" for a in _QUAD_AXES] + [f"controller.{a}_ref" for a in _QUAD_AXES]},
        {"title": "truth against the controller's view (m, rad)",
         "signals": ["plant.x", "controller.x", "plant.phi", "controller.phi"]},
        {"title": "attitude (rad)",
         "signals": ["plant.phi", "plant.theta", "plant.psi", "controller.psi_ref"]},
        {"title": "rotor speeds (rad/s)", "signals": ["plant.w1", "plant.w2", "plant.w3", "plant.w4"]},
        {"title": "commands (N, N m)", "signals": ["controller.U1", "controller.U2", "controller.U3",
                                                   "controller.U4"]},
        {"title": "top view: path against reference (m)", "kind": "xy",
         "signals": ["plant.x", "plant.y", "controller.x_ref", "controller.y_ref"]},
    ],
    "sapf": [
        {"title": "source voltage v_s (V)", "signals": ["plant.v_s"]},
        {"title": "currents i_s, i_L (A)", "signals": ["plant.i_s", "plant.i_L"]},
        {"title": "DC bus Vc (V)", "signals": ["plant.Vc", "controller.Vc"]},
        {"title": "THD of i_s, i_L over the last 10 cycles (%)", "kind": "thd",
         "signals": ["plant.i_s", "plant.i_L"]},
        {"title": "command", "signals": ["controller.u"]},
    ],
}
"""The default panels by plant (its registry name); any other plant gets :data:`GENERIC`."""

GENERIC: list[dict[str, Any]] = [
    {"title": "plant state", "signals": ["plant.*state"]},
    {"title": "commands", "signals": ["controller.*outputs"]},
]


def _signal_problem(signal: str, columns: Mapping[str, Sequence[str]],
                    groups: Mapping[str, Mapping[str, Sequence[str]]], kind: str) -> str | None:
    role, dot, col = signal.partition(".")
    if not dot or role not in ROLES:
        return f"expected ROLE.COLUMN with ROLE plant or controller, got {signal!r}"
    if col.startswith("*"):
        if kind != "lines":
            return f"expected single columns in a {kind} panel, got the group {signal!r}"
        known = ", ".join(f"*{g}" for g in groups.get(role, {}))
        return None if col[1:] in groups.get(role, {}) else \
            f"expected one of the {role}'s record groups ({known or 'none'}), got {signal!r}"
    if col not in columns.get(role, ()):
        known = ", ".join(columns.get(role, ())) or "none: this run has no such record"
        return f"expected a column of the {role}'s record ({known}), got the unknown signal {signal!r}"
    return None


def checked_panels(raw: Any, columns: Mapping[str, Sequence[str]],
                   groups: Mapping[str, Mapping[str, Sequence[str]]], resolved: Mapping[str, Any],
                   control_rate_hz: float, src: str) -> list[PanelSpec]:
    """The ``[live]`` section ``raw`` (None: absent) checked against a run's record ``columns``
    and ``groups`` by role; a problem is a :class:`ConfigError` naming ``live.panels[i].KEY``.
    Absent, the plant's defaults (``resolved["plant"]["model"]``), less the signals this run does
    not have."""
    plant = str(resolved.get("plant", {}).get("model", ""))
    if raw is None:
        return _defaults(plant, columns, groups, resolved, control_rate_hz, src)
    if not isinstance(raw, dict):
        raise ConfigError(src, "live", f"expected a table, got {raw!r}")
    for key in raw:
        if key != "panels":
            raise ConfigError(src, f"live.{key}", "unknown key (expected one of: panels)")
    tables = raw.get("panels")
    if not isinstance(tables, list) or not tables:
        raise ConfigError(src, "live.panels", "expected one or more [[live.panels]] tables, each with a "
                          f"title and signals, got {tables!r}")
    if len(tables) > MAX_PANELS:
        raise ConfigError(src, "live.panels", f"expected at most {MAX_PANELS} panels, got {len(tables)}")
    out = []
    for i, table in enumerate(tables):
        key = f"live.panels[{i}]"
        if not isinstance(table, dict):
            raise ConfigError(src, key, f"expected a table with a title and signals, got {table!r}")
        spec: PanelSpec = build(PanelSpec, table, key, src)
        if not spec.title.strip():
            raise ConfigError(src, f"{key}.title", "expected a non-empty title")
        if not spec.signals:
            raise ConfigError(src, f"{key}.signals", "expected at least one signal (ROLE.COLUMN): an empty "
                              "panel shows nothing")
        if len(spec.signals) > MAX_SIGNALS:
            raise ConfigError(src, f"{key}.signals", f"expected at most {MAX_SIGNALS} signals, got "
                              f"{len(spec.signals)}")
        if spec.kind == "xy" and len(spec.signals) % 2:
            raise ConfigError(src, f"{key}.signals", "expected pairs (x, y) of signals for kind = \"xy\", "
                              f"got {len(spec.signals)} signals")
        for j, s in enumerate(spec.signals):
            problem = _signal_problem(s, columns, groups, spec.kind)
            if not problem and spec.kind == "thd" and s.split(".")[0] != spec.signals[0].split(".")[0]:
                problem = (f"expected signals of one node in a thd panel (its window comes from one "
                           f"node's rows): {spec.signals[0]!r} and {s!r}")
            if problem:
                raise ConfigError(src, f"{key}.signals[{j}]", problem)
        out.append(_thd_checked(spec, key, resolved, control_rate_hz, src) if spec.kind == "thd" else spec)
    return out


def _thd_checked(spec: PanelSpec, key: str, resolved: Mapping[str, Any], control_rate_hz: float,
                 src: str) -> PanelSpec:
    """A THD panel with its fundamental set, and a window the node can send."""
    f0 = spec.fundamental_hz
    if not f0:
        source = resolved.get("plant", {}).get("source", {})
        f0 = source.get("frequency_hz", 0.0) if isinstance(source, Mapping) else 0.0
        if not isinstance(f0, (int, float)) or isinstance(f0, bool) or f0 <= 0:
            raise ConfigError(src, f"{key}.fundamental_hz", "expected the fundamental's frequency (Hz, > 0): "
                              "this plant has no plant.source.frequency_hz to take it from")
    ticks = round(spec.cycles * control_rate_hz / f0)
    samples = ticks * (len(spec.signals) + 1)  # as the tap sends them: the tick column too
    if ticks < 2 * spec.cycles or samples > THD_MAX_SAMPLES:
        raise ConfigError(src, f"{key}.cycles", f"expected a window of 2 to {THD_MAX_SAMPLES} samples "
                          f"((signals + the tick) x ticks at {control_rate_hz:g} Hz): {spec.cycles} cycles "
                          f"of {f0:g} Hz x ({len(spec.signals)} signals + 1) are {samples}")
    return dataclasses.replace(spec, fundamental_hz=float(f0))


def default_panels(plant: str, resolved: Mapping[str, Any], control_rate_hz: float) -> list[PanelSpec]:
    """The plant's default panels as they stand (the page leaves out what a run lacks); a THD
    panel without a fundamental to take from ``resolved`` is left out."""
    return _defaults(plant, None, {}, resolved, control_rate_hz, "(default panels)")


def _defaults(plant: str, columns: Mapping[str, Sequence[str]] | None,
              groups: Mapping[str, Mapping[str, Sequence[str]]], resolved: Mapping[str, Any],
              control_rate_hz: float, src: str) -> list[PanelSpec]:
    out = []
    for i, table in enumerate(PANELS.get(plant, GENERIC)):
        spec: PanelSpec = build(PanelSpec, table, f"(default panels of {plant}).panels[{i}]", src)
        if columns is None:
            if spec.kind == "thd":
                try:
                    spec = _thd_checked(spec, "", resolved, control_rate_hz, src)
                except ConfigError:
                    continue
            out.append(spec)
            continue
        fine = {s for s in spec.signals if _signal_problem(s, columns, groups, spec.kind) is None}
        if spec.kind == "xy":  # whole pairs (x, y) only
            kept = tuple(s for pair in zip(spec.signals[::2], spec.signals[1::2]) if fine.issuperset(pair)
                         for s in pair)
        else:
            kept = tuple(s for s in spec.signals if s in fine)
        if not kept:
            continue
        spec = dataclasses.replace(spec, signals=kept)
        if spec.kind == "thd":
            try:
                spec = _thd_checked(spec, "", resolved, control_rate_hz, src)
            except ConfigError:
                continue  # a default THD panel this run cannot feed is left out
        out.append(spec)
    return out


def page_panels(panels: Sequence[PanelSpec]) -> list[dict[str, Any]]:
    """The panels as the page reads them (``/panels``)."""
    return [dataclasses.asdict(p) | {"signals": list(p.signals)} for p in panels]


def resolved_panels(panels: Sequence[PanelSpec]) -> dict[str, Any]:
    """The ``[live]`` section as a run's ``config.toml`` keeps it."""
    return {"panels": [dataclasses.asdict(p) | {"signals": list(p.signals)} for p in panels]}
