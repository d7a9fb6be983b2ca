"""What the plant sends PX4 stays the same, byte for byte: a recorded sequence of states and
commands, each step's HIL_STATE_QUATERNION, HIL_GPS and HIL_SENSOR encoded and compared with
digests recorded from the plant as it was before its PX4 step was made cheaper (data file
``data/px4_frames.json``; ``python tests/test_px4_frames.py`` records it anew, which only a
change meant to alter what PX4 receives may do).

The states are stored, not computed here, so the model's integrator is not under test; each
plant draws its noise from its own seeded generator, so the sensors' noise is in the bytes."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from hil_bridge.link.mavlink_codec import ALL_SENSOR_BITS, MavlinkCodec
from hil_bridge.run.px4 import SIM_COMPONENT
from plant_node.multirotor import MultirotorInitial, MultirotorParams, MultirotorPlant, Px4Spec
from plant_node.px4_sensors import SensorNoise

DATA = Path(__file__).parent / "data" / "px4_frames.json"
STEP_US = 4000
SEED = 20261216


def plants() -> dict[str, MultirotorPlant]:
    """The Iris with the default noise, and with GPS noise (drawn only when it is not zero)."""
    noisy_gps = Px4Spec(noise=SensorNoise(gps_horizontal_m=0.3, gps_vertical_m=0.5))
    return {name: MultirotorPlant({"params": MultirotorParams(), "initial": MultirotorInitial(),
                                   "px4": spec}, 0.004, 4, np.random.default_rng(SEED))
            for name, spec in (("default", Px4Spec()), ("gps_noise", noisy_gps))}


def frames(plant: MultirotorPlant, states: list[list[float]], commands: list[list[float]]) -> list[str]:
    """Each step's three messages (HIL_GPS every step), as the plant node encodes them: sha256."""
    codec = MavlinkCodec(1, SIM_COMPONENT, peer_system_id=1)
    out = []
    for k, (x, u) in enumerate(zip(states, commands)):
        s = plant.px4_sample(x, u)
        sensor, t_usec = s["sensor"], k * STEP_US
        wire = b"".join([
            codec.hil_state_quaternion(t_usec, s["quaternion"], s["rates_frd"], s["truth"],
                                       s["accel_frd_mg"]),
            codec.hil_gps(t_usec, s["gps"]),
            codec.hil_sensor(t_usec, sensor["accel_frd"], sensor["gyro_frd"], sensor["mag_frd_gauss"],
                             sensor["abs_pressure_hpa"], sensor["pressure_alt_m"], sensor["temperature_c"],
                             ALL_SENSOR_BITS)])
        out.append(hashlib.sha256(wire).hexdigest())
    return out


def record() -> dict[str, Any]:
    """States to encode: a flight from rest on the ground (take-off, a turn), then random states
    (tilted, yawed, moving, some at or below the ground and falling, some slower than 0.1 m/s)."""
    rng = np.random.default_rng(5)
    plant = plants()["default"]
    x, states, commands = plant.initial_state(), [], []
    for k in range(150):
        u = [0.0] * 4 if k < 20 else [0.75 + 0.05 * np.sin(k / 7 + i) for i in range(4)]
        states.append([float(v) for v in x])
        commands.append([float(c) for c in u])
        x = plant.advance(x, u, k)
    for k in range(150):
        x = [*rng.normal(0.0, 20.0, 2), float(rng.uniform(-0.05, 10.0) if k % 3 else 0.0),
             *rng.uniform(-0.8, 0.8, 2), float(rng.uniform(-np.pi, np.pi)),
             *(rng.normal(0.0, 3.0, 3) if k % 4 else rng.normal(0.0, 0.03, 3)),
             *rng.normal(0.0, 1.0, 3), *rng.uniform(0.0, 1100.0, 4)]
        states.append([float(v) for v in x])
        commands.append([float(c) for c in rng.uniform(-0.1, 1.1, 4)])
    return {"states": states, "commands": commands,
            "sha256": {name: frames(p, states, commands) for name, p in plants().items()}}


def test_the_plant_sends_px4_the_same_bytes_as_before() -> None:
    data = json.loads(DATA.read_text())
    for name, plant in plants().items():
        got = frames(plant, data["states"], data["commands"])
        first = next((k for k, (a, b) in enumerate(zip(got, data["sha256"][name])) if a != b), None)
        assert first is None, f"{name}: step {first} differs (state {data['states'][first]})"
        assert len(got) == len(data["sha256"][name]) == 300


if __name__ == "__main__":
    DATA.parent.mkdir(exist_ok=True)
    DATA.write_text(json.dumps(record()) + "\n")
    print(f"wrote {DATA}", file=sys.stderr)
