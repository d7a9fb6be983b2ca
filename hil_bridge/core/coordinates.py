"""Frames at the boundary with PX4: named, pure conversions, each tested both ways.

Our quadrotor model's world frame is ENU (x east, y north, z up) and its body frame is FLU
(x forward, y left, z up), with ZYX Euler angles: ``R = Rz(psi) Ry(theta) Rx(phi)`` maps body
vectors to world vectors (its third column is the thrust direction in the model's x'' and y''
equations). PX4 uses NED (north, east, down) and FRD (forward, right, down).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Vec3 = tuple[float, float, float]

ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""NED coordinates of an ENU vector (its own inverse)."""
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])
"""FRD coordinates of an FLU vector (its own inverse)."""


def enu_to_ned(v: Sequence[float]) -> Vec3:
    return (v[1], v[0], -v[2])


def ned_to_enu(v: Sequence[float]) -> Vec3:
    return (v[1], v[0], -v[2])


def flu_to_frd(v: Sequence[float]) -> Vec3:
    return (v[0], -v[1], -v[2])


def frd_to_flu(v: Sequence[float]) -> Vec3:
    return (v[0], -v[1], -v[2])


def rotation_zyx(phi: float, theta: float, psi: float) -> np.ndarray:
    """``Rz(psi) Ry(theta) Rx(phi)``: body vectors to world vectors."""
    cf, sf, ct, st = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array([[cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
                     [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
                     [-st, ct * sf, ct * cf]])


def euler_zyx(r: np.ndarray) -> Vec3:
    """(roll, pitch, yaw) of a rotation matrix, ZYX convention (pitch in [-pi/2, pi/2])."""
    pitch = -math.asin(max(-1.0, min(1.0, float(r[2, 0]))))
    return (math.atan2(float(r[2, 1]), float(r[2, 2])), pitch, math.atan2(float(r[1, 0]), float(r[0, 0])))


def attitude_enu_flu_to_ned_frd(phi: float, theta: float, psi: float) -> Vec3:
    """Our (roll, pitch, yaw) as PX4's: the same physical attitude, ENU/FLU -> NED/FRD.

    Works out to (phi, -theta, pi/2 - psi) wrapped; computed through the rotation so that
    the identity is checked, not assumed.
    """
    return euler_zyx(ENU_TO_NED @ rotation_zyx(phi, theta, psi) @ FLU_TO_FRD)


def attitude_ned_frd_to_enu_flu(roll: float, pitch: float, yaw: float) -> Vec3:
    return euler_zyx(ENU_TO_NED @ rotation_zyx(roll, pitch, yaw) @ FLU_TO_FRD)


def quaternion_wxyz(r: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix, w >= 0."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r.tolist()  # (floats: an array's items are slow)
    w = math.sqrt(max(0.0, 1.0 + r00 + r11 + r22)) / 2.0
    x = math.copysign(math.sqrt(max(0.0, 1.0 + r00 - r11 - r22)) / 2.0, r21 - r12)
    y = math.copysign(math.sqrt(max(0.0, 1.0 - r00 + r11 - r22)) / 2.0, r02 - r20)
    z = math.copysign(math.sqrt(max(0.0, 1.0 - r00 - r11 + r22)) / 2.0, r10 - r01)
    return (w, x, y, z)


def body_rates(phi: float, theta: float, dphi: float, dtheta: float, dpsi: float) -> Vec3:
    """Body angular rates (p, q, r), in the body frame of the Euler angles, from Euler rates."""
    sf, cf, st, ct = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
    return (dphi - dpsi * st, dtheta * cf + dpsi * ct * sf, -dtheta * sf + dpsi * ct * cf)


def rotation_from_quaternion(w: float, x: float, y: float, z: float) -> np.ndarray:
    """The rotation matrix of unit quaternion (w, x, y, z)."""
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def euler_rates(phi: float, theta: float, p: float, q: float, r: float) -> Vec3:
    """Euler-angle rates from body rates (the inverse of :func:`body_rates`)."""
    sf, cf, ct, tt = math.sin(phi), math.cos(phi), math.cos(theta), math.tan(theta)
    return (p + (q * sf + r * cf) * tt, q * cf - r * sf, (q * sf + r * cf) / ct)
