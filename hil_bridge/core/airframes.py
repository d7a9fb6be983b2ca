"""What the autopilots assume of an airframe: where PX4 and ArduPilot put each motor, which of a
plant's rotors is which autopilot motor, and how a body wrench is shared out among the rotors. A
plant that serves PX4 answers from its own geometry with these
(:meth:`hil_bridge.core.protocols.Px4Plant.px4_vehicle`); the bridge names no rotor and no
parameter of any plant."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from hil_bridge.core.coordinates import flu_to_frd, frd_to_flu

# PX4's quadrotor-x allocation for the Iris (airframe 10016), body FRD: (x, y, moment coefficient);
# a positive moment coefficient is a counter-clockwise rotor (shared/reference/mavlink-px4.md).
PX4_QUAD_X_IRIS: tuple[tuple[float, float, float], ...] = (
    (0.1515, 0.245, 0.05), (-0.1515, -0.1875, 0.05), (0.1515, -0.245, -0.05), (-0.1515, 0.1875, -0.05))


def px4_motor_order(rotor_x_m: Sequence[float], rotor_y_m: Sequence[float], rotor_yaw_sign: Sequence[float],
                    px4: Sequence[tuple[float, float, float]] = PX4_QUAD_X_IRIS) -> list[int]:
    """For each PX4 motor (controls index), the index of our rotor in the same quadrant (front or
    back, left or right) turning the same way: PX4's motor order is its quadrotor-x layout's,
    whatever the arm lengths (its CA_ROTOR*_PX/PY parameters give those). Rotors are in body FLU
    with yaw sign +1 for a clockwise rotor (its drag torque is positive about z up). Raises
    ValueError if a PX4 motor has no single counterpart (a rotor on an axis has no quadrant)."""
    order = []
    for i, (x_frd, y_frd, km) in enumerate(px4):
        x, y, _ = frd_to_flu((x_frd, y_frd, 0.0))
        sign = -1.0 if km > 0 else 1.0
        match = [j for j in range(len(rotor_x_m)) if rotor_x_m[j] * x > 0 and rotor_y_m[j] * y > 0
                 and rotor_yaw_sign[j] == sign]
        if len(match) != 1:
            raise ValueError(f"PX4 motor {i + 1} at FRD ({x_frd}, {y_frd}) has no single counterpart in "
                             "plant.params.rotor_x_m / rotor_y_m / rotor_yaw_sign")
        order.append(match[0])
    return order


# ArduPilot's quadrotor motor tables (libraries/AP_Motors/AP_MotorsMatrix.cpp, and the same in its
# SITL, libraries/SITL/SIM_Frame.cpp): (arm angle clockwise from the nose in degrees, yaw factor),
# motor 1 first; yaw factor +1 is a counter-clockwise rotor (AP_MOTORS_MATRIX_YAW_FACTOR_CCW).
ARDUPILOT_QUAD: dict[str, tuple[tuple[float, float], ...]] = {
    "plus": ((90.0, 1.0), (-90.0, 1.0), (0.0, -1.0), (180.0, -1.0)),  # FRAME_TYPE 0, copter.parm's
    "x": ((45.0, 1.0), (-135.0, 1.0), (-45.0, -1.0), (135.0, -1.0)),  # FRAME_TYPE 1
}
"""FRAME_CLASS 1 (quad). Plus: 1 right, 2 left (both counter-clockwise), 3 front, 4 back (clockwise).
X: 1 front right, 2 back left (counter-clockwise), 3 front left, 4 back right (clockwise): the
same numbering as PX4's quad X (PX4_QUAD_X_IRIS), on a square frame."""


def ardupilot_motor_order(rotor_x_m: Sequence[float], rotor_y_m: Sequence[float],
                          rotor_yaw_sign: Sequence[float], frame: str) -> list[int]:
    """For each ArduPilot motor (servo output 1..4), the index of our rotor on its arm turning its
    way. ArduPilot's tables give directions only (its mixer assumes a symmetric frame), so a rotor
    matches by the direction of its arm (within 1 degree) and its sense of rotation. Rotors are in
    body FLU, yaw sign +1 for a clockwise rotor. ValueError if a motor has no single counterpart."""
    order = []
    for i, (angle_deg, yaw_factor) in enumerate(ARDUPILOT_QUAD[frame]):
        sign = -yaw_factor  # counter-clockwise (+1 in ArduPilot's table) is -1 here
        match = []
        for j in range(len(rotor_x_m)):
            x_frd, y_frd, _ = flu_to_frd((rotor_x_m[j], rotor_y_m[j], 0.0))
            arm_deg = math.degrees(math.atan2(y_frd, x_frd))
            off = (arm_deg - angle_deg + 180.0) % 360.0 - 180.0
            if abs(off) < 1.0 and math.hypot(x_frd, y_frd) > 0.0 and rotor_yaw_sign[j] == sign:
                match.append(j)
        if len(match) != 1:
            raise ValueError(f"ArduPilot motor {i + 1} of a quad {frame} ({angle_deg:g} degrees from the "
                             f"nose, {'counter-' if yaw_factor > 0 else ''}clockwise) has no single "
                             "counterpart in plant.params.rotor_x_m / rotor_y_m / rotor_yaw_sign")
        order.append(match[0])
    return order


class GeoOrigin(NamedTuple):
    """Where a plant's local ENU origin (x = y = z = 0) is on the earth."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    """Above mean sea level."""


@dataclass(frozen=True)
class RotorAirframe:
    """A multirotor as an autopilot's mixer sees it: its rotors, in the plant's input order, and
    the motor constants. Rotor positions in body FLU (m); yaw sign +1 for a rotor whose drag
    torque on the body is positive about z up (clockwise seen from above)."""

    rotor_x_m: tuple[float, ...]
    rotor_y_m: tuple[float, ...]
    rotor_yaw_sign: tuple[float, ...]
    moment_coeff_m: float
    """Rotor drag torque per unit thrust (k: tau = k F)."""
    thrust_coeff_n_s2: float
    """F = b w^2 (N per (rad/s)^2)."""
    rotor_speed_max_rad_s: float
    """The speed a normalised command of 1 asks for."""

    def px4_order(self) -> list[int]:
        """Our rotor index for each PX4 motor (:func:`px4_motor_order`)."""
        return px4_motor_order(self.rotor_x_m, self.rotor_y_m, self.rotor_yaw_sign)


class RotorMixer:
    """A body wrench (thrust N; torques about body FLU x, y, z, N m) as PX4's normalised motor
    outputs for a four-rotor airframe: solved for each rotor's thrust, then command =
    sqrt(F / b) / w_max, clipped to [0, 1], in PX4's motor order."""

    def __init__(self, frame: RotorAirframe) -> None:
        xs, ys, ss, k = frame.rotor_x_m, frame.rotor_y_m, frame.rotor_yaw_sign, frame.moment_coeff_m
        self.inv = np.linalg.inv(np.array([[1.0] * len(xs), ys, [-x for x in xs], [k * s for s in ss]]))
        self.b, self.w_max = frame.thrust_coeff_n_s2, frame.rotor_speed_max_rad_s
        self.order = frame.px4_order()

    def __call__(self, wrench: Sequence[float]) -> list[float]:
        forces = self.inv @ np.array(wrench)
        ours = [min(1.0, math.sqrt(max(f, 0.0) / self.b) / self.w_max) for f in forces]
        return [ours[rotor] for rotor in self.order]


@dataclass(frozen=True)
class Px4Vehicle:
    """What our controller, in PX4's place, knows of the vehicle it flies (an autopilot knows its
    airframe): where the plant's local origin is, to read HIL_STATE_QUATERNION's position, and
    how a body wrench becomes PX4's motor outputs."""

    origin: GeoOrigin
    mix: Callable[[Sequence[float]], list[float]]
    """(thrust N, torques about body FLU x, y, z in N m) -> PX4's controls, its motor order."""
