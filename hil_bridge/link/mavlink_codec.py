"""MAVLink 2 for the PX4 simulator interface, through pymavlink (common dialect).

The plant's three messages of every step (HIL_STATE_QUATERNION, HIL_GPS, HIL_SENSOR) are framed
here from pymavlink's own definitions (each message's payload struct, id and CRC extra, and its
CRC function), byte for byte as pymavlink's ``pack`` frames them (``tests/test_px4_frames.py``),
without the message object and header object pymavlink builds for each: a third of the time.
Signed, they go through pymavlink's ``pack``; everything else always does.

The plant side sends HIL_SENSOR, HIL_GPS and HIL_STATE_QUATERNION and receives
HIL_ACTUATOR_CONTROLS; an autopilot side does the reverse. Decoding goes through pymavlink's
``parse_buffer`` (a whole read at a time: per-byte parsing is several times slower). Bytes that
are not MAVLink, messages that fail their CRC or their signature, our own messages sent back to
us, and messages from another system id are counted and dropped, never raised. A UDP datagram
is parsed on its own: a message left partial at its end is dropped with it.

Signing: pymavlink 2.4.50 enters a signed message's timestamp into its replay window before it
checks the signature, so a single message signed with another key (or a real one with its
timestamp pushed to 2^48 - 2) would make every later message look replayed. The parser here
checks the signature first (:class:`SignatureFirst`).
"""

from __future__ import annotations

import hashlib
import hmac
import struct
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

# HIL_SENSOR fields_updated: a group is used by PX4 only if all its bits are set.
ACCEL_BITS = 0b111
GYRO_BITS = 0b111 << 3
MAG_BITS = 0b111 << 6
BARO_BITS = (1 << 9) | (1 << 11) | (1 << 12)
DIFF_PRESSURE_BIT = 1 << 10
ALL_SENSOR_BITS = ACCEL_BITS | GYRO_BITS | MAG_BITS | BARO_BITS
ARMED_BIT = 128
"""HIL_ACTUATOR_CONTROLS.mode: set when armed (seen: 1 disarmed, 129 armed)."""
LOCKSTEP_FLAG = 1
SIGNING_EPOCH = 1420070400
"""MAVLink 2 signing timestamps count 10 us units from 2015-01-01 00:00 UTC."""


def load_signing_key(path: str) -> bytes:
    """The 32-byte secret in a key file: 64 hex digits (surrounding white space ignored)."""
    text = Path(path).expanduser().read_text().strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise ValueError(f"{path} must hold 64 hex digits (a 32-byte key), e.g. from "
                         "`python -c 'import secrets; print(secrets.token_hex(32))'`")
    return key


class _Framing:
    """One message kind's unsigned MAVLink 2 framing, as pymavlink's ``MAVLink_message._pack``
    does it: the payload with its trailing zero bytes cut (one byte kept at least), a header
    (0xFD, length, no flags, ``seq``, system, component, the 3-byte id), the CRC-16/MCRF4XX of
    all but the magic byte and then the kind's CRC extra, little-endian."""

    HEADER = struct.Struct("<BBBBBBB")
    CRC = struct.Struct("<H")

    def __init__(self, kind: Any) -> None:
        self.payload: struct.Struct = kind.unpacker
        self.msgid = bytes((kind.id & 0xFF, (kind.id >> 8) & 0xFF, kind.id >> 16))
        self.crc_extra = bytes((kind.crc_extra,))

    def frame(self, mav: Any, *fields: Any) -> bytes:
        packed = self.payload.pack(*fields)
        body = packed.rstrip(b"\0") or packed[:1]
        head = self.HEADER.pack(253, len(body), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent) + self.msgid
        crc = mavlink2.x25crc(head[1:] + body + self.crc_extra).crc
        return head + body + self.CRC.pack(crc)


_HIL_SENSOR = _Framing(mavlink2.MAVLink_hil_sensor_message)
_HIL_GPS = _Framing(mavlink2.MAVLink_hil_gps_message)
_HIL_STATE_QUATERNION = _Framing(mavlink2.MAVLink_hil_state_quaternion_message)

SIGNATURE_BYTES = 6
"""MAVLink 2 signing: the signature is the first 6 bytes of sha256(secret + header + payload +
CRC + link id + timestamp), the message's last 6 bytes."""


class SignatureFirst(mavlink2.MAVLink):  # type: ignore[misc]
    """pymavlink's parser, with a signature checked before its timestamp counts."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        """False for a signature that does not match; otherwise pymavlink's check (the replay
        window of the stream (link id, system, component), then its timestamp stored)."""
        expected = hashlib.sha256(self.signing.secret_key + bytes(msgbuf[:-SIGNATURE_BYTES])).digest()
        if not hmac.compare_digest(expected[:SIGNATURE_BYTES], bytes(msgbuf[-SIGNATURE_BYTES:])):
            return False
        ok: bool = super().check_signature(msgbuf, srcSystem, srcComponent)
        return ok


class MavlinkCodec:
    """Packs our messages and parses the peer's, for one (system, component) identity.

    ``counters`` (each dropped message counted once): ``bad_crc_or_garbage`` (bytes that are not
    MAVLink, a failed CRC), ``bad_signature``, ``own`` (our own identity: a message of ours sent
    back), ``foreign`` (not ``peer_system_id``), ``unknown`` (a message id the common dialect
    lacks), ``truncated`` (a datagram that ended inside a message), ``undecodable``.
    """

    def __init__(self, system_id: int = 1, component_id: int = 1, peer_system_id: int | None = None,
                 signing_key: bytes | None = None) -> None:
        self.mav = SignatureFirst(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True  # resynchronise on garbage instead of raising
        self.peer_system_id = peer_system_id
        self.counters: Counter[str] = Counter()
        if signing_key is not None:  # sign everything sent; accept only messages signed with this key
            s = self.mav.signing
            s.secret_key, s.sign_outgoing, s.allow_unsigned_callback, s.link_id = signing_key, True, None, 0
            s.timestamp = int((max(time.time(), SIGNING_EPOCH) - SIGNING_EPOCH) * 100_000)  # 10 us units

    # -- sending -----------------------------------------------------------------------------
    def hil_sensor(self, time_usec: int, accel_frd: Sequence[float], gyro_frd: Sequence[float],
                   mag_frd_gauss: Sequence[float], abs_pressure_hpa: float, pressure_alt_m: float,
                   temperature_c: float, fields_updated: int = ALL_SENSOR_BITS, sensor_id: int = 0) -> bytes:
        fields = (time_usec, *accel_frd, *gyro_frd, *mag_frd_gauss, abs_pressure_hpa, 0.0, pressure_alt_m,
                  temperature_c, fields_updated, sensor_id)
        if self.mav.signing.sign_outgoing:
            return bytes(self.mav.hil_sensor_encode(*fields).pack(self.mav))
        return _HIL_SENSOR.frame(self.mav, *fields)

    def hil_gps(self, time_usec: int, gps: dict[str, int]) -> bytes:
        if self.mav.signing.sign_outgoing:
            msg = self.mav.hil_gps_encode(time_usec, gps["fix_type"], gps["lat"], gps["lon"], gps["alt"],
                                          gps["eph"], gps["epv"], gps["vel"], gps["vn"], gps["ve"], gps["vd"],
                                          gps["cog"], gps["satellites_visible"])
            return bytes(msg.pack(self.mav))
        return _HIL_GPS.frame(self.mav, time_usec, gps["lat"], gps["lon"], gps["alt"], gps["eph"], gps["epv"],
                              gps["vel"], gps["vn"], gps["ve"], gps["vd"], gps["cog"], gps["fix_type"],
                              gps["satellites_visible"], 0, 0)  # (wire order; id and yaw 0)

    def hil_state_quaternion(self, time_usec: int, q_wxyz: Sequence[float], rates_frd: Sequence[float],
                             gps: dict[str, int], accel_frd_mg: Sequence[int]) -> bytes:
        if self.mav.signing.sign_outgoing:
            msg = self.mav.hil_state_quaternion_encode(
                time_usec, list(q_wxyz), *rates_frd, gps["lat"], gps["lon"], gps["alt"], gps["vn"], gps["ve"],
                gps["vd"], 0, 0, *accel_frd_mg)
            return bytes(msg.pack(self.mav))
        return _HIL_STATE_QUATERNION.frame(self.mav, time_usec, *q_wxyz, *rates_frd, gps["lat"], gps["lon"],
                                           gps["alt"], gps["vn"], gps["ve"], gps["vd"], 0, 0, *accel_frd_mg)

    def hil_actuator_controls(self, time_usec: int, controls: Sequence[float], armed: bool,
                              lockstep: bool = True) -> bytes:
        padded = [*controls, *([0.0] * (16 - len(controls)))]
        msg = self.mav.hil_actuator_controls_encode(time_usec, padded, (ARMED_BIT | 1) if armed else 1,
                                                    LOCKSTEP_FLAG if lockstep else 0)
        return bytes(msg.pack(self.mav))

    def heartbeat(self) -> bytes:
        msg = self.mav.heartbeat_encode(mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_GENERIC, 0, 0,
                                        mavlink2.MAV_STATE_ACTIVE)
        return bytes(msg.pack(self.mav))

    # -- receiving ---------------------------------------------------------------------------
    def _restart(self) -> None:
        """Forget any partial message: the next byte starts a new one."""
        mav = self.mav
        mav.buf, mav.buf_index, mav.expected_length = bytearray(), 0, mavlink2.HEADER_LEN_V1 + 2

    def parse(self, data: bytes, datagram: bool = False) -> list[Any]:
        """Every whole, valid message in ``data``. From a stream (TCP, serial) a partial message
        waits for the next call; a datagram (UDP) holds whole messages, so what is left partial
        at its end is dropped and counted (``truncated``)."""
        mav = self.mav
        try:
            msgs = mav.parse_buffer(data) or []
        except mavlink2.MAVError:  # not raised with robust parsing; kept as a last guard
            self.counters["undecodable"] += 1
            msgs = []
            self._restart()
        if datagram and mav.buf_len():
            self.counters["truncated"] += 1
            self._restart()
        out = []
        own = (mav.srcSystem, mav.srcComponent)
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA":
                self.counters["bad_signature" if "signature" in str(m.reason) else "bad_crc_or_garbage"] += 1
            elif (m.get_srcSystem(), m.get_srcComponent()) == own:
                self.counters["own"] += 1
            elif self.peer_system_id is not None and m.get_srcSystem() != self.peer_system_id:
                self.counters["foreign"] += 1
            elif kind.startswith("UNKNOWN_"):
                self.counters["unknown"] += 1
            else:
                out.append(m)
        return out
