"""Our controller flies our plant over PX4's simulator interface, end to end over real TCP."""

from __future__ import annotations

import json
import os
import signal
import socket
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from conftest import CONFIGS, Processes, connect_autopilot, events, hil, node_pid, record_rows, wait_for
from controller_node.quadrotor_pid import QuadrotorPidCascade
from hil_bridge.core.airframes import GeoOrigin
from hil_bridge.core.records import load_record
from hil_bridge.link.mavlink_codec import MavlinkCodec
from hil_bridge.run.px4 import truth_from_state
from plant_node.multirotor import MultirotorInitial, MultirotorParams, MultirotorPlant, Px4Spec

MAV = CONFIGS / "quadrotor-pid-mavlink.toml"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_ground_truth_survives_the_trip_through_hil_state_quaternion() -> None:
    """Plant state -> HIL_STATE_QUATERNION -> our measurement: within MAVLink's resolution
    (degE7 about 1.1 cm, mm, cm/s, float32 quaternion)."""
    plant = MultirotorPlant({"params": MultirotorParams(), "initial": MultirotorInitial(), "px4": Px4Spec()},
                            0.004, 4, np.random.default_rng(0))
    x = [3.0, -2.0, 5.0, 0.1, -0.2, 1.0, 1.5, -0.5, 0.3, 0.05, -0.04, 0.2] + [600.0] * 4
    s = plant.px4_sample(x, [0.7] * 4)
    sim, ap = MavlinkCodec(1, 51), MavlinkCodec(1, 1)
    wire = sim.hil_state_quaternion(0, s["quaternion"], s["rates_frd"], s["truth"], s["accel_frd_mg"])
    (msg,) = ap.parse(wire)
    truth = truth_from_state(msg, GeoOrigin(lat_deg=47.397742, lon_deg=8.545594, alt_m=488.0))
    y = QuadrotorPidCascade.from_truth(truth)
    assert y[0:3] == pytest.approx(x[0:3], abs=0.012)
    assert y[3:6] == pytest.approx(x[3:6], abs=1e-6)
    assert y[6:9] == pytest.approx(x[6:9], abs=0.006)
    assert y[9:12] == pytest.approx(x[9:12], abs=1e-6)


def test_our_controller_flies_our_plant_over_mavlink(tmp_path: Path) -> None:
    """Take-off to 2.5 m and hold, in 4 ms lockstep steps; the tlog decodes with pymavlink's
    reader and holds one HIL_SENSOR and one answer per step, GPS at 10 Hz, one heartbeat."""
    run = tmp_path / "run"
    r = hil("run", str(MAV), "--out", str(run), "--set", "run.duration_s=8.0")
    assert r.returncode == 0, r.stderr
    plant = load_record(run / "plant")
    ctrl = load_record(run / "controller")
    hold = (plant["t_s"] > 5.5) & (plant["t_s"] < 8.0)  # climb ends at 5 s
    assert np.abs(plant["z"][hold] - 2.5).max() < 0.03  # within 3 cm: MAVLink's cm resolution, ample
    assert np.abs(plant["x"]).max() < 0.05 and len(ctrl) > 1900
    log = mavutil.mavlink_connection(str(run / "plant.tlog"), dialect="common")
    seen: Counter[str] = Counter()
    usec: dict[str, list[int]] = {}
    while (m := log.recv_match()) is not None:
        seen[m.get_type()] += 1
        if hasattr(m, "time_usec"):
            usec.setdefault(m.get_type(), []).append(m.time_usec)
    assert seen["HIL_SENSOR"] == seen["HIL_STATE_QUATERNION"] == 2000
    assert seen["HIL_GPS"] == 80 and seen["HEARTBEAT"] == 1
    assert set(np.diff(usec["HIL_SENSOR"])) == {4000}  # 250 Hz of simulated time
    assert set(np.diff(usec["HIL_GPS"])) == {100_000}  # 10 Hz
    assert seen["HIL_ACTUATOR_CONTROLS"] == 2000
    assert sorted(usec["HIL_ACTUATOR_CONTROLS"]) == usec["HIL_SENSOR"]  # one answer per step, same time


def test_the_autopilot_disappearing_stops_the_plant(tmp_path: Path, procs: Processes) -> None:
    run = tmp_path / "run"
    launcher = procs.start("run", str(MAV), "--out", str(run), "--set", "run.duration_s=600.0")
    wait_for(lambda: record_rows(run, "plant") > 300 and node_pid(run, "controller"), 60, "the flight")
    os.kill(node_pid(run, "controller"), signal.SIGKILL)  # type: ignore[arg-type]
    _, err = launcher.communicate(timeout=30)
    assert launcher.returncode != 0 and "controller process failed (killed by SIGKILL)" in err
    node = json.loads((run / "plant.node.json").read_text())
    assert node["exit_code"] == 3 and "autopilot closed the connection" in node["reason"]
    assert load_record(run / "plant")["m1"][-1] == 0.0  # its last row: motors off
    assert any(e["event"] == "stopped" for e in events(run) if e["source"] == "plant")


def test_garbage_and_foreign_systems_on_the_port_are_counted(tmp_path: Path, procs: Processes) -> None:
    """No autopilot answers: the plant free-runs (paced at real time) for its 0.5 s, counts
    what arrived instead (bytes that are not MAVLink, a message whose CRC fails, a heartbeat
    from system 42), and fails: lockstep was never reached."""
    port, out = free_port(), tmp_path / "plant"
    plant = procs.start("plant", str(MAV), "--endpoint", f"tcp:127.0.0.1:{port}", "--out", str(out),
                        "--set", "run.duration_s=0.5")
    deadline = time.monotonic() + 30
    while True:
        try:
            sock = socket.create_connection(("127.0.0.1", port), timeout=1)
            break
        except OSError:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    corrupted = bytearray(MavlinkCodec(1, 1).heartbeat())
    corrupted[12] ^= 0xFF  # a payload byte: the CRC no longer matches
    with sock:
        sock.sendall(bytes(range(0, 0xFD)) + bytes(corrupted) + MavlinkCodec(42, 1).heartbeat())
        _, err = plant.communicate(timeout=30)
    assert plant.returncode == 3 and "lockstep never reached" in err
    frames = json.loads((out / "plant.node.json").read_text())["frames"]
    assert frames.get("foreign") == 1 and frames.get("bad_crc_or_garbage", 0) >= 2
    assert len(load_record(out / "plant")) == 125 + 1  # every step (motors off), then the safe state


def px4_like_autopilot(port: int, steps: int, thrust: float) -> list[int]:
    """Behaves as PX4 does on this interface, written with pymavlink's mavutil alone: connects
    as the client, sends one heartbeat, answers each HIL_SENSOR with one HIL_ACTUATOR_CONTROLS of
    the same time_usec (armed, lockstep), and drops the connection after ``steps`` answers."""
    conn = connect_autopilot(port, 30)
    answered = []
    while len(answered) < steps:
        m = conn.recv_match(type="HIL_SENSOR", blocking=True, timeout=10)
        assert m is not None, "the simulator went silent"
        conn.mav.hil_actuator_controls_send(m.time_usec, [thrust] * 4 + [0.0] * 12, 129, 1)
        answered.append(m.time_usec)
    conn.close()
    return answered


def test_a_px4_like_autopilot_drives_the_plant_in_lockstep(tmp_path: Path, procs: Processes) -> None:
    """An independent pymavlink autopilot at 1.1 times the hover command: the plant steps once
    per answer (lockstep), climbs, and stops with exit 3 when the autopilot hangs up, its record
    and tlog kept."""
    port, out = free_port(), tmp_path / "plant"
    plant = procs.start("plant", str(MAV), "--endpoint", f"tcp:127.0.0.1:{port}", "--out", str(out),
                        "--set", "run.duration_s=600.0", "--set", "link.timeout_s=1.0")
    hover = MultirotorParams().hover_command()
    answered = px4_like_autopilot(port, 500, 1.1 * hover)
    _, err = plant.communicate(timeout=30)
    assert plant.returncode == 3 and "autopilot closed the connection" in err
    assert answered == [k * 4000 for k in range(500)]  # every step, in order, none skipped
    rec = load_record(out / "plant")
    assert len(rec) >= 500 and rec["z"][499] > 0.1  # it flew on the autopilot's commands
    assert rec["m1"][-1] == 0.0  # and its last row is the safe state
    assert (out / "plant.tlog").stat().st_size > 100_000
    # The lockstep's own span, for the bench's real-time factor: from the first answer (a step
    # of the free-run while the autopilot connected) to the last step answered, the 500th.
    node = json.loads((out / "plant.node.json").read_text())
    lock = node["lockstep"]
    assert 0 <= lock["tick"] < 500 and lock["tick"] + lock["steps"] == node["ticks"] == 500
    assert 0 < lock["wall_s"] < node["wall_s"] and lock["began_unix_s"] < lock["ended_unix_s"]


def test_realtime_mode_paces_the_steps_at_the_wall_clock(tmp_path: Path) -> None:
    run = tmp_path / "run"
    r = hil("run", str(MAV), "--out", str(run), "--mode", "realtime", "--set", "run.duration_s=1.0")
    assert r.returncode == 0, r.stderr
    s = json.loads((run / "summary.json").read_text())
    assert s["ticks"] == 250 and s["link"]["lateness"]["n"] == 250
    assert s["wall_s"] >= 0.99  # 250 steps of 4 ms cannot take less than about 1 s
