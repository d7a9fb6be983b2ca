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


def test_the_codecs_framing_is_pymavlinks_byte_for_byte() -> None:
    """HIL_SENSOR, HIL_GPS and HIL_STATE_QUATERNION framed by the codec against pymavlink's own
    encode and pack: random values, zeros at the payload's end (which MAVLink 2 cuts off, all
    of them: a payload of zeros keeps one byte), other identities and sequence numbers."""
    rng = np.random.default_rng(3)
    for case in range(400):
        codec = MavlinkCodec(int(rng.integers(1, 256)), int(rng.integers(0, 256)))
        mav = codec.mav
        mav.seq = int(rng.integers(0, 256))
        zero = case % 4 == 0  # every field that may be zero is
        f = [0.0] * 16 if zero else rng.normal(0.0, 100.0, 16).tolist()
        i = [0] * 16 if zero else rng.integers(-30000, 30000, 16).tolist()
        t = int(rng.integers(0, 2**63)) if case % 8 else 0
        gps = {"fix_type": abs(i[0]) % 256, "lat": i[1] * 9999, "lon": i[2] * 9999, "alt": i[3] * 99,
               "eph": abs(i[4]), "epv": abs(i[5]), "vel": abs(i[6]), "vn": i[7], "ve": i[8], "vd": i[9],
               "cog": abs(i[10]), "satellites_visible": abs(i[11]) % 256}
        bits = 0 if zero else int(rng.integers(0, 2**13))
        assert codec.hil_sensor(t, f[0:3], f[3:6], f[6:9], f[9], f[10], f[11], bits) == bytes(
            mav.hil_sensor_encode(t, *f[0:9], f[9], 0.0, f[10], f[11], bits, 0).pack(mav))
        assert codec.hil_gps(t, gps) == bytes(mav.hil_gps_encode(
            t, gps["fix_type"], gps["lat"], gps["lon"], gps["alt"], gps["eph"], gps["epv"], gps["vel"],
            gps["vn"], gps["ve"], gps["vd"], gps["cog"], gps["satellites_visible"]).pack(mav))
        assert codec.hil_state_quaternion(t, f[0:4], f[4:7], gps, i[12:15]) == bytes(
            mav.hil_state_quaternion_encode(t, f[0:4], *f[4:7], gps["lat"], gps["lon"], gps["alt"], gps["vn"],
                                            gps["ve"], gps["vd"], 0, 0, *i[12:15]).pack(mav))


def test_signed_messages_are_still_framed_by_pymavlink() -> None:
    key = bytes(range(32))
    ours, theirs = (MavlinkCodec(1, SIM_COMPONENT, signing_key=key) for _ in range(2))
    theirs.mav.signing.timestamp = ours.mav.signing.timestamp
    wire = ours.hil_sensor(4000, (0.1, -0.2, -9.8), (0.01, 0.02, 0.03), (0.2, 0.01, 0.43), 955.9, 488.0, 11.8)
    mav = theirs.mav
    assert wire == bytes(mav.hil_sensor_encode(4000, 0.1, -0.2, -9.8, 0.01, 0.02, 0.03, 0.2, 0.01, 0.43,
                                               955.9, 0.0, 488.0, 11.8, ALL_SENSOR_BITS, 0).pack(mav))
    assert len(wire) > 13 and MavlinkCodec(1, 1, signing_key=key).parse(wire)  # signed, and it checks


if __name__ == "__main__":
    DATA.parent.mkdir(exist_ok=True)
    DATA.write_text(json.dumps(record()) + "\n")
    print(f"wrote {DATA}", file=sys.stderr)
