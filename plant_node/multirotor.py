"""A multirotor with a general rotor layout and per-rotor motor commands: the plant PX4 flies.

The dynamics are the quadrotor model of ``plant_node/quadrotor.py`` (Euler angles, z up, the
same coupling, friction and drag terms), with the torques computed from the layout instead of
the "+" layout's fixed U2, U3, U4:

    F_i = b w_i^2,   tau_x = sum y_i F_i,   tau_y = -sum x_i F_i,   tau_z = sum s_i k F_i,
    Wr = -sum s_i w_i   (the gyroscopic term; for the "+" layout this is w1 - w2 + w3 - w4)

with rotor positions (x_i, y_i) in body FLU metres and ``s_i`` = +1 for a rotor whose drag
torque on the body is positive about z up (one spinning clockwise seen from above).

The input is one normalised command per rotor in [0, 1], as PX4's HIL_ACTUATOR_CONTROLS carries
them. The motor model is PX4's Gazebo one: the commanded speed is ``command * w_max``, followed
with time constant ``motor_tau_up_s`` when speeding up and ``motor_tau_down_s`` when slowing.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from hil_bridge.core.airframes import (
    ARDUPILOT_QUAD,
    GeoOrigin,
    Px4Vehicle,
    RotorAirframe,
    RotorMixer,
    ardupilot_motor_order,
    px4_motor_order,
)
from hil_bridge.core.compiled import kernel
from hil_bridge.core.constants import GRAVITY_M_S2
from hil_bridge.core.coordinates import (
    ENU_TO_NED,
    FLU_TO_FRD,
    body_rates,
    enu_to_ned,
    flu_to_frd,
    quaternion_wxyz,
    rotation_zyx,
)
from hil_bridge.core.protocols import ArduPilotState, ConfigTypes, Parts, Px4Sample
from hil_bridge.core.signals import SignalTable
from plant_node.integrators import INTEGRATORS, Derivatives
from plant_node.px4_sensors import (
    Home,
    Px4Sensors,
    SensorNoise,
    gps_fields,
    specific_force_frd,
    specific_force_in,
)
from plant_node.quadrotor import SENSOR_SIGNALS, QuadrotorInitial, QuadrotorPlant, euler_coefficients

POS = {"min_exclusive": 0.0}
NONNEG = {"min": 0.0}
FOUR = tuple[float, float, float, float]


@dataclass(frozen=True)
class MultirotorParams:
    """Defaults: the 3DR Iris as PX4's Gazebo model describes it (shared/reference/mavlink-px4.md);
    the reference gives no rotor inertia, friction or body drag for it, so those are 0 here."""

    mass_kg: float = field(default=1.5, metadata=POS)
    inertia_x_kg_m2: float = field(default=0.029125, metadata=POS)
    inertia_y_kg_m2: float = field(default=0.029125, metadata=POS)
    inertia_z_kg_m2: float = field(default=0.055225, metadata=POS)
    rotor_inertia_kg_m2: float = field(default=0.0, metadata=NONNEG)
    thrust_coeff_n_s2: float = field(default=5.84e-6, metadata=POS)
    moment_coeff_m: float = field(default=0.06, metadata=NONNEG)
    """Rotor drag torque per unit thrust (k: tau = k F)."""
    rot_friction_x_n_m_s2: float = field(default=0.0, metadata=NONNEG)
    rot_friction_y_n_m_s2: float = field(default=0.0, metadata=NONNEG)
    rot_friction_z_n_m_s2: float = field(default=0.0, metadata=NONNEG)
    trans_drag_x_n_s_m: float = field(default=0.0, metadata=NONNEG)
    trans_drag_y_n_s_m: float = field(default=0.0, metadata=NONNEG)
    trans_drag_z_n_s_m: float = field(default=0.0, metadata=NONNEG)
    motor_tau_up_s: float = field(default=0.0125, metadata=POS)
    motor_tau_down_s: float = field(default=0.025, metadata=POS)
    rotor_speed_max_rad_s: float = field(default=1100.0, metadata=POS)
    rotor_x_m: FOUR = (0.1515, -0.1515, 0.1515, -0.1515)
    """Rotor positions, body FLU, in PX4's motor order (PX4's table has them in FRD)."""
    rotor_y_m: FOUR = (-0.245, 0.1875, 0.245, -0.1875)
    rotor_yaw_sign: FOUR = (-1.0, -1.0, 1.0, 1.0)
    """+1: the rotor's drag torque on the body is positive about z up (it spins clockwise seen
    from above). PX4's positive moment coefficient (counter-clockwise) is -1 here."""
    integrator: str = field(default="rk4", metadata={"choices": tuple(INTEGRATORS)})
    ground_contact: bool = True
    """A flat ground at z = 0: the vehicle rests on it (level, still) while its thrust cannot lift
    it. PX4 starts disarmed on the ground."""

    def hover_command(self) -> float:
        """The command at which the four rotors together carry the weight."""
        w = math.sqrt(self.mass_kg * GRAVITY_M_S2 / (4.0 * self.thrust_coeff_n_s2))
        return w / self.rotor_speed_max_rad_s


def make_derivatives(p: MultirotorParams) -> Derivatives:
    """``f(t, x, w_cmd) -> x'`` for the state layout of :class:`QuadrotorPlant`."""
    a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11 = euler_coefficients(p)
    ix, iy, iz, m = p.inertia_x_kg_m2, p.inertia_y_kg_m2, p.inertia_z_kg_m2, p.mass_kg
    b, k, g = p.thrust_coeff_n_s2, p.moment_coeff_m, GRAVITY_M_S2
    xs, ys, ss = p.rotor_x_m, p.rotor_y_m, p.rotor_yaw_sign
    up, down = 1.0 / p.motor_tau_up_s, 1.0 / p.motor_tau_down_s
    cos, sin = math.cos, math.sin

    def f(t: float, x: Sequence[float], w_cmd: Sequence[float]) -> list[float]:
        phi, th, psi = x[3], x[4], x[5]
        vx, vy, vz, dphi, dth, dpsi = x[6], x[7], x[8], x[9], x[10], x[11]
        w = x[12:16]
        forces = [b * wi * wi for wi in w]
        thrust = sum(forces) / m
        tau_x = sum(y * fi for y, fi in zip(ys, forces))
        tau_y = -sum(xx * fi for xx, fi in zip(xs, forces))
        tau_z = k * sum(s * fi for s, fi in zip(ss, forces))
        wr = -sum(s * wi for s, wi in zip(ss, w))
        cphi, sphi, cth, sth, cpsi, spsi = cos(phi), sin(phi), cos(th), sin(th), cos(psi), sin(psi)
        return [
            vx, vy, vz, dphi, dth, dpsi,
            a9 * vx + (cphi * sth * cpsi + sphi * spsi) * thrust,
            a10 * vy + (cphi * sth * spsi - sphi * cpsi) * thrust,
            a11 * vz + cphi * cth * thrust - g,
            a1 * dth * dpsi + a2 * dphi * dphi + a3 * wr * dth + tau_x / ix,
            a4 * dphi * dpsi + a5 * dth * dth + a6 * wr * dphi + tau_y / iy,
            a7 * dphi * dth + a8 * dpsi * dpsi + tau_z / iz,
            *((c - wi) * (up if c > wi else down) for c, wi in zip(w_cmd, w)),
        ]

    return f


def kernel_coefficients(p: MultirotorParams) -> np.ndarray:
    """The model's constants as :func:`derivatives_kernel` takes them: (a1..a11, b, k, g, 1/tau_up,
    1/tau_down, ix, iy, iz, m, x1..x4, y1..y4, s1..s4)."""
    return np.array([*euler_coefficients(p), p.thrust_coeff_n_s2, p.moment_coeff_m, GRAVITY_M_S2,
                     1.0 / p.motor_tau_up_s, 1.0 / p.motor_tau_down_s, p.inertia_x_kg_m2, p.inertia_y_kg_m2,
                     p.inertia_z_kg_m2, p.mass_kg, *p.rotor_x_m, *p.rotor_y_m, *p.rotor_yaw_sign])


@kernel
def derivatives_kernel(x: np.ndarray, w_cmd: np.ndarray, c: np.ndarray) -> np.ndarray:
    """:func:`make_derivatives`' ``f``, compiled: the same sums in the same order."""
    a1, a2, a3, a4, a5, a6, a7, a8 = c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]
    a9, a10, a11, b, k, g, up, down = c[8], c[9], c[10], c[11], c[12], c[13], c[14], c[15]
    ix, iy, iz, m = c[16], c[17], c[18], c[19]
    phi, th, psi = x[3], x[4], x[5]
    vx, vy, vz, dphi, dth, dpsi = x[6], x[7], x[8], x[9], x[10], x[11]
    total = 0.0
    tau_x = 0.0
    tau_y = 0.0
    tau_z = 0.0
    wr = 0.0
    for i in range(4):
        wi = x[12 + i]
        fi = b * wi * wi
        total += fi
        tau_x += c[24 + i] * fi
        tau_y += c[20 + i] * fi
        tau_z += c[28 + i] * fi
        wr += c[28 + i] * wi
    thrust = total / m
    tau_y, tau_z, wr = -tau_y, k * tau_z, -wr
    cphi, sphi, cth, sth = math.cos(phi), math.sin(phi), math.cos(th), math.sin(th)
    cpsi, spsi = math.cos(psi), math.sin(psi)
    out = np.empty(16)
    out[0], out[1], out[2], out[3], out[4], out[5] = vx, vy, vz, dphi, dth, dpsi
    out[6] = a9 * vx + (cphi * sth * cpsi + sphi * spsi) * thrust
    out[7] = a10 * vy + (cphi * sth * spsi - sphi * cpsi) * thrust
    out[8] = a11 * vz + cphi * cth * thrust - g
    out[9] = a1 * dth * dpsi + a2 * dphi * dphi + a3 * wr * dth + tau_x / ix
    out[10] = a4 * dphi * dpsi + a5 * dth * dth + a6 * wr * dphi + tau_y / iy
    out[11] = a7 * dphi * dth + a8 * dpsi * dpsi + tau_z / iz
    for i in range(4):
        d = w_cmd[i] - x[12 + i]
        out[12 + i] = d * (up if w_cmd[i] > x[12 + i] else down)
    return out


@kernel
def advance_kernel(x: np.ndarray, w_cmd: np.ndarray, c: np.ndarray, h: float, n: int, rk4: bool,
                   ground: bool) -> np.ndarray:
    """``n`` steps ``h`` (RK4, or Euler), with the ground contact of :meth:`MultirotorPlant.advance`
    after each."""
    for _ in range(n):
        k1 = derivatives_kernel(x, w_cmd, c)
        if rk4:
            half = 0.5 * h
            k2 = derivatives_kernel(x + half * k1, w_cmd, c)
            k3 = derivatives_kernel(x + half * k2, w_cmd, c)
            k4 = derivatives_kernel(x + h * k3, w_cmd, c)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        else:
            x = x + h * k1
        if ground and x[2] <= 0.0 and x[8] <= 0.0:
            psi = x[5]
            for i in range(2, 12):
                x[i] = 0.0
            x[5] = psi  # resting, yaw kept
    return x


@dataclass(frozen=True)
class MultirotorInitial(QuadrotorInitial):
    rotors_at_hover: bool = False
    """PX4 starts disarmed, rotors at rest."""


@dataclass(frozen=True)
class Px4Spec:
    """What the plant reports over PX4's simulator interface."""

    home: Home = Home()
    noise: SensorNoise = SensorNoise()
    gps_rate_hz: float = field(default=10.0, metadata={"min_exclusive": 0.0})


@dataclass(frozen=True)
class ArduPilotSpec:
    """How ArduPilot's servo outputs drive the rotors, over its JSON physics backend. The defaults
    are those of ArduPilot's own SITL motor (libraries/SITL/SIM_Motor.cpp) and of its stock
    copter parameters (MOT_PWM_MIN/MAX, MOT_SPIN_MIN/MAX, MOT_THST_EXPO): a PWM value becomes a
    throttle ``c`` in [0, 1] between the spin-min and spin-max points, and the rotor's thrust is
    ``F_max ((1 - expo) c + expo c^2)``, so ArduPilot's thrust linearisation fits the plant."""

    frame: str = field(default="plus", metadata={"choices": tuple(ARDUPILOT_QUAD)})
    """ArduPilot's FRAME_TYPE for FRAME_CLASS 1 (quad): ``plus`` (0, the stock copter.parm's) or
    ``x`` (1). Says which of our rotors is which servo output (by the direction of its arm)."""
    pwm_min_us: float = field(default=1000.0, metadata=POS)
    pwm_max_us: float = field(default=2000.0, metadata=POS)
    spin_min: float = field(default=0.15, metadata={"min": 0.0, "max": 1.0})
    spin_max: float = field(default=0.95, metadata={"min": 0.0, "max": 1.0})
    thrust_expo: float = field(default=0.65, metadata={"min": 0.0, "max": 1.0})
    gyro_noise_rad_s: float = field(default=0.0, metadata=NONNEG)
    """White noise on each gyro sample (standard deviation); ArduPilot's SITL adds its own."""
    accel_noise_m_s2: float = field(default=0.0, metadata=NONNEG)

    def throttle(self, pwm_us: float) -> float:
        """ArduPilot's throttle ``c`` in [0, 1] for a PWM value (SIM_Motor's pwm_to_command)."""
        span = self.pwm_max_us - self.pwm_min_us
        low, high = self.pwm_min_us + self.spin_min * span, self.pwm_min_us + self.spin_max * span
        return min(max((pwm_us - low) / (high - low), 0.0), 1.0)

    def speed_command(self, pwm_us: float) -> float:
        """The normalised rotor-speed command whose thrust ArduPilot's expo curve gives for ``pwm_us``."""
        c = self.throttle(pwm_us)
        return math.sqrt((1.0 - self.thrust_expo) * c + self.thrust_expo * c * c)


class MultirotorPlant:
    """Four rotors in any layout, commanded one by one with normalised commands."""

    state: ClassVar[SignalTable] = QuadrotorPlant.state
    outputs: ClassVar[SignalTable] = QuadrotorPlant.outputs
    inputs: ClassVar[SignalTable] = SignalTable.of(("m1", "1"), ("m2", "1"), ("m3", "1"), ("m4", "1"))
    extras: ClassVar[SignalTable] = QuadrotorPlant.extras
    motor_count: ClassVar[int] = 4
    sensor_signals: ClassVar[Mapping[str, tuple[str, ...]]] = SENSOR_SIGNALS
    position_enu: ClassVar[tuple[str, str, str]] = ("x", "y", "z")

    @classmethod
    def config_types(cls, raw: Mapping[str, Any]) -> ConfigTypes:
        return {"params": MultirotorParams, "initial": MultirotorInitial, "px4": Px4Spec,
                "ardupilot": ArduPilotSpec}

    def __init__(self, parts: Mapping[str, Any], dt_s: float, substeps: int,
                 rng: np.random.Generator) -> None:
        self.params: MultirotorParams = parts["params"]
        self.initial: MultirotorInitial = parts["initial"]
        self.px4: Px4Spec = parts["px4"]
        self.ardupilot: ArduPilotSpec = parts.get("ardupilot", ArduPilotSpec())
        self.dt_s, self.substeps, self.h = dt_s, substeps, dt_s / substeps
        self._c = kernel_coefficients(self.params)
        self._w_scale = [1.0] * 4  # each rotor's share of its commanded speed (MotorFaults)
        # Load the compiled kernels now, not in the first tick (hil_bridge.core.compiled: warm-up).
        self.advance(self.initial_state(), self.safe_input(), 0)
        self._rng = rng
        self._sensors: Px4Sensors | None = None  # built on first use: the field model takes a moment
        self._motor_order: list[int] | None = None
        self._ardupilot_order: list[int] | None = None

    @property
    def motor_order(self) -> list[int]:
        """Our rotor index for each PX4 motor (controls index); ValueError for a non-PX4 layout."""
        if self._motor_order is None:
            p = self.params
            self._motor_order = px4_motor_order(p.rotor_x_m, p.rotor_y_m, p.rotor_yaw_sign)
        return self._motor_order

    # -- PX4's simulator interface (hil_bridge.core.protocols.Px4Plant) ---------------------------

    @classmethod
    def airframe(cls, params: MultirotorParams) -> RotorAirframe:
        """The rotors and motor constants an autopilot's mixer needs."""
        p = params
        return RotorAirframe(tuple(p.rotor_x_m), tuple(p.rotor_y_m), tuple(p.rotor_yaw_sign),
                             p.moment_coeff_m, p.thrust_coeff_n_s2, p.rotor_speed_max_rad_s)

    @classmethod
    def px4_vehicle(cls, parts: Parts) -> Px4Vehicle:
        home: Home = parts["px4"].home
        return Px4Vehicle(GeoOrigin(home.lat_deg, home.lon_deg, home.alt_m),
                          RotorMixer(cls.airframe(parts["params"])))

    @property
    def px4_gps_rate_hz(self) -> float:
        return self.px4.gps_rate_hz

    def from_px4(self, controls: Sequence[float]) -> list[float]:
        """PX4's motor commands (its order) as this plant's inputs (our rotor order)."""
        u = [0.0] * 4
        for px4_index, rotor in enumerate(self.motor_order):
            u[rotor] = float(controls[px4_index])
        return u

    def px4_sample(self, x: Sequence[float], u: Sequence[float]) -> Px4Sample:
        """HIL_SENSOR, HIL_GPS and ground-truth quantities for state ``x`` under input ``u``.

        Each rotation and rate is computed once and shared by the sensors and the ground truth;
        the noise is one draw of 13 standard normals a step (GPS 3, then the sensors' 10), the
        same numbers, in the same order, as one draw at a time."""
        if self._sensors is None:
            self._sensors = Px4Sensors(self.px4.home, self.px4.noise, 1.0 / self.dt_s, self._rng)
        accel_enu = derivatives_kernel(np.asarray(x, float), np.asarray(self.rotor_commands(u), float),
                                       self._c)[6:9].tolist()
        if self.params.ground_contact and x[2] <= 0.0 and accel_enu[2] < 0.0:
            accel_enu = [0.0, 0.0, 0.0]  # resting on the ground
        phi, theta, psi = x[3], x[4], x[5]
        r = rotation_zyx(phi, theta, psi)
        r_ned_frd = ENU_TO_NED @ r @ FLU_TO_FRD
        sf = specific_force_in(accel_enu, r)
        rates = flu_to_frd(body_rates(phi, theta, x[9], x[10], x[11]))
        normal = self._rng.standard_normal(3 + Px4Sensors.NOISE_DRAWS).tolist()
        n, home, vel = self.px4.noise, self.px4.home, x[6:9]
        truth = gps_fields(home, x[0:3], vel)
        if n.gps_horizontal_m or n.gps_vertical_m:
            h, v = n.gps_horizontal_m, n.gps_vertical_m
            gps = gps_fields(home, [x[0] + h * normal[0], x[1] + h * normal[1], x[2] + v * normal[2]], vel)
        else:  # x + 0 * noise is x: the same integers (the draws are still made, for the sensors')
            gps = dict(truth)
        return {
            "sensor": self._sensors.sample_of(sf, rates, r_ned_frd, x[2], normal[3:]),
            "gps": gps,
            "truth": truth,
            "quaternion": quaternion_wxyz(r_ned_frd),
            "rates_frd": rates,
            "accel_frd_mg": tuple(round(a / GRAVITY_M_S2 * 1000) for a in sf),
        }

    # -- ArduPilot's JSON physics backend (hil_bridge.core.protocols.ArduPilotPlant) -------------

    @property
    def ardupilot_order(self) -> list[int]:
        """Our rotor index for each ArduPilot motor (servo output); ValueError for another layout."""
        if self._ardupilot_order is None:
            p = self.params
            self._ardupilot_order = ardupilot_motor_order(p.rotor_x_m, p.rotor_y_m, p.rotor_yaw_sign,
                                                          self.ardupilot.frame)
        return self._ardupilot_order

    def from_ardupilot(self, pwm_us: Sequence[int]) -> list[float]:
        """Servo outputs 1-4 (PWM, microseconds) as our rotors' speed commands; the rest unused."""
        u = [0.0] * 4
        for servo, rotor in enumerate(self.ardupilot_order):
            u[rotor] = self.ardupilot.speed_command(float(pwm_us[servo]))
        return u

    def ardupilot_state(self, x: Sequence[float], u: Sequence[float]) -> ArduPilotState:
        """IMU, position, velocity and attitude in NED and body FRD, for state ``x`` under ``u``."""
        accel_enu = derivatives_kernel(np.asarray(x, float), np.asarray(self.rotor_commands(u), float),
                                       self._c)[6:9].tolist()
        if self.params.ground_contact and x[2] <= 0.0 and accel_enu[2] < 0.0:
            accel_enu = [0.0, 0.0, 0.0]  # resting on the ground
        gyro = np.array(flu_to_frd(body_rates(x[3], x[4], x[9], x[10], x[11])))
        accel = np.array(specific_force_frd(accel_enu, x[3], x[4], x[5]))
        a = self.ardupilot
        if a.gyro_noise_rad_s:
            gyro += a.gyro_noise_rad_s * self._rng.standard_normal(3)
        if a.accel_noise_m_s2:
            accel += a.accel_noise_m_s2 * self._rng.standard_normal(3)
        r_ned_frd = ENU_TO_NED @ rotation_zyx(x[3], x[4], x[5]) @ FLU_TO_FRD
        return {"gyro": (float(gyro[0]), float(gyro[1]), float(gyro[2])),
                "accel_body": (float(accel[0]), float(accel[1]), float(accel[2])),
                "position": enu_to_ned(x[0:3]), "velocity": enu_to_ned(x[6:9]),
                "quaternion": quaternion_wxyz(r_ned_frd)}

    def rotor_commands(self, u: Sequence[float]) -> list[float]:
        """Commanded rotor speeds (rad/s): the normalised commands, clipped to [0, 1], times w_max."""
        w_max = self.params.rotor_speed_max_rad_s
        return [min(max(c, 0.0), 1.0) * w_max * s for c, s in zip(u, self._w_scale)]

    def set_motor_efficiency(self, efficiency: Sequence[float]) -> None:
        """Rotor i (our order: input m(i+1)) gives ``efficiency[i]`` of its thrust: it reaches
        sqrt(efficiency) of the commanded speed (thrust b w^2), as a motor short of power would."""
        self._w_scale = [math.sqrt(e) for e in efficiency]

    def initial_state(self) -> list[float]:
        i = self.initial
        w0 = self.params.hover_command() * self.params.rotor_speed_max_rad_s if i.rotors_at_hover else 0.0
        return [*i.position_m, *i.attitude_rad, *i.velocity_m_s, *i.angular_rate_rad_s, w0, w0, w0, w0]

    def advance(self, x: Sequence[float], u: Sequence[float], tick: int, first: int = 0,
                count: int | None = None) -> list[float]:
        """The compiled sub-steps (:func:`advance_kernel`): the model has no explicit time."""
        n = self.substeps - first if count is None else count
        out: list[float] = advance_kernel(np.asarray(x, float), np.asarray(self.rotor_commands(u), float),
                                          self._c, self.h, n, self.params.integrator == "rk4",
                                          self.params.ground_contact).tolist()
        return out

    def measure(self, x: Sequence[float], tick: int) -> list[float]:
        return list(x[:12])

    def extras_row(self, x: Sequence[float], u: Sequence[float], tick: int) -> list[float]:
        return self.rotor_commands(u)

    def safe_input(self) -> list[float]:
        """Motors off."""
        return [0.0, 0.0, 0.0, 0.0]


if TYPE_CHECKING:  # mypy holds the classes to the plugin contract (hil_bridge.core.protocols)
    from hil_bridge.core.protocols import ArduPilotPlant, MotorFaults, PlantModel, Px4Plant, SensorFaults

    _plant: type[PlantModel] = MultirotorPlant
    _px4: type[Px4Plant] = MultirotorPlant
    _motors: type[MotorFaults] = MultirotorPlant
    _sensors: type[SensorFaults] = MultirotorPlant
    _ardupilot: type[ArduPilotPlant] = MultirotorPlant
