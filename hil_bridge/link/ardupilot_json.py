"""ArduPilot's JSON physics backend, the wire (libraries/SITL/SIM_JSON.cpp and
libraries/SITL/examples/JSON/readme.md in ArduPilot's tree).

ArduPilot sends a binary servo packet over UDP, little-endian: ``uint16 magic`` (18458 for 16
channels, 29569 for 32), ``uint16 frame_rate`` (Hz), ``uint32 frame_count``, then the PWM values
(``uint16``, microseconds). It waits for a line of JSON to the address the packet came from:
``timestamp`` (s of physics time), ``imu.gyro`` and ``imu.accel_body``, ``position``,
``velocity``, and ``quaternion`` (or ``attitude``). Its parser is minimal: it finds a key with
``strstr``, skips ``"key":`` and reads numbers or ``[a, b, c]``, so a line must be compact JSON
(no space after a colon), and preceded and followed by a newline.

The frame count rises by one for each state ArduPilot has parsed; a packet with the count of
the last one is ArduPilot resending (its answer was lost, or not yet sent), a jump forward means
frames were lost. :class:`FrameCounter` sorts them.
"""

from __future__ import annotations

import json
import struct
from collections import Counter
from dataclasses import dataclass

from hil_bridge.core.protocols import ArduPilotState

MAGIC_16 = 18458
MAGIC_32 = 29569
HEADER = struct.Struct("<HHI")
SIZES = {MAGIC_16: HEADER.size + 2 * 16, MAGIC_32: HEADER.size + 2 * 32}
"""Packet size by magic: 40 bytes for 16 channels, 72 for 32."""


@dataclass(frozen=True)
class ServoPacket:
    frame_rate_hz: int
    frame_count: int
    pwm_us: tuple[int, ...]
    """16 or 32 PWM values, servo 1 first (microseconds)."""


def parse_servo(data: bytes, counters: Counter[str]) -> ServoPacket | None:
    """The servo packet in ``data``, or None with the reason counted: ``bad_length`` (not 40 or
    72 bytes), ``bad_magic`` (neither magic, or a magic with the other one's length)."""
    if len(data) not in SIZES.values():
        counters["bad_length"] += 1
        return None
    magic, rate, count = HEADER.unpack_from(data)
    if SIZES.get(magic) != len(data):
        counters["bad_magic"] += 1
        return None
    channels = (len(data) - HEADER.size) // 2
    return ServoPacket(rate, count, struct.unpack_from(f"<{channels}H", data, HEADER.size))


def encode_state(timestamp_s: float, state: ArduPilotState) -> bytes:
    """One state line for ArduPilot: compact JSON between newlines (its parser needs both)."""
    body = {"timestamp": timestamp_s,
            "imu": {"gyro": list(state["gyro"]), "accel_body": list(state["accel_body"])},
            "position": list(state["position"]), "velocity": list(state["velocity"]),
            "quaternion": list(state["quaternion"])}
    return b"\n" + json.dumps(body, separators=(",", ":")).encode() + b"\n"


class FrameCounter:
    """Sorts ArduPilot's frames by their count: ``new`` (step once), ``repeat`` (answer again,
    without stepping) or ``stale`` (older than the last: dropped). Lost frames (a jump forward)
    and repeats are counted in ``counters``."""

    def __init__(self, counters: Counter[str]) -> None:
        self.counters = counters
        self.last: int | None = None

    def classify(self, count: int) -> str:
        last = self.last
        if last is not None and count == last:
            self.counters["repeated"] += 1
            return "repeat"
        if last is not None and count < last:
            self.counters["stale"] += 1
            return "stale"
        if last is not None and count > last + 1:
            self.counters["lost"] += count - last - 1
        self.last = count
        return "new"
