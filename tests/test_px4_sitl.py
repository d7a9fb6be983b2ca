"""``hil px4``: our plant, a PX4 SITL instance and our ground station, supervised as one run.

The flights need a PX4 SITL build (``PX4_SITL_DIR``, see the README's *Connecting PX4*) and skip
without one. What needs no PX4 runs everywhere: bad input, a "PX4" that never connects (a
script that ignores SIGTERM), the plant's free-run before an autopilot's first answer, and
``hil report`` on a run folder with no controller record.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from conftest import CONFIGS, ROOT, events, hil, hil_process, wait_for
from hil_bridge.core.records import load_record
from hil_bridge.link.mavlink_codec import MavlinkCodec

SITL = CONFIGS / "px4-sitl.toml"
PX4_DIR = os.environ.get("PX4_SITL_DIR", "")
needs_px4 = pytest.mark.skipif(not PX4_DIR, reason="PX4_SITL_DIR is not set: no PX4 SITL build to fly "
                               "(build one as the README's 'Connecting PX4' says, then export "
                               "PX4_SITL_DIR=.../build/px4_sitl_default)")
FLIGHT_TIMEOUT_S = 600


def alive(marker: str) -> list[str]:
    """Command lines of live processes that contain ``marker`` (what ``ps`` shows)."""
    out = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True, check=True).stdout
    return [line for line in out.splitlines() if marker in line and "ps -eo" not in line]


def fake_build(tmp_path: Path, script: str) -> Path:
    """A folder shaped like a PX4 SITL build whose bin/px4 runs ``script`` (bash)."""
    build = tmp_path / "fake_px4_build"
    (build / "bin").mkdir(parents=True)
    (build / "etc" / "init.d-posix").mkdir(parents=True)
    (build / "etc" / "init.d-posix" / "rcS").write_text("")
    (build / "parameters.json").write_text(json.dumps({"parameters": [{"name": "MPC_THR_HOVER"}]}))
    px4 = build / "bin" / "px4"
    px4.write_text("#!/bin/bash\n" + script)
    px4.chmod(0o755)
    return build


# -- bad input (no PX4 needed) -----------------------------------------------------------------

def test_a_folder_that_is_not_a_px4_build_is_refused(tmp_path: Path) -> None:
    (tmp_path / "notpx4").mkdir()
    r = hil_process("px4", str(SITL), "--px4", str(tmp_path / "notpx4"), "--out", str(tmp_path / "run"))
    assert r.returncode == 2, r.stderr
    assert "--px4" in r.stderr and "bin/px4" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "run").exists()  # nothing was started


def test_no_build_given_names_the_variable(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "PX4_SITL_DIR"}
    r = subprocess.run([sys.executable, "-m", "hil_bridge.cli", "px4", str(SITL)], capture_output=True,
                       text=True, timeout=60, cwd=ROOT, env=env)
    assert r.returncode == 2 and "PX4_SITL_DIR" in r.stderr, r.stderr


def test_a_bad_parameter_file_and_a_bad_mission_are_refused(tmp_path: Path) -> None:
    build = fake_build(tmp_path, "exit 0\n")
    params = tmp_path / "p.params"
    params.write_text("# comment\nMPC_THR_HOVER 0.3\nNO_SUCH_PARAM 1\n")
    r = hil_process("px4", str(SITL), "--px4", str(build), "--params", str(params))
    assert r.returncode == 2 and "line 3 (NO_SUCH_PARAM)" in r.stderr and str(params) in r.stderr, r.stderr
    params.write_text("MPC_THR_HOVER fast\n")
    r = hil_process("px4", str(SITL), "--px4", str(build), "--params", str(params))
    assert r.returncode == 2 and "expected a number" in r.stderr, r.stderr
    mission = tmp_path / "m.toml"
    mission.write_text("waypoints = [[1.0, 2.0]]\n")
    r = hil_process("px4", str(SITL), "--px4", str(build), "--mission", str(mission))
    assert r.returncode == 2 and "waypoints" in r.stderr and str(mission) in r.stderr, r.stderr


def test_an_instance_whose_port_is_in_use_is_refused(tmp_path: Path) -> None:
    build = fake_build(tmp_path, "exit 0\n")
    with socket.socket() as holder:  # a listener on some instance's simulator port
        instance = next(i for i in range(9, -1, -1) if _can_listen(holder, 4560 + i))
        r = hil_process("px4", str(SITL), "--px4", str(build), "--instance", str(instance),
                        "--out", str(tmp_path / "run"))
    assert r.returncode == 2, r.stderr
    assert "--instance" in r.stderr and f"TCP port {4560 + instance}" in r.stderr, r.stderr
    assert not (tmp_path / "run").exists()
    from hil_bridge.run.autopilot import reservation_path
    assert not reservation_path(instance).exists()  # the hold taken to look at it is not left behind


def test_an_instance_reservation_is_exclusive_and_leaves_no_file() -> None:
    """``hil px4``'s hold on an instance (an flock on /tmp/hil-px4-instance-N.lock): a second
    hold on it is refused while the first lasts, and releasing it removes the file."""
    from hil_bridge.core.errors import ConfigError
    from hil_bridge.run.autopilot import reservation_path, reserve_instance
    held = reserve_instance(None)
    path = reservation_path(held.instance)
    try:
        assert path.exists()
        with pytest.raises(ConfigError, match=f"instance {held.instance} is reserved by another hil px4"):
            reserve_instance(held.instance)
    finally:
        held.release()
    assert not path.exists()
    again = reserve_instance(held.instance)  # free again
    again.release()
    assert not path.exists()


def _can_listen(sock: socket.socket, port: int) -> bool:
    try:
        sock.bind(("127.0.0.1", port))
    except OSError:
        return False
    sock.listen(1)
    return True


def test_a_px4_that_never_connects_fails_the_run_and_is_killed(tmp_path: Path) -> None:
    """A "PX4" that ignores SIGTERM and never connects: the run fails with the plant's reason
    (exit 3, no autopilot within the connect timeout), and the process is SIGKILLed: ``ps``
    shows nothing of it afterwards, and PX4's /tmp files of its instance are gone."""
    build = fake_build(tmp_path, "trap '' TERM INT\necho booting\nwhile true; do sleep 0.2; done\n")
    run = tmp_path / "run"
    r = hil_process("px4", str(SITL), "--px4", str(build), "--out", str(run),
                    "--set", "link.connect_timeout_s=2.0", timeout=120)
    assert r.returncode == 3, r.stdout + r.stderr
    assert "no autopilot" in r.stderr and "2 s" in r.stderr, r.stderr
    assert alive(str(build)) == []
    stops = {e["role"]: e["how"] for e in events(run) if e["event"] == "stopping"}
    assert stops["px4"].startswith("killed (SIGKILL) after ignoring SIGTERM"), stops
    instance = next(e["instance"] for e in events(run) if e["event"] == "launch")
    assert not Path(f"/tmp/px4-sock-{instance}").exists() and not Path(f"/tmp/px4_lock-{instance}").exists()
    assert (run / "px4.log").read_text().startswith("booting")  # the console log is kept


# -- the plant's side: free-run before the first answer, hil report without a controller ------

def test_free_run_steps_are_not_missed_ticks_and_report_needs_no_controller(tmp_path: Path) -> None:
    """An autopilot that answers only from the 40th HIL_SENSOR on: the 39 steps before are the
    plant's free-run (PX4 booting), not misses; ``missed`` is 0 and lockstep starts where the
    first answer came. ``hil report`` then works on the folder with the flight's phases."""
    port = _free_port()
    run = tmp_path / "run"
    plant = subprocess.Popen([sys.executable, "-m", "hil_bridge.cli", "plant", str(SITL), "--out", str(run),
                              "--endpoint", f"tcp:127.0.0.1:{port}", "--set", "run.duration_s=3.0",
                              "--set", "link.connect_timeout_s=20.0"], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    answered: list[int] = []
    try:
        wait_for(lambda: _connectable(port), 30, "the plant to listen")
        thread = threading.Thread(target=_late_autopilot, args=(port, 40, answered), daemon=True)
        thread.start()
        _, err = plant.communicate(timeout=120)
        thread.join(10)
    finally:
        if plant.poll() is None:
            plant.kill()
            plant.communicate()
    assert plant.returncode == 0, err
    lockstep = next(e["tick"] for e in events(run) if e["event"] == "lockstep")
    assert lockstep >= 39  # the first answer is to the 40th step (or later, if it came late)
    assert answered[0] == 39 * 1_000_000 // 250  # the 40th step's time (250 Hz), answered first
    summary = json.loads((run / "summary.json").read_text())
    assert summary["link"]["missed"] == 0
    rec = load_record(run / "plant")
    assert rec["missed"].sum() == 0
    assert (rec["rtt_ns"][:lockstep] == -1).all() and (rec["rtt_ns"][lockstep:] > 0).all()
    # hil report on a folder with the plant's record and a flight, no controller record
    (run / "flight.json").write_text(json.dumps({
        "script": "takeoff-hold-land", "completed": False, "reason": "a test", "home": None, "phases": [
            {"name": "preflight_pass", "virtual_s": 0.2, "wall_s": 0.5},
            {"name": "disarmed", "virtual_s": 0.9, "wall_s": 1.0}]}))
    r = hil("report", str(run))
    assert r.returncode == 0, r.stderr
    assert (run / "flight.png").exists() and "pre-flight checks passed at 0.20 s" in r.stdout


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _connectable(port: int) -> bool:
    """Whether the plant listens, without connecting (a connection would be its autopilot)."""
    with open("/proc/net/tcp") as f:
        return any(line.split()[1].endswith(f":{port:04X}") and line.split()[3] == "0A" for line in f)


def _late_autopilot(port: int, first: int, answered: list[int]) -> None:
    """Connect, ignore the first ``first - 1`` HIL_SENSORs, then answer each one."""
    codec = MavlinkCodec(1, 1, peer_system_id=1)
    with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
        seen = 0
        while True:
            data = s.recv(65536)
            if not data:
                return
            for m in codec.parse(data):
                if m.get_type() != "HIL_SENSOR":
                    continue
                seen += 1
                if seen >= first:
                    s.sendall(codec.hil_actuator_controls(m.time_usec, [0.0] * 4, armed=False))
                    answered.append(m.time_usec)


# -- real PX4 SITL -----------------------------------------------------------------------------

def fly(tmp_path: Path, name: str, *args: str) -> tuple[Path, dict]:  # type: ignore[type-arg]
    run = tmp_path / name
    r = hil_process("px4", str(SITL), "--px4", PX4_DIR, "--out", str(run), *args, timeout=FLIGHT_TIMEOUT_S)
    assert r.returncode == 0, r.stdout + r.stderr
    assert alive(f"-w {run}/px4") == []  # no PX4 left behind
    return run, json.loads((run / "summary.json").read_text())


@needs_px4
def test_px4_takes_off_holds_and_lands(tmp_path: Path) -> None:
    """Stock parameters, the Iris: pre-flight passes, it arms, climbs to PX4's take-off
    altitude, holds 5 s within 0.15 m, lands near where it took off and disarms; the run folder
    holds what the README lists, and hil report works on it."""
    run, s = fly(tmp_path, "thl", "--hold", "5")
    f = s["flight"]
    assert f["completed"] and f["lockstep_from_tick"] > 0
    assert f["hold"]["target_m"] == pytest.approx(2.5) and f["hold"]["max_abs_error_m"] < 0.15
    assert f["hold"]["seconds"] >= 5.0 and f["hold"]["max_horizontal_drift_m"] < 0.3
    assert f["landing"]["offset_from_takeoff_m"] < 0.5 and f["landing"]["touchdown_speed_m_s"] < 1.5
    assert s["link"]["missed"] == 0
    rtt = load_record(run / "plant")["rtt_ns"]
    assert (rtt[f["lockstep_from_tick"]:-1] > 0).all()  # each lockstep step answered (the last row:
    # the motors made safe at the end)
    for name in ("plant.json", "plant.tlog", "gcs.tlog", "px4.log", "flight.json", "config.toml",
                 "flight.png"):
        assert (run / name).exists(), name
    assert list((run / "px4" / "log").rglob("*.ulg"))  # PX4's own log, in its scratch folder
    z = load_record(run / "plant")["z"]
    assert z.max() == pytest.approx(2.5, abs=0.15) and abs(z[-1]) < 0.01
    r = hil("report", str(run))
    assert r.returncode == 0 and "flight (takeoff-hold-land): completed" in r.stdout, r.stderr


@needs_px4
def test_px4_flies_a_mission_uploaded_over_the_mission_protocol(tmp_path: Path) -> None:
    """Three waypoints 4 m apart at 3 m: each is passed within 1 m (PX4's acceptance radius,
    0.5 m here, plus its turn), every item is reported reached, and it lands at home."""
    mission = tmp_path / "square.toml"
    mission.write_text("acceptance_radius_m = 0.5\nwaypoints = [[4.0, 0.0, 3.0], [4.0, 4.0, 3.0], "
                       "[0.0, 4.0, 3.0]]\n")
    run, s = fly(tmp_path, "mission", "--mission", str(mission))
    f = s["flight"]
    assert f["completed"], f["reason"]
    assert [round(w["closest_m"] < 1.0) for w in f["waypoints"]] == [1, 1, 1], f["waypoints"]
    assert set(f["items_reached"]) >= {1, 2, 3}  # take-off is item 0, the landing item 4
    rec = load_record(run / "plant")
    assert np.hypot(rec["x"][-1], rec["y"][-1]) < 1.0 and abs(rec["z"][-1]) < 0.01


@needs_px4
def test_two_px4_flights_with_the_same_seed(tmp_path: Path) -> None:
    """Lockstep determinism with a real PX4. Our side is deterministic: the plant's sensor stream
    is bit-identical in both runs until PX4's motor commands first differ. PX4's are not the same
    flight step for step: its boot and the ground station's commands fall on steps set by the
    wall clock (the plant free-runs at real time until PX4's first answer, and commands come
    over UDP while the plant steps on). Aligned at lift-off, the two flights agree within
    centimetres (seen: 3 to 9 cm; bound 0.25 m): PX4's control is the same, started at another
    step and another state of its estimators."""
    runs = [fly(tmp_path, f"seed{i}", "--hold", "5", "--set", "run.seed=7") for i in range(2)]
    recs = [load_record(run / "plant") for run, _ in runs]
    first_cmd = [int(np.argmax((np.column_stack([r[f"m{i}"] for i in range(1, 5)]) != 0).any(axis=1)))
                 for r in recs]
    sensors = [_sensor_stream(run) for run, _ in runs]
    same = min(first_cmd)
    assert same > 0 and sensors[0][:same + 1] == sensors[1][:same + 1]
    liftoff = [int(np.argmax(r["z"] > 0.01)) for r in recs]
    window = 15 * 250  # 15 s of 4 ms steps: the climb, the hold and the start of the descent
    paths = [np.column_stack([r["x"], r["y"], r["z"]])[k:k + window] for r, k in zip(recs, liftoff)]
    n = min(len(p) for p in paths)
    gap = np.abs(paths[0][:n] - paths[1][:n]).max(axis=0)
    report = {"lockstep_from_tick": [s["flight"]["lockstep_from_tick"] for _, s in runs],
              "first_motor_command_tick": first_cmd, "liftoff_tick": liftoff,
              "max_abs_gap_after_liftoff_m": [float(g) for g in gap], "identical_sensor_steps": same + 1}
    print(json.dumps(report))
    assert gap.max() < 0.25


def _sensor_stream(run: Path) -> list[bytes]:
    """The payloads of the plant's HIL_SENSOR messages, in order."""
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(str(run / "plant.tlog"), dialect="common")
    out = []
    while (m := log.recv_match(type="HIL_SENSOR")) is not None:
        out.append(bytes(m.get_payload()))
    return out
