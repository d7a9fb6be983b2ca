"""The bench between PX4 and the plant: ``[link.up]``, ``[link.down]`` and ``[[faults]]`` on the
MAVLink path, met by a pymavlink autopilot on real loopback TCP (no PX4 needed)."""

from __future__ import annotations

import subprocess
import threading
from pathlib import Path
from typing import Any

import pytest

from conftest import CONFIGS, Processes, connect_autopilot, events, free_tcp_port
from hil_bridge import config
from hil_bridge.board.faults import FaultSchedule
from hil_bridge.core.records import load_record
from hil_bridge.link.mavlink_codec import ALL_SENSOR_BITS, MAG_BITS
from hil_bridge.run.px4 import UpFrame, UpLink
from plant_node.multirotor import MultirotorParams

MAV = CONFIGS / "quadrotor-pid-mavlink.toml"
STEPS = 400  # (the plant free-runs at real time until the first answer: room for a late one)
DELAY = 3  # ticks of 4 ms


def autopilot(port: int, steps: int, seen: dict[str, list[Any]]) -> None:
    """PX4's side, with pymavlink alone: answer each HIL_SENSOR with a thrust that changes
    every step (so that a delayed command is told apart) and stays below the weight (so that the
    vehicle rests, and what its sensors read does not depend on when a command lands), and keep
    every HIL_SENSOR and HIL_GPS."""
    conn = connect_autopilot(port, 60)
    hover = MultirotorParams().hover_command()
    while len(seen["HIL_SENSOR"]) < steps:
        m = conn.recv_match(type=["HIL_SENSOR", "HIL_GPS"], blocking=True, timeout=20)
        assert m is not None, "the simulator went silent"
        seen[m.get_type()].append(m)
        if m.get_type() == "HIL_SENSOR":
            k = m.time_usec // 4000
            thrust = hover * (0.5 + 0.001 * k)
            conn.mav.hil_actuator_controls_send(m.time_usec, [thrust] * 4 + [0.0] * 12, 129, 1)
    conn.close()


def fly(procs: Processes, tmp_path: Path, name: str, *sets: str,
        cfg: Path = MAV) -> tuple[Path, dict[str, list[Any]], Flight]:
    """Start one plant, and the thread of its :func:`autopilot` (the caller starts and ends it)."""
    port, out = free_tcp_port(), tmp_path / name
    plant = procs.start("plant", str(cfg), "--endpoint", f"tcp:127.0.0.1:{port}", "--out", str(out),
                "--set", "run.duration_s=600.0", "--set", "link.timeout_s=2.0", *sets)
    seen: dict[str, list[Any]] = {"HIL_SENSOR": [], "HIL_GPS": []}
    return out, seen, Flight(threading.Thread(target=autopilot, args=(port, STEPS, seen)), plant)


class Flight:
    def __init__(self, thread: threading.Thread, plant: subprocess.Popen[str]) -> None:
        self.thread, self.plant = thread, plant

    def start(self) -> None:
        self.thread.start()

    def end(self) -> None:
        """The autopilot done, the plant's own end: it stops (exit 3) when the autopilot hangs up."""
        self.thread.join(90)
        assert not self.thread.is_alive()
        _, err = self.plant.communicate(timeout=30)
        assert self.plant.returncode == 3 and "autopilot closed the connection" in err, err


SENSOR = ("xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro", "xmag", "ymag", "zmag", "abs_pressure")


def values(m: Any) -> tuple[float, ...]:
    return tuple(getattr(m, f) for f in SENSOR)


def test_link_up_delays_hil_sensor_and_link_down_the_commands_by_their_ticks(tmp_path: Path,
                                                                             procs: Processes) -> None:
    """``[link.up] delay_s`` of 3 steps: HIL_SENSOR at step k carries what the undelayed run sent
    at step k - 3 (its own time, k), and the first 3 update no sensor; HIL_GPS follows 3 steps
    late. ``[link.down] delay_s`` of 2 steps: the plant applies at step k the command answered
    at step k - 2."""
    ideal, seen0, t0 = fly(procs, tmp_path, "ideal")
    late, seen1, t1 = fly(procs, tmp_path, "late", "--set", f"link.up.delay_s={DELAY * 0.004}",
                          "--set", "link.down.delay_s=0.008")
    t0.start()
    t1.start()
    t0.end()
    t1.end()
    a, b = seen0["HIL_SENSOR"], seen1["HIL_SENSOR"]
    assert [m.time_usec for m in b] == [k * 4000 for k in range(STEPS)]  # one per step, its own time
    assert all(m.fields_updated == ALL_SENSOR_BITS for m in a)
    assert [m.fields_updated for m in b[:DELAY]] == [0] * DELAY  # nothing has arrived yet
    assert all(m.fields_updated == ALL_SENSOR_BITS for m in b[DELAY:])
    assert len({values(m) for m in a}) == STEPS  # (the sensors' noise: no two steps alike)
    assert [values(m) for m in b[DELAY:]] == [values(m) for m in a[:STEPS - DELAY]]
    gps0, gps1 = seen0["HIL_GPS"], seen1["HIL_GPS"]
    assert [g.time_usec for g in gps0[:3]] == [0, 100_000, 200_000]
    assert [g.time_usec for g in gps1[:3]] == [DELAY * 4000, 100_000 + DELAY * 4000, 200_000 + DELAY * 4000]
    # Commands: from lockstep on (the plant free-runs at real time until the first answer, so
    # that step depends on the machine's load), the command answered at step k - 2.
    hover = MultirotorParams().hover_command()
    for run, lag in ((ideal, 0), (late, 2)):
        rec, start = load_record(run / "plant"), lockstep_tick(run)
        assert start < STEPS - 50, "lockstep came too late to check the commands"
        for k in range(max(start, DELAY) + 5, STEPS, 10):  # (float32 on the wire)
            assert rec["m1"][k] == pytest.approx(hover * (0.5 + 0.001 * (k - lag)), rel=1e-6), k
        assert list(rec["m1"][:lag]) == [0.0] * lag  # motors off until the first command lands


def lockstep_tick(run: Path) -> int:
    (tick,) = [int(e["tick"]) for e in events(run) if e["event"] == "lockstep"]  # type: ignore[call-overload]
    return tick


def test_sensor_faults_and_a_gps_jump_reach_px4s_messages(tmp_path: Path, procs: Processes) -> None:
    """A magnetometer dropout clears its fields_updated bits for its window, a GPS jump moves
    HIL_GPS by its metres, a stuck barometer repeats its pressure; each start and end is in
    events.jsonl."""
    faults = tmp_path / "faults.toml"
    faults.write_text(MAV.read_text() + """
[[faults]]
kind = "sensor"
sensor = "mag"
mode = "dropout"
start_tick = 20
end_tick = 30

[[faults]]
kind = "sensor"
sensor = "baro"
mode = "stuck"
start_tick = 40
end_tick = 60

[[faults]]
kind = "gps_jump"
offset_ned_m = [10.0, -5.0, 2.0]
start_tick = 50
end_tick = 120
""")
    out, seen, t = fly(procs, tmp_path, "faulty", cfg=faults)
    t.start()
    t.end()
    s = seen["HIL_SENSOR"]
    bits = [m.fields_updated for m in s]
    assert bits[:20] == [ALL_SENSOR_BITS] * 20 and bits[30:] == [ALL_SENSOR_BITS] * (STEPS - 30)
    assert bits[20:30] == [ALL_SENSOR_BITS & ~MAG_BITS] * 10
    assert len({m.abs_pressure for m in s[40:60]}) == 1 and s[60].abs_pressure != s[59].abs_pressure
    gps = {g.time_usec // 4000: g for g in seen["HIL_GPS"]}
    assert sorted(gps) == list(range(0, STEPS, 25))
    truth = load_record(out / "plant")
    for k in (50, 75, 100):  # jumped: 10 m north, 5 m west, 2 m down, on top of the truth
        north = (gps[k].lat / 1e7 - 47.397742) * 111_319.49
        assert north == pytest.approx(truth["y"][k] + 10.0, abs=0.02)
        assert gps[k].alt / 1000 - 488.0 == pytest.approx(truth["z"][k] - 2.0, abs=0.002)
    assert (gps[125].lat / 1e7 - 47.397742) * 111_319.49 == pytest.approx(truth["y"][125], abs=0.02)
    seen_events = [(e["event"], e["fault"], e["tick"]) for e in events(out)
                   if str(e["event"]).startswith("fault")]
    windows = [(20, 30), (40, 60), (50, 120)]
    assert sorted(seen_events) == sorted([(what, i, tick) for i, (a, b) in enumerate(windows)
                                          for what, tick in (("fault_start", a), ("fault_end", b))])


def test_the_up_link_with_jitter_loss_duplicates_and_reordering_is_seeded() -> None:
    """Every step sends one frame: the last to arrive, or (none arrived) the one before with no
    sensor updated; what is lost, duplicated and reordered is the seed's, the same each time."""
    lossy = ["link.up.delay_s=0.008", "link.up.jitter_s=0.006", "link.up.jitter_dist='normal'",
             "link.up.loss='random'", "link.up.loss_p=0.2", "link.up.duplicate=0.2", "link.up.reorder=true"]

    def steps(seed: int) -> tuple[list[tuple[int, int, bool]], dict[str, Any]]:
        cfg = config.load(MAV, [*lossy, f"run.seed={seed}"])
        up = UpLink(cfg, FaultSchedule(cfg.faults))
        sent = []
        for k in range(2000):
            frame, fresh = up(k, UpFrame({"k": k}, ALL_SENSOR_BITS, k % 25 == 0))  # type: ignore[typeddict-unknown-key]
            sent.append((frame.sample["k"], frame.fields_updated, fresh))  # type: ignore[typeddict-item]
        return sent, up.stats()

    a, stats = steps(1)
    assert a == steps(1)[0] and a != steps(2)[0]
    assert stats["up"]["lost"] > 300 and stats["up"]["duplicated"] > 300
    assert sum(not fresh for _, _, fresh in a) == stats["up_missing"] > 0
    assert all(bits == (ALL_SENSOR_BITS if fresh else 0) for _, bits, fresh in a)
    ages = [k - s for k, (s, _, fresh) in enumerate(a) if fresh]
    assert min(ages) >= 0 and any(a[k + 1][0] < a[k][0] for k in range(len(a) - 1))  # reordered
