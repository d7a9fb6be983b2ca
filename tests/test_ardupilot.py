"""ArduPilot's JSON physics backend without ArduPilot: the wire, the airframe, and the plant node
against a UDP peer of our own on loopback that speaks as ArduPilot does."""

from __future__ import annotations

import json
import math
import os
import re
import socket
import struct
import subprocess
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from conftest import CONFIGS, Processes, events, outcome, wait_for
from hil_bridge.core.airframes import ardupilot_motor_order
from hil_bridge.core.constants import GRAVITY_M_S2
from hil_bridge.core.records import load_record
from hil_bridge.link.ardupilot_json import MAGIC_16, MAGIC_32, FrameCounter, encode_state, parse_servo
from plant_node.multirotor import ArduPilotSpec, MultirotorInitial, MultirotorParams, MultirotorPlant, Px4Spec

AP = CONFIGS / "ardupilot-sitl.toml"
RATE = 1200


def servo(count: int, pwm: int = 1000, magic: int = MAGIC_16, rate: int = RATE) -> bytes:
    channels = 32 if magic == MAGIC_32 else 16
    return struct.pack(f"<HHI{channels}H", magic, rate, count, *([pwm] * 4 + [0] * (channels - 4)))


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ap_plant(cfg: str = "ardupilot-sitl.toml") -> MultirotorPlant:
    """The config's airframe, built as the node builds it."""
    from hil_bridge import config
    c = config.load(CONFIGS / cfg, [])
    return MultirotorPlant(c.plant.parts, c.dt_s, c.substeps, np.random.default_rng(0))


def test_servo_packets_are_read_and_bad_ones_counted() -> None:
    counters: Counter[str] = Counter()
    p16 = parse_servo(servo(7, 1500), counters)
    assert p16 is not None and len(servo(7)) == 40
    assert (p16.frame_rate_hz, p16.frame_count, p16.pwm_us[:5]) == (RATE, 7, (1500, 1500, 1500, 1500, 0))
    p32 = parse_servo(servo(8, 1200, MAGIC_32), counters)
    assert p32 is not None and len(p32.pwm_us) == 32 and p32.frame_count == 8
    assert parse_servo(b"\x1a\x48" * 3, counters) is None  # bad_length
    assert parse_servo(struct.pack("<HHI16H", 1234, RATE, 1, *[0] * 16), counters) is None  # bad_magic
    assert parse_servo(struct.pack("<HHI32H", MAGIC_16, RATE, 1, *[0] * 32), counters) is None  # 72 B
    assert counters == {"bad_length": 1, "bad_magic": 2}


def test_frame_counts_sorted_into_new_repeated_stale_and_lost() -> None:
    counters: Counter[str] = Counter()
    f = FrameCounter(counters)
    assert [f.classify(n) for n in (0, 0, 1, 4, 2, 5)] == ["new", "repeat", "new", "new", "stale", "new"]
    assert counters == {"repeated": 1, "lost": 2, "stale": 1}


def test_state_line_is_what_ardupilots_parser_reads() -> None:
    """SIM_JSON.cpp finds ``"key":`` with strstr and reads ``[%f, %f, %f]`` right after it, in
    the last line between two newlines: compact JSON, framed by newlines, every field there."""
    plant = ap_plant()
    x = [3.0, -2.0, 5.0, 0.1, -0.2, 1.0, 1.5, -0.5, 0.3, 0.05, -0.04, 0.2] + [600.0] * 4
    line = encode_state(12.5, plant.ardupilot_state(x, [0.6] * 4))
    assert line.startswith(b"\n") and line.endswith(b"\n") and line.count(b"\n") == 2
    text = line.decode().strip()
    num = r"-?\d+(\.\d+)?(e-?\d+)?"
    for key, n in (("gyro", 3), ("accel_body", 3), ("position", 3), ("velocity", 3), ("quaternion", 4)):
        assert re.search(rf'"{key}":\[{",".join([num] * n)}\]', text), key
    assert re.search(rf'"timestamp":{num}', text)
    body = json.loads(text)
    assert body["timestamp"] == 12.5
    assert body["position"] == pytest.approx([-2.0, 3.0, -5.0])  # ENU (3, -2, 5) is NED (-2, 3, -5)
    assert body["velocity"] == pytest.approx([-0.5, 1.5, -0.3])
    w, qx, qy, qz = body["quaternion"]
    assert w * w + qx * qx + qy * qy + qz * qz == pytest.approx(1.0)


def test_at_rest_the_imu_reads_gravity_up_and_no_rotation() -> None:
    plant = ap_plant()
    s = plant.ardupilot_state(plant.initial_state(), plant.safe_input())
    assert s["accel_body"] == pytest.approx((0.0, 0.0, -GRAVITY_M_S2))
    assert s["gyro"] == pytest.approx((0.0, 0.0, 0.0)) and s["position"] == pytest.approx((0.0, 0.0, 0.0))
    # facing north (psi = pi/2 in ENU) is ArduPilot's yaw 0: the identity quaternion
    x = plant.initial_state()
    x[5] = math.pi / 2
    assert plant.ardupilot_state(x, plant.safe_input())["quaternion"] == pytest.approx((1.0, 0.0, 0.0, 0.0))


def test_motor_order_follows_ardupilots_tables() -> None:
    # "+": 1 right, 2 left (counter-clockwise, -1 here), 3 front, 4 back (clockwise)
    plus = ardupilot_motor_order((0.0, 0.0, 0.35, -0.35), (-0.35, 0.35, 0.0, 0.0), (-1, -1, 1, 1), "plus")
    assert plus == [0, 1, 2, 3]
    # the Iris in PX4's order, ArduPilot's quad X numbering too; its arms are not at 45 degrees
    p = MultirotorParams()
    iris = [(math.degrees(math.atan2(-y, x))) for x, y in zip(p.rotor_x_m, p.rotor_y_m)]
    assert all(abs(abs(a) % 90 - 45) > 1 for a in iris)  # the Iris is not square: no match
    with pytest.raises(ValueError, match="motor 1 of a quad x"):
        ardupilot_motor_order(p.rotor_x_m, p.rotor_y_m, p.rotor_yaw_sign, "x")
    r = 0.25
    square_x = ((r, -r, r, -r), (-r, r, r, -r), (-1, -1, 1, 1))  # PX4's order on a square frame
    assert ardupilot_motor_order(*square_x, "x") == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="motor 1 of a quad plus"):
        ardupilot_motor_order(*square_x, "plus")


def test_hover_throttle_of_the_airframe_is_copter_parms() -> None:
    """MOT_THST_HOVER 0.39: at that linearised thrust ArduPilot's PWM carries the 3 kg."""
    plant = ap_plant()
    spec = plant.ardupilot
    e = spec.thrust_expo
    c = (-(1 - e) + math.sqrt((1 - e) ** 2 + 4 * e * 0.39)) / (2 * e)  # (1-e)c + e c^2 = 0.39
    pwm = 1000 + (spec.spin_min + c * (spec.spin_max - spec.spin_min)) * 1000
    u = plant.from_ardupilot([round(pwm)] * 4 + [0] * 12)
    p = plant.params
    thrust = sum(p.thrust_coeff_n_s2 * (ui * p.rotor_speed_max_rad_s) ** 2 for ui in u)
    assert thrust == pytest.approx(p.mass_kg * GRAVITY_M_S2, rel=0.005)
    assert plant.from_ardupilot([1000] * 16) == [0.0] * 4 and plant.from_ardupilot([65535] * 16) == [1.0] * 4
    one = plant.from_ardupilot([1000, 1000, 1700, 1000] + [0] * 12)
    assert one[2] > 0 and one[0] == one[1] == one[3] == 0  # servo 3 is the front rotor (index 2)


def test_spec_defaults_are_ardupilots_sitl_motor() -> None:
    spec = ArduPilotSpec()
    assert spec.throttle(1150) == 0.0 and spec.throttle(1950) == 1.0
    assert spec.throttle(1550) == pytest.approx(0.5)
    plant = MultirotorPlant({"params": MultirotorParams(), "initial": MultirotorInitial(), "px4": Px4Spec()},
                            1 / RATE, 1, np.random.default_rng(0))
    assert plant.ardupilot == spec


class FakeArduPilot:
    """A UDP peer that sends servo packets as ArduPilot does and reads the JSON answers."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(10.0)
        self.port = port

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, ("127.0.0.1", self.port))

    def frame(self, data: bytes) -> tuple[bytes, dict[str, object]]:
        self.send(data)
        reply, _ = self.sock.recvfrom(65536)
        return reply, json.loads(reply)

    def close(self) -> None:
        self.sock.close()


def start_plant(procs: Processes, run: Path, port: int, *sets: str) -> subprocess.Popen[str]:
    p = procs.start("plant", str(AP), "--endpoint", f"udpin:127.0.0.1:{port}", "--out", str(run),
                    "--set", "run.duration_s=0.01", *[a for s in sets for a in ("--set", s)])
    wait_for(lambda: any(e["event"] == "started" for e in events(run)) or p.poll() is not None, 60,
             "the plant to bind its port")
    return p


def test_plant_steps_once_per_new_frame_and_counts_the_rest(tmp_path: Path, procs: Processes) -> None:
    """12 frames of 1/1200 s: a repeated frame is answered with the same state and no step, lost
    frames are counted and cost one step, garbage, stale and foreign packets get no answer."""
    run, port = tmp_path / "run", free_udp_port()
    plant = start_plant(procs, run, port)
    ap, other = FakeArduPilot(port), FakeArduPilot(port)
    try:
        times = []
        _, s0 = ap.frame(servo(0, 1000))
        times.append(s0["timestamp"])
        r1, s1 = ap.frame(servo(1, 1700))
        times.append(s1["timestamp"])
        again, _ = ap.frame(servo(1, 1700))  # ArduPilot resending: the same answer, byte for byte
        assert again == r1
        _, s = ap.frame(servo(4, 1700))  # frames 2 and 3 lost: one step
        times.append(s["timestamp"])
        ap.send(b"\x00" * 7)  # bad_length
        ap.send(struct.pack("<HHI16H", 4321, RATE, 5, *[1500] * 16))  # bad_magic
        ap.send(struct.pack("<HHI32H", MAGIC_16, RATE, 5, *[1500] * 32))  # bad_magic
        ap.send(servo(2, 1700))  # stale
        other.send(servo(5, 2000))  # foreign
        for n in range(5, 14):  # the next answer is the next step's: none of those was answered
            _, s = ap.frame(servo(n, 1700, MAGIC_32 if n == 5 else MAGIC_16))
            times.append(s["timestamp"])
        assert plant.wait(timeout=30) == 0, plant.communicate()[1]
    finally:
        ap.close()
        other.close()
    assert np.diff(times) == pytest.approx([1 / RATE] * 11) and times[0] == pytest.approx(1 / RATE)
    out = outcome(run)
    assert out["ticks"] == 12 and out["reason"] == "completed"
    assert out["frames"] == {"repeated": 1, "lost": 2, "bad_length": 1, "bad_magic": 2, "stale": 1,
                             "foreign": 1}
    rec = load_record(run / "plant")
    assert len(rec) == 12 and list(rec["tick"]) == list(range(12))
    assert rec["m1"][0] == 0.0 and rec["m1"][1] == pytest.approx(ArduPilotSpec().speed_command(1700))
    summary = json.loads((run / "summary.json").read_text())
    assert summary["link"]["frames"]["plant"]["lost"] == 2
    assert [e["ardupilot_hz"] for e in events(run) if e["event"] == "frame_rate"] == [RATE]


def test_an_ardupilot_that_never_connects_fails_within_the_connect_timeout(tmp_path: Path,
                                                                           procs: Processes) -> None:
    run, port = tmp_path / "run", free_udp_port()
    plant = start_plant(procs, run, port, "link.connect_timeout_s=1.0")
    ap = FakeArduPilot(port)
    try:
        ap.send(b"garbage")
        assert plant.wait(timeout=30) == 3
    finally:
        ap.close()
    err = plant.communicate()[1]
    assert "no servo packet from ArduPilot within 1 s" in err and "bad_length 1" in err


def test_a_port_in_use_is_refused(tmp_path: Path, procs: Processes) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        plant = start_plant(procs, tmp_path / "run", port)
        assert plant.wait(timeout=30) == 5
        assert f"udpin:127.0.0.1:{port} cannot be bound" in plant.communicate()[1]


def free_instance() -> int:
    """An arducopter instance (-I N) whose TCP ports (5760 + 10 N ...) are free here."""
    for n in range(40, 100):
        ports = [5760 + 10 * n + k for k in (0, 2, 4)]
        try:
            for port in ports:
                with socket.socket() as s:
                    s.bind(("127.0.0.1", port))
        except OSError:
            continue
        return n
    raise AssertionError("no free arducopter instance")


def test_a_folder_that_is_not_an_ardupilot_build_is_refused(tmp_path: Path) -> None:
    from conftest import hil
    r = hil("ardupilot", str(AP), "--ardupilot", str(tmp_path), "--out", str(tmp_path / "run"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    binary = tmp_path / "build/sitl/bin/arducopter"
    assert f"--ardupilot: expected an ArduPilot build: no executable {binary}" in r.stderr
    assert not (tmp_path / "run").exists()


def test_an_arducopter_that_never_connects_is_stopped_and_reported(tmp_path: Path, procs: Processes) -> None:
    """A build whose arducopter never sends a frame and ignores SIGTERM: the run fails (exit 3)
    with the plant's reason within its connect timeout, and the process is killed, not left."""
    tree = tmp_path / "tree"
    (tree / "build/sitl/bin").mkdir(parents=True)
    (tree / "Tools/autotest/default_params").mkdir(parents=True)
    (tree / "Tools/autotest/default_params/copter.parm").write_text("")
    fake = tree / "build/sitl/bin/arducopter"
    fake.write_text("#!/bin/sh\ntrap '' TERM\nwhile :; do sleep 1; done\n")
    fake.chmod(0o755)
    run = tmp_path / "run"
    p = procs.start("ardupilot", str(AP), "--ardupilot", str(tree), "--out", str(run), "--instance",
                    str(free_instance()), "--set", "link.endpoint=\"auto\"",
                    "--set", "link.connect_timeout_s=2.0")
    assert p.wait(timeout=60) == 3
    err = p.communicate()[1]
    assert "flight failed: the plant exited 3: no servo packet from ArduPilot within 2 s" in err
    started = next(e for e in events(run) if e["source"] == "launcher" and e["event"] == "started")
    with pytest.raises(ProcessLookupError):
        os.kill(int(started["ardupilot_pid"]), 0)  # type: ignore[call-overload]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["exit"]["code"] == 3


# The bench on ArduPilot's path: faults and the link's impairments on the JSON state, by tick.
# The state answering frame k is tick k + 1's, stamped (k + 1) / 1200 s.
FRAMES = 24
SENSOR_AND_MOTOR_FAULTS = """
[[faults]]
kind = "sensor"
sensor = "imu"
mode = "bias"
bias = [0.5, -0.5, 1.0, 0.01, 0.02, -0.03]
start_tick = 3
end_tick = 6

[[faults]]
kind = "gps_jump"
offset_ned_m = [3.0, -2.0, 0.0]
start_tick = 5
end_tick = 9

[[faults]]
kind = "sensor"
sensor = "imu"
mode = "stuck"
start_tick = 8
end_tick = 11

[[faults]]
kind = "sensor"
sensor = "imu"
mode = "noise"
noise_std = [0.2]
start_tick = 12
end_tick = 14

[[faults]]
kind = "sensor"
sensor = "gps"
mode = "noise"
noise_std = [0.5, 0.0]
start_tick = 15
end_tick = 17

[[faults]]
kind = "motor"
motor = 1
efficiency = 0.0
start_tick = 19
end_tick = 22
"""
LINK = """
[link.up]
delay_s = 0.0025                    # 3 ticks of 1/1200 s

[[faults]]
kind = "link"
direction = "up"
start_tick = 10
end_tick = 13

[[faults]]
kind = "link"
direction = "down"
start_tick = 16
end_tick = 24
"""


def ap_config(tmp_path: Path, text: str, name: str = "ap.toml") -> Path:
    path = tmp_path / name
    path.write_text(AP.read_text() + text)
    return path


def cut_at_16(frame: int) -> int:
    """Climb power, cut to idle from frame 16 (so that a lost command shows)."""
    return 1700 if frame < 16 else 1100


AIRBORNE = ("plant.initial.position_m=[0.0, 0.0, 10.0]", "plant.initial.rotors_at_hover=true")
"""At 10 m, hovering: the rotors' speeds, and so the IMU, change from the first frame."""


def fly_frames(procs: Processes, run: Path, cfg: Path = AP,
               pwm_of: Callable[[int], int] = lambda n: 1700) -> dict[int, bytes]:
    """The plant's answer to each of FRAMES frames from a fake ArduPilot (PWM ``pwm_of(frame)`` on
    servos 1-4), by the tick it is stamped."""
    port = free_udp_port()
    sets = [a for s in (f"run.duration_s={FRAMES / RATE!r}", *AIRBORNE) for a in ("--set", s)]
    p = procs.start("plant", str(cfg), "--endpoint", f"udpin:127.0.0.1:{port}", "--out", str(run), *sets)
    wait_for(lambda: any(e["event"] == "started" for e in events(run)) or p.poll() is not None, 60,
             "the plant to bind its port")
    ap = FakeArduPilot(port)
    try:
        lines = {}
        for n in range(FRAMES):
            line, state = ap.frame(servo(n, pwm_of(n)))
            lines[round(float(state["timestamp"]) * RATE)] = line  # type: ignore[arg-type]
        assert p.wait(timeout=30) == 0, p.communicate()[1]
    finally:
        ap.close()
    assert sorted(lines) == list(range(1, FRAMES + 1))
    return lines


def fields(line: bytes) -> dict[str, Any]:
    body: dict[str, Any] = json.loads(line)
    return {"accel": body["imu"]["accel_body"], "gyro": body["imu"]["gyro"], "position": body["position"],
            "velocity": body["velocity"], "quaternion": body["quaternion"]}


def test_faults_change_the_state_ardupilot_gets_at_their_ticks_and_replay_with_the_seed(
        tmp_path: Path, procs: Processes) -> None:
    """IMU bias, stuck and noise, a GPS jump and GPS noise change the IMU and position fields of
    exactly their ticks' states and nothing else; a motor fault changes the vehicle from the state
    after its first tick; each start and end is in the events; the same seed gives the same bytes."""
    base = fly_frames(procs, tmp_path / "base")
    cfg = ap_config(tmp_path, SENSOR_AND_MOTOR_FAULTS)
    faulty = fly_frames(procs, tmp_path / "faulty", cfg)
    again = fly_frames(procs, tmp_path / "again", cfg)
    assert again == faulty
    b, f = ({t: fields(v) for t, v in d.items()} for d in (base, faulty))
    for t in (1, 2, 11, 17, 18, 19):  # no fault on what is sent, the motor not failed yet
        assert faulty[t] == base[t], t
    for t in range(1, 20):  # sensor faults never touch the vehicle
        assert (f[t]["velocity"], f[t]["quaternion"]) == (b[t]["velocity"], b[t]["quaternion"]), t
    for t in (3, 4, 5):
        assert f[t]["accel"] == pytest.approx(np.add(b[t]["accel"], [0.5, -0.5, 1.0]).tolist(), abs=1e-12)
        assert f[t]["gyro"] == pytest.approx(np.add(b[t]["gyro"], [0.01, 0.02, -0.03]).tolist(), abs=1e-12)
    for t in range(5, 9):
        assert f[t]["position"] == pytest.approx(np.add(b[t]["position"], [3.0, -2.0, 0.0]).tolist(),
                                                 abs=1e-12)
    for t in (3, 4, 9, 10, 12, 13):
        assert f[t]["position"] == b[t]["position"], t
    assert b[8]["accel"] != b[9]["accel"] != b[10]["accel"]  # the rotors spin up: the IMU changes
    for t in (8, 9, 10):  # stuck at tick 8's reading
        assert (f[t]["accel"], f[t]["gyro"]) == (b[8]["accel"], b[8]["gyro"]), t
    for t in (12, 13):
        assert all(x != y for x, y in zip(f[t]["accel"] + f[t]["gyro"], b[t]["accel"] + b[t]["gyro"])), t
    for t in (15, 16):  # GPS noise on north only (noise_std 0 east), the IMU untouched
        assert f[t]["position"][0] != b[t]["position"][0], t
        assert f[t]["position"][1:] == b[t]["position"][1:] and f[t]["accel"] == b[t]["accel"], t
    assert f[20]["gyro"] != b[20]["gyro"] and f[20]["accel"] != b[20]["accel"]  # motor 1 off in step 19
    changes = [(e["event"], e["fault"], e["tick"]) for e in events(tmp_path / "faulty")
               if str(e["event"]).startswith("fault_")]
    assert changes == [("fault_start", 0, 3), ("fault_start", 1, 5), ("fault_end", 0, 6),
                       ("fault_start", 2, 8), ("fault_end", 1, 9), ("fault_end", 2, 11),
                       ("fault_start", 3, 12), ("fault_end", 3, 14), ("fault_start", 4, 15),
                       ("fault_end", 4, 17), ("fault_start", 5, 19), ("fault_end", 5, 22)]


def test_the_up_link_delays_and_loses_the_state_and_the_down_link_the_servo_commands(
        tmp_path: Path, procs: Processes) -> None:
    """link.up.delay_s of 3 ticks: the state stamped t is the vehicle of t - 3 (before that the
    state at rest); an up outage over ticks 10-12 holds tick 9's vehicle until tick 16; a down
    outage from tick 16 loses the cut to idle, so the motors hold their climb power."""
    base = fly_frames(procs, tmp_path / "base", AP, cut_at_16)
    cfg = ap_config(tmp_path, LINK)
    late = fly_frames(procs, tmp_path / "late", cfg, cut_at_16)
    assert fly_frames(procs, tmp_path / "again", cfg, cut_at_16) == late
    b, f = ({t: fields(v) for t, v in d.items()} for d in (base, late))
    rest = f[1]
    assert rest["position"] == [0.0, 0.0, -10.0] and rest["accel"] == pytest.approx([0.0, 0.0, -GRAVITY_M_S2])
    assert f[2] == f[3] == rest != b[1]
    for t in range(4, 13):
        assert f[t] == b[t - 3], t
    for t in (13, 14, 15):  # what was sent at ticks 10-12 was lost: tick 9's state held
        assert f[t] == b[9], t
    for t in (16, 17, 18, 19):
        assert f[t] == b[t - 3], t
    assert f[20] != b[17]  # step 16 under the last command that arrived (1700), not the idle cut
    rec = load_record(tmp_path / "late" / "plant")
    assert list(rec["m1"][16:]) == [rec["m1"][15]] * 8
    assert rec["m1"][15] == pytest.approx(ArduPilotSpec().speed_command(1700))
    chains = outcome(tmp_path / "late")["chains"]
    assert chains["up_missing"] == 3 + 3  # the first three ticks, then the outage's three


@pytest.mark.parametrize("fault, key, expected", [
    ('kind = "sensor"\nsensor = "mag"\nmode = "stuck"', "faults[0].sensor",
     "ArduPilot computes its compass from the attitude and position it is sent"),
    ('kind = "sensor"\nsensor = "baro"\nmode = "bias"\nbias = [1.0]', "faults[0].sensor",
     "ArduPilot computes its barometer from the height it is sent"),
    ('kind = "sensor"\nsensor = "gps"\nmode = "dropout"', "faults[0].mode",
     "expected noise for the GPS with transport = \"ardupilot\", got 'dropout'"),
    ('kind = "sensor"\nsensor = "gps"\nmode = "stuck"', "faults[0].mode", "expected noise for the GPS"),
    ('kind = "sensor"\nsensor = "imu"\nmode = "dropout"', "faults[0].mode",
     "every JSON state must carry gyro and accel_body"),
    ('kind = "gps_jump"\noffset_ned_m = [0.0, 0.0, 2.0]', "faults[0].offset_ned_m",
     "a vertical jump would move the baro too"),
    ('kind = "sensor"\nsensor = "imu"\nmode = "bias"\nbias = [1.0, 2.0]', "faults[0].bias",
     "expected 1 value or 6 (one per signal of the imu in ArduPilot's JSON state)"),
    ('kind = "sensor"\nsensor = "gps"\nmode = "noise"\nnoise_std = [1.0, 1.0, 1.0]', "faults[0].noise_std",
     "expected 1 value or 2"),
])
def test_a_fault_the_json_state_cannot_carry_is_refused(tmp_path: Path, fault: str, key: str,
                                                       expected: str) -> None:
    from conftest import hil
    path = ap_config(tmp_path, f"\n[[faults]]\n{fault}\nstart_tick = 1\nend_tick = 2\n")
    r = hil("check", str(path))
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"{path}: {key}: " in r.stderr and expected in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
