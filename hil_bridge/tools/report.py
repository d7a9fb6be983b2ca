"""``hil report``: the summary of a run and its PNG plots."""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; no screen needed
import matplotlib.pyplot as plt
import numpy as np

from hil_bridge.analysis.compare import run_folder
from hil_bridge.analysis.plots import save_figure
from hil_bridge.analysis.summary import format_summary, summarize
from hil_bridge.core.errors import ConfigError
from hil_bridge.core.records import RECORDS, Record, load_record


def plot_path(plant: Record, ctrl: Record, n: int, path: Path) -> Path | None:
    if not all(c in plant for c in ("x", "y", "z")) or "x_ref" not in ctrl:
        return None
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(ctrl["x_ref"][:n], ctrl["y_ref"][:n], ctrl["z_ref"][:n], "k--", lw=1, label="reference")
    ax.plot(plant["x"][:n], plant["y"][:n], plant["z"][:n], "C0", lw=1.2, label="flown")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend()
    return save_figure(fig, path)


def plot_errors(plant: Record, ctrl: Record, n: int, path: Path) -> Path | None:
    axes = [c[:-4] for c in ctrl.groups.get("references", ()) if c.endswith("_ref") and c[:-4] in plant]
    if not axes:
        return None
    fig, subs = plt.subplots(len(axes), 1, figsize=(7, 1.8 * len(axes)), sharex=True, squeeze=False)
    t = plant["t_s"][:n]
    for ax, name in zip(subs[:, 0], axes):
        ax.plot(t, ctrl[f"{name}_ref"][:n] - plant[name][:n], lw=1)
        ax.set_ylabel(f"e_{name} [{plant.unit(name)}]")
        ax.grid(alpha=0.3)
    subs[-1, 0].set_xlabel("t [s]")
    fig.suptitle("tracking error (reference - truth)")
    return save_figure(fig, path)


def plot_commands(plant: Record, n: int, path: Path) -> Path | None:
    cols = list(plant.groups.get("extras", ())) or list(plant.groups.get("inputs", ()))
    if not cols:
        return None
    fig, ax = plt.subplots(figsize=(7, 3.2))
    t = plant["t_s"]  # every row, the safe-state row after a fault included
    for c in cols:
        ax.plot(t, plant[c], lw=0.8, label=c)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"[{plant.unit(cols[0])}]")
    ax.set_title("actuator commands")
    ax.legend(ncol=4, fontsize=8)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_timing(plant: Record, n: int, path: Path) -> Path | None:
    rtt = plant["rtt_ns"][:n]
    late = plant["lateness_ns"][:n]
    if not (rtt > 0).any():
        return None  # an offline run has no link
    fig, subs = plt.subplots(1, 2, figsize=(9, 3.2))
    for ax, v, title in ((subs[0], rtt, "link round trip"), (subs[1], late, "tick lateness")):
        v = v[v >= 0] / 1000.0
        if v.size and v.max() > 0:
            ax.hist(v, bins=np.logspace(np.log10(max(v.min(), 0.1)), np.log10(v.max() + 1), 60))
            ax.set_xscale("log")
        ax.set_xlabel("us")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_view(plant: Record, ctrl: Record, n: int, path: Path, window_s: float = 0.05) -> Path | None:
    """Truth (plant) against view (controller, after the chain) over the run's last ``window_s``."""
    names = [c for c in ctrl.groups.get("inputs", ()) if c in plant]
    if not names or n < 2:
        return None
    cols = 3
    rows = math.ceil(len(names) / cols)
    fig, subs = plt.subplots(rows, cols, figsize=(10, 1.9 * rows), squeeze=False)
    t = plant["t_s"][:n]
    keep = t >= t[-1] - window_s
    for ax, name in zip(subs.flat, names):
        truth, view = plant[name][:n], ctrl[name][:n]
        ax.step(t[keep], truth[keep], where="post", lw=1, label="truth")
        ax.step(t[keep], view[keep], where="post", lw=1, label="view")
        ax.set_title(f"{name} [{plant.unit(name)}]  max|view-truth| {np.abs(view - truth).max():.3g}",
                     fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(subs.flat)[len(names):]:
        ax.axis("off")
    subs[0, 0].legend(fontsize=7)
    fig.suptitle(f"truth against the controller's view, last {window_s * 1000:g} ms")
    return save_figure(fig, path)


def plot_flight(plant: Record, flight: dict[str, Any], n: int, path: Path) -> Path | None:
    """Ground truth (x east, y north, z up) through an autopilot's flight, its phases marked."""
    if not all(c in plant for c in ("x", "y", "z")) or n < 2:
        return None
    fig, ax = plt.subplots(figsize=(8, 3.6))
    t = plant["t_s"][:n]
    for c in ("x", "y", "z"):
        ax.plot(t, plant[c][:n], lw=1, label=f"{c} [m]")
    for p in flight.get("phases", []):
        if p["name"] in ("preflight_pass", "armed", "at_altitude", "hold_end", "land_sent", "landed",
                         "disarmed", "item_reached", "mission_started"):
            ax.axvline(p["virtual_s"], color="0.6", lw=0.6, ls=":")
            ax.text(p["virtual_s"], ax.get_ylim()[1], p["name"], rotation=90, va="top", ha="right",
                    fontsize=6)
    ax.set_xlabel("t [s] (simulated)")
    ax.set_title(f"{flight.get('script', 'flight')}: ground truth")
    ax.legend(fontsize=8, loc="center left")
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_delays(summary: dict[str, Any], path: Path) -> Path | None:
    chains = summary.get("chains", {})
    hists = {d: chains[d]["delay_hist"] for d in ("up", "down") if chains.get(d, {}).get("delay_hist")}
    if not hists:
        return None
    fig, subs = plt.subplots(1, len(hists), figsize=(4.5 * len(hists), 3.2), squeeze=False)
    for ax, (direction, h) in zip(subs[0], hists.items()):
        edges = np.asarray(h["edges_s"]) * 1e6
        ax.stairs(h["counts"], edges, fill=True)
        st = chains[direction]
        ax.set_title(f"link {direction}: lost {st['lost']} of {st['sent']}", fontsize=9)
        ax.set_xlabel("emulated delay [us]")
        ax.grid(alpha=0.3)
    return save_figure(fig, path)


def resummarize(run: Path) -> dict[str, Any]:
    """Recompute ``summary.json`` from the records and the run's ``config.toml``.

    So a folder assembled from two machines (each node's record copied in) gets one summary.
    """
    cfg = tomllib.loads((run / "config.toml").read_text())
    offline = (run / "offline.node.json").exists()
    return summarize(run, "offline" if offline else cfg["run"]["mode"], cfg["run"]["control_rate_hz"],
                     cfg["run"]["name"])


def report(run: Path) -> Iterator[str]:
    """Yield the summary text, then the path of each plot written into ``run``.

    ``run`` must hold the plant's record and its ``config.toml``, and the controller's record
    unless an autopilot was the controller (``flight.json``, from ``hil px4``); otherwise a
    ConfigError names the folder and what it lacks, before anything is written."""
    autopilot = (run / "flight.json").is_file()
    run_folder(run, needs=("plant",) if autopilot else RECORDS)
    if not (run / "config.toml").is_file():
        raise ConfigError(str(run), "(folder)", "expected a run folder holding config.toml (the run's "
                          "resolved configuration, written by hil run and hil sim)")
    previous = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    summary = resummarize(run)
    if "exit" in previous:  # the supervisor's verdict knows more than the node files
        summary["exit"] = previous["exit"]
        summary["config_hash"] = previous.get("config_hash", summary["config_hash"])
        (run / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    yield format_summary(summary)
    plant = load_record(run / "plant")
    if autopilot:
        n = min(int(summary["ticks"]), len(plant))
        figures = [plot_flight(plant, json.loads((run / "flight.json").read_text()), n, run / "flight.png"),
                   plot_commands(plant, n, run / "commands.png"), plot_timing(plant, n, run / "timing.png")]
        ctrl = None
    else:
        ctrl = load_record(run / "controller")
        n = min(int(summary["ticks"]), len(plant), len(ctrl))
        figures = [plot_path(plant, ctrl, n, run / "path3d.png"),
                   plot_errors(plant, ctrl, n, run / "errors.png"),
                   plot_commands(plant, n, run / "commands.png"), plot_timing(plant, n, run / "timing.png"),
                   plot_view(plant, ctrl, n, run / "view.png"), plot_delays(summary, run / "delays.png")]
    for made in figures:
        if made is not None:
            yield str(made)
    from hil_bridge.analysis.summary import plant_class
    from hil_bridge.core.protocols import Plots, hook
    plots = hook(plant_class(run), Plots)
    if plots is not None:  # a plant's own plots (the filter's spectrum against IEEE 519, ...)
        for path in plots.plots(plant, ctrl, summary, run):
            yield str(path)
