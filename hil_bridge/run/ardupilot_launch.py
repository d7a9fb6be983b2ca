"""``hil ardupilot``: the plant and an ArduCopter SITL build, started, supervised and stopped
together, and flown by a ground-station script (:mod:`hil_bridge.run.ardupilot_gcs`).

The plant runs as ``hil plant`` (ArduPilot's JSON backend on a free loopback UDP port); arducopter
runs in a scratch folder of the run (``RUN/ardupilot``: its eeprom.bin and logs) with
``--model JSON:127.0.0.1 --serial0 tcp:0 -I N --sim-port-out PORT`` and the stock copter
defaults. The run folder holds the plant record, events, ``ardupilot.log`` (its console),
``plant.log``, ``ardupilot-flight.json`` and ``summary.json``. At the end arducopter gets
SIGTERM and, after a grace period, SIGKILL (it keeps resending its last frame to a plant that
has gone); no process outlives the launcher.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil_bridge.analysis.summary import format_summary, summarize
from hil_bridge.config import Config
from hil_bridge.core.errors import ConfigError
from hil_bridge.core.exits import Exit
from hil_bridge.core.records import EventLog, load_record, read_events
from hil_bridge.link.endpoints import parse_address
from hil_bridge.run.ardupilot_gcs import FlightError, fly
from hil_bridge.run.autopilot import bindable
from hil_bridge.run.cores import StopFlag
from hil_bridge.run.launcher import auto_endpoint, write_config

BINARY = Path("build/sitl/bin/arducopter")
DEFAULTS = Path("Tools/autotest/default_params/copter.parm")
GRACE_S = 3.0
"""How long arducopter and the plant get to end after being asked, before SIGKILL."""
PLANT_START_S = 120.0
"""The longest the plant may take to bind its port (its imports and compiled kernels: seconds on a
loaded machine); ``link.connect_timeout_s`` counts from then, for arducopter's first frame."""
BASE_PORT = 5760
"""ArduPilot's SERIAL0 TCP port for instance 0 (5760 + 10 N for ``-I N``)."""


def find_build(directory: str | None, src: str) -> tuple[Path, Path]:
    """(arducopter binary, copter defaults) in an ArduPilot source tree built for SITL
    (``--ardupilot DIR`` or ``ARDUPILOT_SITL_DIR``); a ConfigError naming what is missing."""
    key = "--ardupilot" if directory else "ARDUPILOT_SITL_DIR"
    directory = directory or os.environ.get("ARDUPILOT_SITL_DIR")
    if not directory:
        raise ConfigError(src, "--ardupilot", "expected an ArduPilot source tree with a SITL copter build "
                          "(or ARDUPILOT_SITL_DIR set to one)")
    root = Path(directory)
    binary, defaults = root / BINARY, root / DEFAULTS
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        raise ConfigError(src, key, f"expected an ArduPilot build: no executable {binary} (build it in the "
                          "tree with ./waf configure --board sitl && ./waf copter)")
    if not defaults.is_file():
        raise ConfigError(src, key, f"expected ArduPilot's source tree: no {defaults}")
    return binary, defaults


def check_ports(cfg: Config, endpoint: str, instance: int) -> None:
    """The plant's UDP port and arducopter's TCP ports (SERIAL0..2: base, base + 2, base + 4)
    free, or a ConfigError naming the one in use."""
    port = parse_address(endpoint).port
    if not bindable(socket.SOCK_DGRAM, port):
        raise ConfigError(cfg.source, "link.endpoint", f"expected a free UDP port; {endpoint} is in use")
    base = BASE_PORT + 10 * instance
    for p in (base, base + 2, base + 4):
        if not bindable(socket.SOCK_STREAM, p):
            raise ConfigError(cfg.source, "--instance", f"expected an instance whose ports are free; TCP {p} "
                              f"(arducopter -I {instance}) is in use")


def _stop(p: subprocess.Popen[bytes], first: int) -> None:
    """Ask ``p`` (a process group leader) to end with ``first``; SIGKILL its group after GRACE_S."""
    if p.poll() is None:
        try:
            os.killpg(p.pid, first)
            p.wait(timeout=GRACE_S)
        except (subprocess.TimeoutExpired, ProcessLookupError):
            pass
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait()


def flight_figures(run_dir: Path, flight: dict[str, Any], altitude_m: float) -> dict[str, Any]:
    """Ground truth over the flight's phases, from the plant record (its t is ArduPilot's clock: one
    frame per step, from its first frame)."""
    rec = load_record(run_dir / "plant")
    t, z = rec["t_s"], rec["z"]
    ev = flight["events"]
    some = len(z) > 0
    out: dict[str, Any] = {"time_to_arm_s": ev.get("armed"),
                           "max_altitude_m": float(z.max()) if some else None,
                           "max_north_m": float(rec["y"].max()) if some else None,
                           "max_east_m": float(rec["x"].max()) if some else None}
    if "hold_start" in ev and "hold_end" in ev:
        hold = (t >= ev["hold_start"]) & (t <= ev["hold_end"])
        if hold.any():
            err = z[hold] - altitude_m
            drift = np.hypot(rec["x"][hold] - rec["x"][hold][0], rec["y"][hold] - rec["y"][hold][0])
            out["hold"] = {"seconds": float(ev["hold_end"] - ev["hold_start"]),
                           "altitude_error_max_m": float(np.abs(err).max()),
                           "altitude_error_rms_m": float(np.sqrt(np.mean(err ** 2))),
                           "horizontal_drift_max_m": float(drift.max())}
    if "disarmed" in ev and len(z):
        end = t <= ev["disarmed"]
        top = int(np.argmax(z))
        down = np.nonzero(z[top:] <= 0.0)[0]  # the touchdown: the first row on the ground after the top
        touch = top + int(down[0]) if len(down) and down[0] > 0 else None
        out["landed"] = {"z_m": float(z[end][-1]), "vz_m_s": float(rec["vz"][end][-1]),
                         "touchdown_speed_m_s": None if touch is None else float(abs(rec["vz"][touch - 1])),
                         "touchdown_s": None if touch is None else float(t[touch]),
                         "disarmed_s": ev["disarmed"]}
    return out


def launch(cfg: Config, run_dir: Path, directory: str | None, plan: str, instance: int, speedup: float,
           altitude_m: float, hold_s: float, wall_timeout_s: float) -> int:
    """Start the plant and arducopter, fly ``plan`` (or wait for the plant's end with ``none``),
    stop both, summarise. Returns the exit code."""
    binary, defaults = find_build(directory, cfg.source)
    endpoint = auto_endpoint(cfg, private=True) if cfg.link.endpoint == "auto" else cfg.link.endpoint
    check_ports(cfg, endpoint, instance)
    config_path = write_config(cfg, run_dir)
    events = EventLog(run_dir / "events.jsonl", "launcher")
    stop = StopFlag()
    stop.install()
    scratch = run_dir / "ardupilot"
    scratch.mkdir()
    procs: list[tuple[subprocess.Popen[bytes], int]] = []
    code, reason = int(Exit.FAILED), "did not finish"
    flight: dict[str, Any] | None = None
    mavlink = f"tcp:127.0.0.1:{BASE_PORT + 10 * instance}"
    start = time.monotonic()
    try:
        with open(run_dir / "plant.log", "wb") as log:
            plant = subprocess.Popen([sys.executable, "-m", "hil_bridge.cli", "plant", str(config_path),
                                      "--endpoint", endpoint, "--out", str(run_dir), "--quiet"],
                                     stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        procs.append((plant, signal.SIGINT))
        while not any(e["event"] == "started" and e["source"] == "plant" for e in read_events(run_dir)):
            if plant.poll() is not None or stop.set or time.monotonic() - start > PLANT_START_S:
                raise FlightError("the plant did not start: " + (run_dir / "plant.log").read_text()[-500:])
            time.sleep(0.05)
        argv = [str(binary.resolve()), "--model", "JSON:127.0.0.1", "--serial0", "tcp:0", "--speedup",
                f"{speedup:g}", "--defaults", str(defaults.resolve()), "-I", str(instance),
                "--sim-port-out", str(parse_address(endpoint).port)]
        with open(run_dir / "ardupilot.log", "wb") as log:
            ardupilot = subprocess.Popen(argv, cwd=scratch, stdout=log, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, start_new_session=True)
        procs.append((ardupilot, signal.SIGTERM))
        events.emit("started", argv=argv, plant_pid=plant.pid, ardupilot_pid=ardupilot.pid, mavlink=mavlink)
        if plan == "none":
            print(f"ardupilot: MAVLink on {mavlink}; the plant runs {cfg.run.duration_s:g} s", flush=True)
            while plant.poll() is None and ardupilot.poll() is None and not stop.set:
                time.sleep(0.1)
            code = plant.wait() if plant.poll() is not None else int(Exit.INTERRUPTED)
            reason = "the plant ran its duration" if code == 0 else "stopped before the plant's end"
        else:
            def gone() -> str:
                if stop.set:
                    return f"interrupted by {stop.signal}"
                if plant.poll() is not None:
                    node = run_dir / "plant.node.json"
                    said = str(json.loads(node.read_text()).get("reason", "")) if node.exists() else ""
                    return f"the plant exited {plant.poll()}" + (f": {said}" if said else "")
                if ardupilot.poll() is not None:
                    return f"arducopter exited {ardupilot.poll()} (see ardupilot.log)"
                return ""
            try:
                result = fly(mavlink, plan, altitude_m, hold_s, wall_timeout_s, gone)
                flight = result.as_dict()
                done = "mission done" if plan == "mission" else "held"
                code, reason = int(Exit.OK), f"{plan} flown: armed, {done}, landed and disarmed"
            except FlightError as exc:
                code, reason = int(Exit.PEER_LOST), f"flight failed: {exc}"
                if exc.flight is not None:
                    body = json.dumps(exc.flight.as_dict(), indent=1)
                    (run_dir / "ardupilot-flight.json").write_text(body + "\n")
    except FlightError as exc:
        code, reason = int(Exit.PEER_LOST), str(exc)
    finally:
        for p, sig in reversed(procs):
            _stop(p, sig)
        events.emit("stopped", code=code, reason=reason, wall_s=time.monotonic() - start)
    summary = summarize(run_dir, cfg.run.mode, cfg.run.control_rate_hz, cfg.run.name, cfg.hash,
                        (code, reason))
    if flight is not None:
        (run_dir / "ardupilot-flight.json").write_text(json.dumps(flight, indent=1) + "\n")
        summary["ardupilot_flight"] = flight_figures(run_dir, flight, altitude_m)
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(format_summary(summary))
    if "ardupilot_flight" in summary:
        print("ardupilot flight: " + json.dumps(summary["ardupilot_flight"]))
    print(f"record: {run_dir}")
    if code:
        print(f"hil ardupilot: {reason}", file=sys.stderr)
    return code
