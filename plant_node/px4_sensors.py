"""Sensor models for PX4's simulator interface: what a real IMU, magnetometer, barometer and GPS
would report for the quadrotor's state, in PX4's frames and units.

- Accelerometer: specific force (acceleration minus gravity) in body FRD, m/s^2: about
  (0, 0, -9.81) at rest.
- Gyroscope: body rates in FRD, rad/s.
- Magnetometer: the geomagnetic field at the home location from the IGRF model (``ppigrf``;
  IGRF and WMM agree to a few nT, far inside PX4's 0.2 gauss / 20 degree checks), rotated into
  body FRD, in gauss.
- Barometer: ISA troposphere, hPa and degrees C, from the altitude above sea level.
- GPS: a flat-earth offset from home (exact to well under a centimetre within a few km), in
  degE7, mm, cm/s, cdeg.

Noise is white, seeded, with the ADIS16448 densities PX4's own simulation uses (gyro
3.4e-4 rad/s/sqrt(Hz), accel 4e-3 m/s^2/sqrt(Hz)): PX4 marks a sensor stale after 100
identical values, so noise is required, not optional.
"""

from __future__ import annotations

import datetime
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from hil_bridge.core.constants import GRAVITY_M_S2, MAVLINK_DEG_SCALE
from hil_bridge.core.coordinates import ENU_TO_NED, FLU_TO_FRD, body_rates, flu_to_frd, rotation_zyx
from hil_bridge.core.protocols import Px4SensorSample

EARTH_RADIUS_M = 6_378_137.0
"""WGS-84 equatorial radius, for the flat-earth GPS offset."""
SEA_LEVEL_HPA = 1013.25
SEA_LEVEL_K = 288.15
LAPSE_K_M = 0.0065


@dataclass(frozen=True)
class Home:
    """PX4's default SITL home (Zurich)."""

    lat_deg: float = field(default=47.397742, metadata={"min": -90.0, "max": 90.0})
    lon_deg: float = field(default=8.545594, metadata={"min": -180.0, "max": 180.0})
    alt_m: float = 488.0
    """Altitude above mean sea level of the local origin (z = 0)."""
    year: float = 2026.0
    """Decimal year of the geomagnetic field."""


@dataclass(frozen=True)
class SensorNoise:
    gyro_density_rad_s_rthz: float = field(default=3.4e-4, metadata={"min": 0.0})
    accel_density_m_s2_rthz: float = field(default=4.0e-3, metadata={"min": 0.0})
    mag_gauss: float = field(default=1.0e-3, metadata={"min": 0.0})
    baro_hpa: float = field(default=0.01, metadata={"min": 0.0})
    gps_horizontal_m: float = field(default=0.0, metadata={"min": 0.0})
    """White noise on HIL_GPS's position (0 by default: PX4 checks the GPS for drift, and white
    noise at 10 Hz reads as metres per second of it)."""
    gps_vertical_m: float = field(default=0.0, metadata={"min": 0.0})


def field_ned_gauss(home: Home) -> tuple[float, float, float]:
    """The IGRF field at ``home``, NED, in gauss (1 gauss = 1e5 nT)."""
    import ppigrf
    year = int(home.year)
    date = datetime.datetime(year, 1, 1) + datetime.timedelta(days=365.25 * (home.year - year))
    enu = ppigrf.igrf(home.lon_deg, home.lat_deg, home.alt_m / 1000, date)  # nT, east, north, up
    be, bn, bu = (float(np.squeeze(b)) for b in enu)
    return (bn / 1e5, be / 1e5, -bu / 1e5)


def pressure_hpa(alt_msl_m: float) -> float:
    """ISA troposphere: p = p0 (1 - L h / T0)^(g M / (R L))."""
    return float(SEA_LEVEL_HPA * (1.0 - LAPSE_K_M * alt_msl_m / SEA_LEVEL_K) ** 5.25588)


def temperature_c(alt_msl_m: float) -> float:
    return SEA_LEVEL_K - LAPSE_K_M * alt_msl_m - 273.15


def specific_force_frd(accel_enu: Sequence[float], phi: float, theta: float, psi: float) -> tuple[float, ...]:
    """What an accelerometer reads: (a - g) rotated into the body, FRD; g = (0, 0, -9.81) ENU."""
    return specific_force_in(accel_enu, rotation_zyx(phi, theta, psi))


def specific_force_in(accel_enu: Sequence[float], r_enu_flu: np.ndarray) -> tuple[float, ...]:
    """:func:`specific_force_frd` for an attitude given as its rotation (body FLU to ENU), so that a
    caller that has it already does not build it again."""
    f_flu = r_enu_flu.T @ np.array([accel_enu[0], accel_enu[1], accel_enu[2] + GRAVITY_M_S2])
    return flu_to_frd(f_flu.tolist())


def gps_fields(home: Home, pos_enu: Sequence[float], vel_enu: Sequence[float], eph_m: float = 0.5,
               epv_m: float = 0.8) -> dict[str, int]:
    """HIL_GPS fields for a local ENU position and velocity (flat earth around home)."""
    lat = home.lat_deg + math.degrees(pos_enu[1] / EARTH_RADIUS_M)
    lon = home.lon_deg + math.degrees(pos_enu[0] / (EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))))
    vn, ve, vd = vel_enu[1], vel_enu[0], -vel_enu[2]
    speed = math.hypot(vn, ve)
    cog = round(math.degrees(math.atan2(ve, vn)) % 360 * 100) if speed > 0.1 else 65535
    return {"fix_type": 3, "lat": round(lat * MAVLINK_DEG_SCALE), "lon": round(lon * MAVLINK_DEG_SCALE),
            "alt": round((home.alt_m + pos_enu[2]) * 1000),
            "eph": round(eph_m * 100), "epv": round(epv_m * 100),
            "vel": round(speed * 100), "vn": round(vn * 100), "ve": round(ve * 100), "vd": round(vd * 100),
            "cog": cog, "satellites_visible": 10}


class Px4Sensors:
    """Samples every sensor for one quadrotor state (ENU/FLU model, Euler-rate state layout)."""

    NOISE_DRAWS = 10
    """Standard normal draws per sample, in this order: accelerometer (3), gyroscope (3),
    magnetometer (3), barometer (1)."""

    def __init__(self, home: Home, noise: SensorNoise, rate_hz: float, rng: np.random.Generator) -> None:
        self.home, self.noise, self.rng = home, noise, rng
        self.field_ned = np.array(field_ned_gauss(home))
        self.sqrt_rate = math.sqrt(rate_hz)
        self._accel_sd = noise.accel_density_m_s2_rthz * self.sqrt_rate  # m/s^2 per sample
        self._gyro_sd = noise.gyro_density_rad_s_rthz * self.sqrt_rate  # rad/s per sample

    def sample(self, x: Sequence[float], accel_enu: Sequence[float]) -> Px4SensorSample:
        """HIL_SENSOR quantities for state ``x`` (x, y, z, phi, theta, psi, velocities, Euler rates)."""
        phi, theta, psi = x[3], x[4], x[5]
        r = rotation_zyx(phi, theta, psi)
        rates = flu_to_frd(body_rates(phi, theta, x[9], x[10], x[11]))
        return self.sample_of(specific_force_in(accel_enu, r), rates, ENU_TO_NED @ r @ FLU_TO_FRD, x[2],
                              self.rng.standard_normal(self.NOISE_DRAWS).tolist())

    def sample_of(self, specific_force_frd: Sequence[float], rates_frd: Sequence[float],
                  r_ned_frd: np.ndarray, z_m: float, normal: Sequence[float]) -> Px4SensorSample:
        """:meth:`sample` from what a plant has computed already: the specific force (m/s^2) and
        body rates (rad/s) in FRD, the attitude (body FRD to NED), the height above home (m),
        and :data:`NOISE_DRAWS` standard normal draws."""
        a, g, b, n = self._accel_sd, self._gyro_sd, self.noise.mag_gauss, normal
        f, w = specific_force_frd, rates_frd
        m = (r_ned_frd.T @ self.field_ned).tolist()
        alt = self.home.alt_m + z_m
        return {"accel_frd": (f[0] + a * n[0], f[1] + a * n[1], f[2] + a * n[2]),
                "gyro_frd": (w[0] + g * n[3], w[1] + g * n[4], w[2] + g * n[5]),
                "mag_frd_gauss": (m[0] + b * n[6], m[1] + b * n[7], m[2] + b * n[8]),
                "abs_pressure_hpa": pressure_hpa(alt) + self.noise.baro_hpa * n[9],
                "pressure_alt_m": alt, "temperature_c": temperature_c(alt)}
