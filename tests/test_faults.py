"""``[[faults]]``: checked like every section, applied by tick, recorded in events, and as
reproducible as a run without them (offline equals lockstep, the same seed the same record)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import CONFIGS, QUAD, events, hil
from hil_bridge.core.records import load_record

SHORT = ("--set", "run.duration_s=3.0")
FAULTS = """
[[faults]]
kind = "motor"
motor = 2
efficiency = 0.6
start_s = 1.0
end_s = 2.5

[[faults]]
kind = "sensor"
sensor = "imu"
mode = "noise"
noise_std = [0.002]
start_tick = 400
end_tick = 900

[[faults]]
kind = "sensor"
sensor = "baro"
mode = "stuck"
start_tick = 1200
end_tick = 1300

[[faults]]
kind = "link"
direction = "up"
start_tick = 1500
end_tick = 1540

[[faults]]
kind = "link"
direction = "down"
start_tick = 1600
end_tick = 1620

[[faults]]
kind = "gps_jump"
offset_ned_m = [0.5, -0.3, 0.1]
start_s = 2.2
end_s = 2.6
"""


def faulty(tmp_path: Path, text: str = FAULTS, name: str = "faulty.toml") -> Path:
    path = tmp_path / name
    path.write_text(QUAD.read_text() + text)
    return path


@pytest.mark.parametrize("fault, key, expected", [
    ('kind = "motr"\nstart_tick = 1\nend_tick = 2', "faults[0].kind", "expected one of motor, sensor"),
    ('kind = "motor"\nmotor = 5\nstart_tick = 1\nend_tick = 2', "faults[0].motor", "expected a motor 1 .. 4"),
    ('kind = "motor"\nefficiency = 1.5\nstart_tick = 1\nend_tick = 2', "faults[0].efficiency",
     "expected a value <= 1.0"),
    ('kind = "link"\nstart_tick = 1', "faults[0].end_tick", "expected either end_tick or end_s"),
    ('kind = "link"\nstart_tick = 1\nstart_s = 0.5\nend_tick = 9', "faults[0].start_tick",
     "expected either start_tick or start_s"),
    ('kind = "link"\nstart_tick = 50\nend_tick = 10', "faults[0].end_tick",
     "expected an end after the start"),
    ('kind = "link"\nstart_s = 30.0\nend_s = 31.0', "faults[0].start_s", "expected a start within the run"),
    ('kind = "link"\ndirection = "sideways"\nstart_tick = 1\nend_tick = 2', "faults[0].direction",
     "expected one of up, down, both"),
    ('kind = "sensor"\nsensor = "imu"\nmode = "bias"\nbias = [1.0, 2.0]\nstart_tick = 1\nend_tick = 2',
     "faults[0].bias", "expected 1 value or 5"),
    ('kind = "sensor"\nsensor = "sonar"\nstart_tick = 1\nend_tick = 2', "faults[0].sensor",
     "expected one of imu, mag, baro, gps"),
    ('kind = "sensor"\nsensor = "gps"\nmode = "bias"\nbias = [1.0]\nstart_tick = 1\nend_tick = 2',
     "faults[0].mode", "gps_jump"),
    ('kind = "gps_jump"\noffset_ned_m = [1.0]\nstart_tick = 1\nend_tick = 2', "faults[0].offset_ned_m",
     "expected a list of 3 numbers"),
    ('kind = "link"\nwhen = 3\nstart_tick = 1\nend_tick = 2', "faults[0].when", "unknown key"),
])
def test_a_bad_fault_is_refused_naming_file_and_key(tmp_path: Path, fault: str, key: str,
                                                    expected: str) -> None:
    path = faulty(tmp_path, f"\n[[faults]]\n{fault}\n")
    r = hil("check", str(path))
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"{path}: {key}: " in r.stderr and expected in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_faults_not_a_list_of_tables_is_refused(tmp_path: Path) -> None:
    path = faulty(tmp_path, "\n[faults]\nkind = \"link\"\n")
    r = hil("check", str(path))
    assert r.returncode == 2 and f"{path}: faults: expected an array of tables" in r.stderr, r.stderr


def test_lockstep_with_faults_equals_offline_and_records_each_start_and_end(tmp_path: Path) -> None:
    """Two processes over ZeroMQ in lockstep record bit for bit what the offline run records,
    with a motor, two sensor faults, both link outages and a GPS jump; the plant records each
    fault's start and end, at its tick, once."""
    cfg, run, offline = faulty(tmp_path), tmp_path / "run", tmp_path / "offline"
    r = hil("run", str(cfg), "--out", str(run), *SHORT)
    assert r.returncode == 0, r.stderr
    assert hil("sim", str(cfg), "--out", str(offline), *SHORT).returncode == 0
    assert hil("compare", str(offline), str(run), "--exact").returncode == 0
    seen = [(e["event"], e["fault"], e["tick"]) for e in events(run)
            if e["source"] == "plant" and str(e["event"]).startswith("fault_")]
    windows = [(1000, 2500), (400, 900), (1200, 1300), (1500, 1540), (1600, 1620), (2200, 2600)]
    expected = [(what, i, tick) for i, (a, b) in enumerate(windows) for what, tick in
                (("fault_start", a), ("fault_end", b))]
    assert sorted(seen, key=lambda s: (s[2], s[1])) == sorted(expected, key=lambda s: (s[2], s[1]))
    off = [(e["event"], e["fault"], e["tick"]) for e in events(offline)
           if str(e["event"]).startswith("fault_")]
    assert sorted(off) == sorted(seen)
    kinds = ["motor", "sensor", "sensor", "link", "link", "gps_jump"]
    for folder in (run, offline):  # and summary.json (`hil report`) lists them
        listed = json.loads((folder / "summary.json").read_text())["faults"]
        assert [(f["kind"], f["start_tick"], f["end_tick"]) for f in listed] == [
            (k, a, b) for k, (a, b) in zip(kinds, windows)]


def test_the_same_seed_gives_the_same_record_and_another_seed_another(tmp_path: Path) -> None:
    cfg = faulty(tmp_path)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for out, seed in ((a, 1), (b, 1), (c, 2)):
        assert hil("sim", str(cfg), "--out", str(out), *SHORT, "--set", f"run.seed={seed}").returncode == 0
    assert hil("compare", str(a), str(b), "--exact").returncode == 0
    assert hil("compare", str(a), str(c), "--exact").returncode != 0  # the IMU noise draws from the seed


def test_each_fault_acts_on_its_signals_and_ticks_only(tmp_path: Path) -> None:
    """Against the same run without faults: nothing differs before the first fault; the IMU
    noise reaches the law's attitude, not its position; the stuck barometer holds z; an up
    outage holds every measurement; the GPS jump moves x and y by east and north."""
    clean, hurt = tmp_path / "clean", tmp_path / "hurt"
    assert hil("sim", str(QUAD), "--out", str(clean), *SHORT).returncode == 0
    assert hil("sim", str(faulty(tmp_path)), "--out", str(hurt), *SHORT).returncode == 0
    c0, c1 = load_record(clean / "controller"), load_record(hurt / "controller")
    p1 = load_record(hurt / "plant")
    for name in ("x", "phi", "U1"):
        assert np.array_equal(c0[name][:400], c1[name][:400])  # bit for bit before the first fault
    assert not np.array_equal(c0["phi"][400:410], c1["phi"][400:410])  # IMU noise: attitude measured
    assert np.array_equal(c1["x"][400:410], p1["x"][400:410])  # ... and the position still exact
    assert set(c1["z"][1200:1300]) == {p1["z"][1200]}  # the barometer stuck at its first value
    assert c1["z"][1300] == p1["z"][1300]
    assert np.all(c1["y"][1500:1540] == p1["y"][1499]) and c1["y"][1540] == p1["y"][1540]  # up outage
    jump = slice(2200, 2600)
    assert np.allclose(c1["x"][jump] - p1["x"][jump], -0.3)  # 0.3 m west
    assert np.allclose(c1["y"][jump] - p1["y"][jump], 0.5)  # 0.5 m north
    assert np.allclose(c1["z"][jump] - p1["z"][jump], -0.1)  # down 0.1 m
    # the down outage: the plant holds the command it had before (1600 .. 1619)
    assert np.all(p1["U1"][1600:1620] == p1["U1"][1599]) and p1["U1"][1620] != p1["U1"][1599]


def test_our_pid_levels_the_quadrotor_again_on_a_motor_at_60_percent(tmp_path: Path) -> None:
    """Motor 2 (the left rotor) at 60 % thrust from 1.0 s: the vehicle rolls, the attitude loops
    level it again within the fault by asking about 30 % more of that motor than of the others;
    the position, whose loops are slower, is still off when the fault ends."""
    text = '\n[[faults]]\nkind = "motor"\nmotor = 2\nefficiency = 0.6\nstart_s = 1.0\nend_s = 2.5\n'
    clean, hurt = tmp_path / "clean", tmp_path / "hurt"
    assert hil("sim", str(QUAD), "--out", str(clean), *SHORT).returncode == 0
    assert hil("sim", str(faulty(tmp_path, text)), "--out", str(hurt), *SHORT).returncode == 0
    p0, p1 = load_record(clean / "plant"), load_record(hurt / "plant")
    c0, c1 = load_record(clean / "controller"), load_record(hurt / "controller")
    assert np.array_equal(p0["w2"][:1001], p1["w2"][:1001])  # the fault starts at tick 1000
    assert p1["w2_cmd"][1000] == pytest.approx(p0["w2_cmd"][1000] * np.sqrt(0.6), rel=1e-12)
    roll = np.degrees(np.abs(p1["phi"]))
    assert roll[1000:1500].max() > 10.0 and roll[1900:2500].max() < 2.5  # thrown, then levelled
    asked = p1["w2_cmd"][1900:2500] / np.sqrt(0.6) / p1["w1_cmd"][1900:2500]  # the law's own mix
    assert asked.min() > 1.2
    err = np.hypot(p1["x"] - c1["x_ref"], p1["y"] - c1["y_ref"])
    err0 = np.hypot(p0["x"] - c0["x_ref"], p0["y"] - c0["y_ref"])
    assert err[2499] > 0.3 and err0[2499] < 0.05


@pytest.mark.parametrize("fault, expected", [
    ('kind = "motor"\nmotor = 1', "expected a plant with motors that can fail"),
    ('kind = "sensor"\nsensor = "imu"', "expected a plant that names its sensors"),
    ('kind = "gps_jump"\noffset_ned_m = [1.0, 0.0, 0.0]', "expected a plant that names its sensors"),
])
def test_a_fault_the_plant_cannot_have_is_refused(tmp_path: Path, fault: str, expected: str) -> None:
    """The shunt active filter has no motors and names no sensors: only a link outage applies."""
    path = tmp_path / "sapf.toml"
    window = "start_tick = 1\nend_tick = 2\n"
    path.write_text((CONFIGS / "sapf-sc.toml").read_text() + f"\n[[faults]]\n{fault}\n{window}")
    r = hil("check", str(path))
    assert r.returncode == 2 and f"{path}: faults[0].kind: {expected}" in r.stderr, r.stderr
    link = tmp_path / "sapf-link.toml"
    link.write_text((CONFIGS / "sapf-sc.toml").read_text() + f'\n[[faults]]\nkind = "link"\n{window}')
    assert hil("check", str(link)).returncode == 0


def test_a_faults_key_is_set_by_its_index_and_a_margin_searches_it(tmp_path: Path) -> None:
    """``--set faults.0.efficiency=...`` sets the first fault's key, as the file would; so a study
    can search a fault's severity: the smallest thrust of motor 2 (from 5 s to 12 s of the helix,
    flown to 13 s) at which the PID cascade keeps x within 0.5 m lies between no thrust (it falls)
    and the 60 % the config flies (x within 0.5 m: the README's flight)."""
    motor_fault = CONFIGS / "quadrotor-pid-motor-fault.toml"
    by_file, by_set = tmp_path / "file", tmp_path / "set"
    assert hil("sim", str(faulty(tmp_path, FAULTS.replace("efficiency = 0.6", "efficiency = 0.3"))),
               "--out", str(by_file), *SHORT).returncode == 0
    assert hil("sim", str(faulty(tmp_path, name="b.toml")), "--set", "faults.0.efficiency=0.3",
               "--out", str(by_set), *SHORT).returncode == 0
    assert hil("compare", str(by_file), str(by_set), "--exact").returncode == 0

    out = tmp_path / "margin"
    r = hil("margin", str(motor_fault), "--key", "faults.0.efficiency", "--range", "0:0.6", "--tol", "0.05",
            "--criterion", "metrics.x.max_abs_error<=0.5", "--set", "run.duration_s=13.0",  # to 1 s after
            "--out", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    (search,) = json.loads((out / "margin.json").read_text())["searches"]
    found = search["result"]["low"]  # the smallest tolerated: less thrust is worse
    assert 0.0 < found["margin"] < 0.6 and found["within_range"], found
    lo, hi = found["bracket"]
    assert hi - lo <= 0.05 and lo <= found["margin"] <= hi, found


@pytest.mark.parametrize("override, key, expected", [
    ("faults.6.efficiency=0.5", "faults.6", "expected the index of one of the 6 [[faults]] tables (0 to 5)"),
    ("faults.motor.efficiency=0.5", "faults.motor", "expected the index of one of the 6 [[faults]] tables"),
    ("faults.0=0.5", "faults.0", "expected a key of that table after the index"),
    ("faults.0.efficiency=1.5", "faults[0].efficiency", "expected a value <= 1.0"),
])
def test_a_faults_key_set_wrongly_is_refused_naming_it(tmp_path: Path, override: str, key: str,
                                                      expected: str) -> None:
    path = faulty(tmp_path)
    r = hil("check", str(path), "--set", override)
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"{path}: {key}: " in r.stderr and expected in r.stderr, r.stderr
