"""``hil bench``'s PX4 row: PX4 SITL's lockstep speed against our plant, against a minimal
simulator of the same messages with no physics, in the same run.

Both serve one fresh PX4 instance each (stock parameters, ``none_iris``, left disarmed on the
ground: no ground station), over the same TCP link, codec and tlog. The plant computes its
dynamics, sensors and record each step; the minimal simulator sends one sample taken at rest,
with table noise (PX4 refuses a sensor that repeats), and nothing else. The lockstep real-time
factor of each is simulated time over wall time from the first answer (the ``lockstep``
event) to the end, so PX4's boot is not in it.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil_bridge import config
from hil_bridge.core.constants import NS_PER_S
from hil_bridge.core.protocols import Px4Plant, hook
from hil_bridge.core.records import load_record
from hil_bridge.link.base import PeerLost
from hil_bridge.link.mavlink_codec import MavlinkCodec
from hil_bridge.link.mavlink_transport import open_link
from hil_bridge.run.autopilot import Px4Build, Px4Ports, Px4Process, reserve_instance
from hil_bridge.run.cores import PlantCore, StopFlag
from hil_bridge.run.px4 import SIM_COMPONENT, MavStream, Tlog

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "px4-sitl.toml"
BUSY_US = 100.0
"""The minimal simulator's third run spins this long per step: about our plant's own step, as
the plant's round trips put it (the wall time of its lockstep less the time spent waiting)."""


def sample_sd(cfg: config.Config) -> np.ndarray:
    """The standard deviation of the plant's noise on each HIL_SENSOR reading, per sample: the
    accelerometer (3, m/s^2), gyroscope (3, rad/s), magnetometer (3, gauss) and barometer (hPa).

    The minimal simulator's table noise has these, so that every sensor varies as the plant's
    do: PX4 fails a sensor that repeats (with the barometer and magnetometer constant, as this
    simulator once sent them, PX4's console says ``BARO #1 failed: STALE!``), and a PX4 with a
    failed sensor is not the PX4 the plant is measured against."""
    n = cfg.plant.parts["px4"].noise
    root = math.sqrt(cfg.run.control_rate_hz)
    return np.array([n.accel_density_m_s2_rthz * root] * 3 + [n.gyro_density_rad_s_rthz * root] * 3
                    + [n.mag_gauss] * 3 + [n.baro_hpa])


def minimal_simulator(endpoint: str, system_id: int, sim_s: float, connect_timeout_s: float,
                      tlog: Path, px4_pid: int, busy_us: float = 0.0) -> dict[str, float]:
    """Serve PX4's simulator interface with no physics for ``sim_s`` seconds of lockstep after
    PX4's first answer; the lockstep real-time factor and the step it began at. ``busy_us``:
    spin that long before each lockstep step's send, as a plant's step would compute."""
    cfg = config.load(CONFIG)
    model = PlantCore(cfg).model
    px4 = hook(model, Px4Plant)
    assert px4 is not None
    s = px4.px4_sample(model.initial_state(), model.safe_input())
    sensor, rate = s["sensor"], cfg.run.control_rate_hz
    gps_every = max(1, round(rate / px4.px4_gps_rate_hz))  # as the plant's loop sends HIL_GPS
    noise = (np.random.default_rng(0).standard_normal((1024, 10)) * sample_sd(cfg)).tolist()
    stop = StopFlag()
    link = open_link(endpoint, "simulator", connect_timeout_s, stop)
    codec = MavlinkCodec(1, SIM_COMPONENT, peer_system_id=system_id)
    log = Tlog(tlog)
    stream = MavStream(link, codec, log, stop, "autopilot")
    start_ns = time.monotonic_ns()
    lockstep: int | None = None
    t_lock = cpu0 = 0.0
    try:
        k = 0
        while lockstep is None or k < lockstep + int(sim_s * rate):
            t_usec = k * 1_000_000 // rate
            n = noise[k % 1024]
            accel = [a + e for a, e in zip(sensor["accel_frd"], n[0:3])]
            gyro = [g + e for g, e in zip(sensor["gyro_frd"], n[3:6])]
            mag = [b + e for b, e in zip(sensor["mag_frd_gauss"], n[6:9])]
            msgs = [codec.hil_state_quaternion(t_usec, s["quaternion"], s["rates_frd"], s["truth"],
                                               s["accel_frd_mg"])]
            if k % gps_every == 0:
                msgs.append(codec.hil_gps(t_usec, s["gps"]))
            msgs.append(codec.hil_sensor(t_usec, accel, gyro, mag, sensor["abs_pressure_hpa"] + n[9],
                                         sensor["pressure_alt_m"],
                                         sensor["temperature_c"]))
            if lockstep is not None and busy_us > 0:
                spin = time.perf_counter() + busy_us * 1e-6
                while time.perf_counter() < spin:
                    pass
            stream.send(*msgs)
            deadline = (time.monotonic_ns() + 5 * NS_PER_S if lockstep is not None
                        else start_ns + (k + 1) * NS_PER_S // rate)
            while True:
                m = stream.next(deadline)
                if m is None:
                    if lockstep is not None:
                        raise PeerLost(f"no answer to step {k}")
                    break
                if m.get_type() == "HIL_ACTUATOR_CONTROLS" and m.time_usec == t_usec:
                    if lockstep is None:
                        lockstep, t_lock, cpu0 = k, time.perf_counter(), _cpu_s(px4_pid)
                    break
            k += 1
            if lockstep is None and k > connect_timeout_s * rate:
                raise PeerLost("PX4 never answered")
        wall = time.perf_counter() - t_lock
        cpu = _cpu_s(px4_pid) - cpu0
    finally:
        link.close()
        log.close()
    return {"lockstep_tick": float(lockstep), "realtime_factor": sim_s / wall,
            "px4_cpu_us_per_step": cpu / (sim_s * rate) * 1e6}


def _plant_factor(run: Path, rate: int, cpu: list[tuple[float, float]]) -> dict[str, float]:
    """The plant's lockstep figures, from its node.json: the real-time factor over its lockstep
    span (first answer to last step, as the minimal simulator's), its share spent waiting for
    PX4, and PX4's CPU time per step over that span, from ``cpu`` (PX4's CPU time, polled:
    (unix time, s) pairs); also PX4's CPU share after the plant closed the link."""
    lock = json.loads((run / "plant.node.json").read_text())["lockstep"]
    sim_s, wall = lock["steps"] / rate, lock["wall_s"]
    rtt = load_record(run / "plant")["rtt_ns"][int(lock["tick"]):]
    inside = [(t, c) for t, c in cpu if lock["began_unix_s"] <= t <= lock["ended_unix_s"]]
    after = [(t, c) for t, c in cpu if t > lock["ended_unix_s"]]
    (t0, c0), (t1, c1) = inside[0], inside[-1]
    steps = lock["steps"] * (t1 - t0) / (lock["ended_unix_s"] - lock["began_unix_s"])
    figures = {"lockstep_tick": float(lock["tick"]), "lockstep_s": sim_s, "realtime_factor": sim_s / wall,
               "waiting_share": float(rtt[rtt > 0].sum()) / 1e9 / wall,
               "px4_cpu_us_per_step": (c1 - c0) / steps * 1e6}
    if len(after) > 1:
        figures["px4_cpu_share_after_close"] = (after[-1][1] - c1) / (after[-1][0] - t1)
    return figures


def _cpu_s(pid: int) -> float:
    """User and system CPU time of process ``pid`` so far, all its threads (s)."""
    import os
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _px4_cpu_while(node: subprocess.Popen[bytes], pid: int) -> list[tuple[float, float]]:
    """PX4's CPU time (s) every 10 ms while the plant node runs, with the unix time of each."""
    out = []
    while node.poll() is None:
        out.append((time.time(), _cpu_s(pid)))
        time.sleep(0.01)
    return out


def px4_factors(build: Px4Build, sim_s: float, rounds: int = 1) -> dict[str, dict[str, float]]:
    """The lockstep real-time factor of PX4 against our plant, then against the minimal simulator,
    ``rounds`` times in turn; the best of each (the machine is shared: the best run is the one
    least slowed by others), with the plant's share of its step (from its round trips)."""
    best: dict[str, dict[str, float]] = {}
    for _ in range(rounds):
        for which, figures in _one_round(build, sim_s).items():
            if which not in best or figures["realtime_factor"] > best[which]["realtime_factor"]:
                best[which] = figures
    return best


def _one_round(build: Px4Build, sim_s: float) -> dict[str, dict[str, float]]:
    cfg = config.load(CONFIG)
    out: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory(prefix="hil-px4-bench-") as tmp:
        for which in ("plant", "minimal", "minimal_busy"):
            reservation = reserve_instance(None)
            ports = Px4Ports(reservation.instance)
            endpoint = f"tcp:127.0.0.1:{ports.simulator_tcp}"
            run = Path(tmp) / which
            run.mkdir()
            node: subprocess.Popen[bytes] | None = None
            px4: Px4Process | None = None
            try:
                if which == "plant":
                    boot_s = 5.0  # PX4 answers after its boot: a few seconds of free-run
                    node = subprocess.Popen(
                        [sys.executable, "-m", "hil_bridge.cli", "plant", str(CONFIG), "--out", str(run),
                         "--endpoint", endpoint, "--quiet", "--set", f"run.duration_s={sim_s + boot_s}",
                         "--set", f"link.autopilot_system_id={ports.system_id}"],
                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                    px4 = Px4Process(build, ports, run / "px4", run / "px4.log")
                    figures = _plant_factor(run, cfg.run.control_rate_hz, _px4_cpu_while(node, px4.pid))
                else:
                    px4 = Px4Process(build, ports, run / "px4", run / "px4.log")
                    span = out["plant"]["lockstep_s"]  # the same simulated span as the plant's
                    figures = minimal_simulator(endpoint, ports.system_id, span, cfg.link.connect_timeout_s,
                                                run / "minimal.tlog", px4.pid,
                                                BUSY_US if which == "minimal_busy" else 0.0)
                    figures["lockstep_s"] = span
                out[which] = figures
            finally:
                if node is not None and node.poll() is None:
                    node.kill()
                    node.wait()
                if px4 is not None:
                    px4.stop()
                reservation.release()
    return out


def px4_rows(build_dir: str | None, quick: bool) -> list[str]:
    """The bench's PX4 lines (a line saying why not, without a build)."""
    if not build_dir:
        return ["   (skipped: PX4_SITL_DIR is not set; see the README's 'Connecting PX4')"]
    from hil_bridge.run.autopilot import px4_build
    sim_s = 10.0 if quick else 30.0
    f = px4_factors(px4_build(build_dir), sim_s, 1 if quick else 3)
    plant, minimal, busy = f["plant"], f["minimal"], f["minimal_busy"]
    ratio = plant["realtime_factor"] / minimal["realtime_factor"]
    step_us = 1e6 / config.load(CONFIG).run.control_rate_hz / plant["realtime_factor"]  # wall time a step
    own_us = (1.0 - plant["waiting_share"]) * step_us
    verdict = "met" if ratio >= 0.8 else "NOT met"
    rows = [f"   best of {1 if quick else 3} runs of {plant['lockstep_s']:.1f} s of lockstep each (from "
            "PX4's first answer), PX4 disarmed on the ground (stock none_iris)",
            f"   against our plant:          {plant['realtime_factor']:6.2f}x real time",
            f"   against a minimal simulator: {minimal['realtime_factor']:6.2f}x real time (same messages, "
            "no physics)",
            f"   ratio {ratio:.2f} (goal >= 0.8: {verdict}); against the plant, {plant['waiting_share']:.0%} "
            "of the wall time was spent waiting for PX4's answer (send to answer), the rest in the plant's "
            f"step: {own_us:.0f} us of {step_us:.0f} us a step",
            f"   PX4's CPU time per lockstep step: {plant['px4_cpu_us_per_step']:.0f} us against the "
            f"plant, {minimal['px4_cpu_us_per_step']:.0f} us against the minimal simulator",
            f"   the minimal simulator spinning {BUSY_US:g} us before each step (about the plant's own "
            f"step): {busy['realtime_factor']:.2f}x real time"]
    if "px4_cpu_share_after_close" in plant:  # (not in the figures above: PX4 v1.16's simulator thread)
        rows.append(f"   once the plant has closed the link, until it is stopped, PX4 takes "
                    f"{plant['px4_cpu_share_after_close']:.0%} of a CPU (its simulator thread spins on the "
                    "closed socket)")
    return rows


def main(argv: list[str]) -> Any:
    import os
    for line in px4_rows(os.environ.get("PX4_SITL_DIR"), "--quick" in argv):
        print(line)


if __name__ == "__main__":
    main(sys.argv)
