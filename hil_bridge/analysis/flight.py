"""Figures of an autopilot's flight (``hil px4``): the ground station's phases (``flight.json``)
read against the plant's ground truth. Positions in the plant's frame: x east, y north, z up (m)."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from hil_bridge.core.records import Record, load_record, read_events

EARTH_RADIUS_M = 6_378_137.0  # as hil_bridge.run.px4's


def _phase(flight: dict[str, Any], name: str) -> dict[str, Any] | None:
    return next((p for p in flight["phases"] if p["name"] == name), None)


def _origin_shift(run_dir: Path, home: list[float] | None) -> tuple[float, float, float]:
    """Where the autopilot's home is in the plant's frame (east, north, up from its origin, m)."""
    try:
        origin = tomllib.loads((run_dir / "config.toml").read_text())["plant"]["px4"]["home"]
    except (OSError, KeyError, tomllib.TOMLDecodeError):
        return (0.0, 0.0, 0.0)
    if not home:
        return (0.0, 0.0, 0.0)
    lat0 = math.radians(origin["lat_deg"])
    north = math.radians(home[0] - origin["lat_deg"]) * EARTH_RADIUS_M
    east = math.radians(home[1] - origin["lon_deg"]) * EARTH_RADIUS_M * math.cos(lat0)
    return (east, north, home[2] - origin["alt_m"])


def _window(rec: Record, start_s: float, end_s: float) -> np.ndarray:
    t = rec["t_s"]
    return (t >= start_s) & (t <= end_s)


def flight_figures(run_dir: Path) -> dict[str, Any] | None:
    """The flight's figures, or None if ``run_dir`` holds no ``flight.json``."""
    path = run_dir / "flight.json"
    if not path.exists():
        return None
    flight = json.loads(path.read_text())
    out: dict[str, Any] = {"script": flight["script"], "completed": flight["completed"],
                           "reason": flight["reason"]}
    lockstep = next((e["tick"] for e in read_events(run_dir) if e.get("event") == "lockstep"), None)
    out["lockstep_from_tick"] = lockstep
    pre = _phase(flight, "preflight_pass")
    if pre is not None:
        out["preflight_pass"] = {"virtual_s": pre["virtual_s"], "wall_s": pre["wall_s"]}
    end = _phase(flight, "disarmed")
    if pre is not None and end is not None and end["wall_s"] > pre["wall_s"]:
        out["realtime_factor"] = (end["virtual_s"] - pre["virtual_s"]) / (end["wall_s"] - pre["wall_s"])
        out["flight_virtual_s"] = end["virtual_s"] - pre["virtual_s"]
        out["flight_wall_s"] = end["wall_s"] - pre["wall_s"]
    if not (run_dir / "plant.json").exists():
        return out
    rec = load_record(run_dir / "plant", mmap=True)
    if len(rec) == 0:
        return out
    shift = _origin_shift(run_dir, flight.get("home"))
    alt = flight.get("takeoff_alt_m")
    hold_from, hold_to = _phase(flight, "at_altitude"), _phase(flight, "hold_end")
    if alt is not None and hold_from is not None and hold_to is not None:
        w = _window(rec, hold_from["virtual_s"], hold_to["virtual_s"])
        if w.any():
            e = rec["z"][w] - (alt + shift[2])
            x, y = rec["x"][w], rec["y"][w]
            drift = np.hypot(x - x[0], y - y[0])
            out["hold"] = {"target_m": alt, "seconds": hold_to["virtual_s"] - hold_from["virtual_s"],
                           "mean_z_m": float(rec["z"][w].mean()), "max_abs_error_m": float(np.abs(e).max()),
                           "rms_error_m": float(np.sqrt(np.mean(e * e))),
                           "max_horizontal_drift_m": float(drift.max())}
    land, landed = _phase(flight, "land_sent"), _phase(flight, "landed")
    armed = _phase(flight, "armed")
    if land is not None and landed is not None:
        after = rec["t_s"] >= land["virtual_s"]
        down = np.flatnonzero(after & (rec["z"] <= 0.0))
        touch = int(down[0]) if down.size else None
        start = int(np.flatnonzero(_window(rec, armed["virtual_s"], math.inf))[0]) if armed else 0
        landing: dict[str, Any] = {"land_to_landed_s": landed["virtual_s"] - land["virtual_s"]}
        if end is not None:
            landing["land_to_disarmed_s"] = end["virtual_s"] - land["virtual_s"]
        if touch is not None:
            w = _window(rec, rec["t_s"][touch] - 0.5, rec["t_s"][touch])
            landing["touchdown_s"] = float(rec["t_s"][touch])
            landing["touchdown_speed_m_s"] = float(np.abs(rec["vz"][w]).max())
            landing["offset_from_takeoff_m"] = float(math.hypot(rec["x"][touch] - rec["x"][start],
                                                                rec["y"][touch] - rec["y"][start]))
        out["landing"] = landing
    if flight.get("waypoints"):
        t_ok = rec["t_s"] >= (armed["virtual_s"] if armed else 0.0)
        pts = np.column_stack([rec["x"], rec["y"], rec["z"]])[t_ok]
        wps = []
        for north, east, up in flight["waypoints"]:
            target = np.array([east + shift[0], north + shift[1], up + shift[2]])
            d = np.linalg.norm(pts - target, axis=1)
            wps.append({"north_m": north, "east_m": east, "up_m": up, "closest_m": float(d.min()),
                        "closest_at_s": float(rec["t_s"][t_ok][int(d.argmin())])})
        out["waypoints"] = wps
        out["items_reached"] = flight.get("reached", [])
    return out


def format_flight(f: dict[str, Any]) -> list[str]:
    lines = [f"flight ({f['script']}): {'completed' if f['completed'] else 'NOT completed: ' + f['reason']}"
             + (f"; lockstep from tick {f['lockstep_from_tick']}" if f.get("lockstep_from_tick") is not None
                else "")]
    if "preflight_pass" in f:
        p = f["preflight_pass"]
        lines.append(f"  pre-flight checks passed at {p['virtual_s']:.2f} s simulated, "
                     f"{p['wall_s']:.2f} s wall")
    if "hold" in f:
        h = f["hold"]
        lines.append(f"  hold at {h['target_m']:g} m for {h['seconds']:.1f} s: max |z error| "
                     f"{h['max_abs_error_m']:.3f} m, rms {h['rms_error_m']:.3f} m, horizontal drift "
                     f"{h['max_horizontal_drift_m']:.3f} m")
    if "landing" in f:
        g = f["landing"]
        speed = g.get("touchdown_speed_m_s")
        disarmed = g.get("land_to_disarmed_s")
        lines.append(f"  landing: landed {g['land_to_landed_s']:.1f} s after the command"
                     + (f", disarmed after {disarmed:.1f} s" if disarmed is not None else "")
                     + (f"; touchdown at {speed:.2f} m/s, {g['offset_from_takeoff_m']:.2f} m from the "
                        "take-off point" if speed is not None else ""))
    for i, w in enumerate(f.get("waypoints", [])):
        lines.append(f"  waypoint {i + 1} ({w['north_m']:g} N, {w['east_m']:g} E, {w['up_m']:g} up): "
                     f"closest {w['closest_m']:.2f} m at {w['closest_at_s']:.1f} s")
    if "realtime_factor" in f:
        lines.append(f"  flight {f['flight_virtual_s']:.1f} s simulated in {f['flight_wall_s']:.1f} s wall: "
                     f"real-time factor {f['realtime_factor']:.2f}")
    return lines
