"""The thesis's quadrotor: 6 DOF, Euler angles, z up, first-order rotors, and its mixer.

Model and parameter set after Madani & Benallegue, as given in
``shared/reference/plants-and-controllers.md`` section 1::

    phi''  = a1 th' psi' + a2 phi'^2 + a3 Wr th' + b1 U2
    th''   = a4 phi' psi' + a5 th'^2 + a6 Wr phi' + b2 U3
    psi''  = a7 phi' th' + a8 psi'^2 + b3 U4
    x''    = a9 x' + ux U1/m,  y'' = a10 y' + uy U1/m,  z'' = a11 z' + cos(phi) cos(th) U1/m - g

The plant's input is (U1, U2, U3, U4). The mixer inverts the rotor map, clips each w^2 to
[w_min^2, w_max^2], and the rotors follow their commands with a first-order lag.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from hil_bridge.core.compiled import kernel
from hil_bridge.core.constants import GRAVITY_M_S2
from hil_bridge.core.protocols import ConfigTypes
from hil_bridge.core.signals import SignalTable
from plant_node.integrators import Derivatives

POSITIVE = {"min_exclusive": 0.0}
NON_NEGATIVE = {"min": 0.0}


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical parameters (Madani & Benallegue's set, as in the reference's table 1)."""

    mass_kg: float = field(default=0.486, metadata=POSITIVE)
    arm_length_m: float = field(default=0.25, metadata=POSITIVE)
    inertia_x_kg_m2: float = field(default=3.8278e-3, metadata=POSITIVE)
    inertia_y_kg_m2: float = field(default=3.8278e-3, metadata=POSITIVE)
    inertia_z_kg_m2: float = field(default=7.6566e-3, metadata=POSITIVE)
    rotor_inertia_kg_m2: float = field(default=2.8385e-5, metadata=NON_NEGATIVE)
    thrust_coeff_n_s2: float = field(default=2.9842e-5, metadata=POSITIVE)
    drag_coeff_n_m_s2: float = field(default=3.2320e-7, metadata=POSITIVE)
    rot_friction_x_n_m_s2: float = field(default=5.5670e-4, metadata=NON_NEGATIVE)
    rot_friction_y_n_m_s2: float = field(default=5.5670e-4, metadata=NON_NEGATIVE)
    rot_friction_z_n_m_s2: float = field(default=6.3540e-4, metadata=NON_NEGATIVE)
    trans_drag_x_n_s_m: float = field(default=5.5670e-4, metadata=NON_NEGATIVE)
    trans_drag_y_n_s_m: float = field(default=5.5670e-4, metadata=NON_NEGATIVE)
    trans_drag_z_n_s_m: float = field(default=6.3540e-4, metadata=NON_NEGATIVE)
    motor_tau_s: float = field(default=0.02, metadata=POSITIVE)
    """Rotor time constant ("tens of ms" in the reference); 20 ms chosen."""
    rotor_speed_min_rad_s: float = field(default=0.0, metadata=NON_NEGATIVE)
    rotor_speed_max_rad_s: float = field(default=400.0, metadata=POSITIVE)
    """About twice the hover speed (~200 rad/s), i.e. four times the hover thrust."""
    integrator: str = field(default="rk4", metadata={"choices": ("rk4", "euler")})

    def hover_speed_rad_s(self) -> float:
        """w = sqrt(m g / 4 b): the rotor speed at which thrust balances weight."""
        return math.sqrt(self.mass_kg * GRAVITY_M_S2 / (4.0 * self.thrust_coeff_n_s2))


@dataclass(frozen=True)
class QuadrotorInitial:
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    attitude_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Roll phi, pitch theta, yaw psi."""
    velocity_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angular_rate_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Euler-angle rates (phi', theta', psi'), as in the model."""
    rotors_at_hover: bool = True
    """Start with every rotor at the hover speed (else at rest)."""


def euler_coefficients(p: Any) -> tuple[float, ...]:
    """(a1, ..., a11) of the reference's model from a parameter set with the usual field names
    (inertias, rotor inertia, rotational friction, translational drag, mass)."""
    ix, iy, iz = p.inertia_x_kg_m2, p.inertia_y_kg_m2, p.inertia_z_kg_m2
    m = p.mass_kg
    return ((iy - iz) / ix, -p.rot_friction_x_n_m_s2 / ix, -p.rotor_inertia_kg_m2 / ix,
            (iz - ix) / iy, -p.rot_friction_y_n_m_s2 / iy, p.rotor_inertia_kg_m2 / iy,
            (ix - iy) / iz, -p.rot_friction_z_n_m_s2 / iz,
            -p.trans_drag_x_n_s_m / m, -p.trans_drag_y_n_s_m / m, -p.trans_drag_z_n_s_m / m)


def coefficients(p: QuadrotorParams) -> np.ndarray:
    """The model's constants as :func:`derivatives` takes them:
    (a1..a11, b1, b2, b3, b, d, m, 1/tau, g)."""
    b1, b2, b3 = (p.arm_length_m / p.inertia_x_kg_m2, p.arm_length_m / p.inertia_y_kg_m2,
                  1.0 / p.inertia_z_kg_m2)
    return np.array([*euler_coefficients(p), b1, b2, b3, p.thrust_coeff_n_s2, p.drag_coeff_n_m_s2,
                     p.mass_kg, 1.0 / p.motor_tau_s, GRAVITY_M_S2])


def mixer_coefficients(p: QuadrotorParams) -> np.ndarray:
    """(b, d, w_min^2, w_max^2), as :func:`mix_speeds` takes them."""
    return np.array([p.thrust_coeff_n_s2, p.drag_coeff_n_m_s2, p.rotor_speed_min_rad_s ** 2,
                     p.rotor_speed_max_rad_s ** 2])


@kernel
def derivatives(x: np.ndarray, w_cmd: np.ndarray, c: np.ndarray) -> np.ndarray:
    """x' of the model: ``x`` laid out as ``QuadrotorPlant.state``, ``w_cmd`` the four rotor speed
    commands (rad/s, already clipped by the mixer), ``c`` from :func:`coefficients`."""
    out = np.empty(16)
    derivatives_into(x, w_cmd, c, out)
    return out


@kernel
def derivatives_into(x: np.ndarray, w_cmd: np.ndarray, c: np.ndarray, out: np.ndarray) -> None:
    """:func:`derivatives` into ``out`` (16 values), which must not be ``x``."""
    a1, a2, a3, a4, a5, a6 = c[0], c[1], c[2], c[3], c[4], c[5]
    a7, a8, a9, a10, a11 = c[6], c[7], c[8], c[9], c[10]
    b1, b2, b3, b, d, m, inv_tau, g = c[11], c[12], c[13], c[14], c[15], c[16], c[17], c[18]
    phi, th, psi = x[3], x[4], x[5]
    vx, vy, vz, dphi, dth, dpsi = x[6], x[7], x[8], x[9], x[10], x[11]
    w1, w2, w3, w4 = x[12], x[13], x[14], x[15]
    s1, s2, s3, s4 = w1 * w1, w2 * w2, w3 * w3, w4 * w4
    u1 = b * (s1 + s2 + s3 + s4)
    u2 = b * (s4 - s2)
    u3 = b * (s3 - s1)
    u4 = d * (-s1 + s2 - s3 + s4)
    wr = w1 - w2 + w3 - w4
    cphi, sphi, cth, sth = math.cos(phi), math.sin(phi), math.cos(th), math.sin(th)
    cpsi, spsi = math.cos(psi), math.sin(psi)
    thrust = u1 / m
    out[0], out[1], out[2], out[3], out[4], out[5] = vx, vy, vz, dphi, dth, dpsi
    out[6] = a9 * vx + (cphi * sth * cpsi + sphi * spsi) * thrust
    out[7] = a10 * vy + (cphi * sth * spsi - sphi * cpsi) * thrust
    out[8] = a11 * vz + cphi * cth * thrust - g
    out[9] = a1 * dth * dpsi + a2 * dphi * dphi + a3 * wr * dth + b1 * u2
    out[10] = a4 * dphi * dpsi + a5 * dth * dth + a6 * wr * dphi + b2 * u3
    out[11] = a7 * dphi * dth + a8 * dpsi * dpsi + b3 * u4
    for i in range(4):
        out[12 + i] = (w_cmd[i] - x[12 + i]) * inv_tau


SENSOR_SIGNALS: Mapping[str, tuple[str, ...]] = {
    "imu": ("phi", "theta", "phi_dot", "theta_dot", "psi_dot"),
    "mag": ("psi",),
    "baro": ("z",),
    "gps": ("x", "y", "z", "vx", "vy", "vz"),
}
"""Which outputs each sensor measures, for sensor faults (the attitude from the IMU, the heading
from the magnetometer, the height from the barometer, position and velocity from the GPS)."""

RK4, EULER = 0, 1
METHODS = {"rk4": RK4, "euler": EULER}


@kernel
def advance_state(x: np.ndarray, w_cmd: np.ndarray, c: np.ndarray, h: float, n: int,
                  method: int) -> np.ndarray:
    """``n`` fixed steps ``h`` of the model with ``w_cmd`` held: classical RK4, or explicit Euler
    (kept for checking RK4's order); a new state (``x`` is left as it is). Written element by
    element into arrays made once per call (the sub-steps allocate nothing): the same operations,
    in the same order, as ``x + h / 6 (k1 + 2 k2 + 2 k3 + k4)`` on whole arrays."""
    size = x.shape[0]
    x = x.copy()
    k1, k2, k3, k4, tmp = np.empty(size), np.empty(size), np.empty(size), np.empty(size), np.empty(size)
    half, sixth = 0.5 * h, h / 6.0
    for _ in range(n):
        derivatives_into(x, w_cmd, c, k1)
        if method == EULER:
            for i in range(size):
                x[i] = x[i] + h * k1[i]
            continue
        for i in range(size):
            tmp[i] = x[i] + half * k1[i]
        derivatives_into(tmp, w_cmd, c, k2)
        for i in range(size):
            tmp[i] = x[i] + half * k2[i]
        derivatives_into(tmp, w_cmd, c, k3)
        for i in range(size):
            tmp[i] = x[i] + h * k3[i]
        derivatives_into(tmp, w_cmd, c, k4)
        for i in range(size):
            x[i] = x[i] + sixth * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    return x


@kernel
def mix_speeds(u: np.ndarray, mc: np.ndarray) -> np.ndarray:
    """Invert the rotor map: (U1, U2, U3, U4) -> rotor speed commands w1..w4 in rad/s.

    Solves ``U1 = b sum(w^2)``, ``U2 = b (w4^2 - w2^2)``, ``U3 = b (w3^2 - w1^2)``,
    ``U4 = d (-w1^2 + w2^2 - w3^2 + w4^2)`` for w^2, then clips w^2 to the speed limits
    (``mc`` from :func:`mixer_coefficients`).
    """
    a, bb, c, dd = u[0] / mc[0], u[1] / mc[0], u[2] / mc[0], u[3] / mc[1]
    even, odd = 0.5 * (a + dd), 0.5 * (a - dd)  # s2 + s4, s1 + s3
    w = np.empty(4)
    w[0], w[1], w[2], w[3] = 0.5 * (odd - c), 0.5 * (even - bb), 0.5 * (odd + c), 0.5 * (even + bb)
    for i in range(4):
        w[i] = math.sqrt(min(max(w[i], mc[2]), mc[3]))
    return w


def make_derivatives(p: QuadrotorParams) -> Derivatives:
    """The model as a pure function ``f(t, x, w_cmd) -> x'`` with the parameters bound."""
    c = coefficients(p)

    def f(t: float, x: Sequence[float], w_cmd: Sequence[float]) -> list[float]:
        out: list[float] = derivatives(np.asarray(x, float), np.asarray(w_cmd, float), c).tolist()
        return out

    return f


def mix(p: QuadrotorParams, u: Sequence[float]) -> list[float]:
    """:func:`mix_speeds` on plain lists."""
    w: list[float] = mix_speeds(np.asarray(u, float), mixer_coefficients(p)).tolist()
    return w


class QuadrotorPlant:
    """The quadrotor as the bridge sees it: full state measured, (U1..U4) in."""

    state: ClassVar[SignalTable] = SignalTable.of(
        ("x", "m"), ("y", "m"), ("z", "m"),
        ("phi", "rad"), ("theta", "rad"), ("psi", "rad"),
        ("vx", "m/s"), ("vy", "m/s"), ("vz", "m/s"),
        ("phi_dot", "rad/s"), ("theta_dot", "rad/s"), ("psi_dot", "rad/s"),
        ("w1", "rad/s"), ("w2", "rad/s"), ("w3", "rad/s"), ("w4", "rad/s"),
    )
    outputs: ClassVar[SignalTable] = SignalTable(state.signals[:12])
    inputs: ClassVar[SignalTable] = SignalTable.of(("U1", "N"), ("U2", "N"), ("U3", "N"), ("U4", "N m"))
    extras: ClassVar[SignalTable] = SignalTable.of(
        ("w1_cmd", "rad/s"), ("w2_cmd", "rad/s"), ("w3_cmd", "rad/s"), ("w4_cmd", "rad/s"))

    motor_count: ClassVar[int] = 4
    sensor_signals: ClassVar[Mapping[str, tuple[str, ...]]] = SENSOR_SIGNALS
    position_enu: ClassVar[tuple[str, str, str]] = ("x", "y", "z")

    @classmethod
    def config_types(cls, raw: Mapping[str, Any]) -> ConfigTypes:
        return {"params": QuadrotorParams, "initial": QuadrotorInitial}

    def __init__(self, parts: Mapping[str, Any], dt_s: float, substeps: int,
                 rng: np.random.Generator) -> None:
        self.params: QuadrotorParams = parts["params"]
        self.initial: QuadrotorInitial = parts["initial"]
        self.dt_s = dt_s
        self.substeps = substeps
        self.h = dt_s / substeps
        self.coefficients = coefficients(self.params)
        self.mixer = mixer_coefficients(self.params)
        self.method = METHODS[self.params.integrator]
        self._w_scale: np.ndarray | None = None
        self._mixed: tuple[Sequence[float], list[float], np.ndarray] = ([], [], np.empty(0))
        """The last input list mixed, a copy of its values then, and its rotor commands (rad/s,
        before any motor fault): a tick's record row and its step mix the same input once."""
        self._last: tuple[Sequence[float], list[float], np.ndarray] = ([], [], np.empty(0))
        """The last state :meth:`advance` returned (the list, a copy of it, the array it came
        from): the next tick steps from that list without converting it again, unless it was
        changed in place since."""
        # Load the compiled kernels now, not in the first tick (hil_bridge.core.compiled: warm-up).
        self.advance(self.initial_state(), self.safe_input(), 0)

    def initial_state(self) -> list[float]:
        i = self.initial
        w0 = self.params.hover_speed_rad_s() if i.rotors_at_hover else 0.0
        return [*i.position_m, *i.attitude_rad, *i.velocity_m_s, *i.angular_rate_rad_s, w0, w0, w0, w0]

    def _mix(self, u: Sequence[float]) -> np.ndarray:
        """The rotor commands (rad/s) of input ``u``, the motor faults applied; one mixer call for
        the same unchanged list twice in a row."""
        last, values, w = self._mixed
        if u is not last or u != values:
            w = mix_speeds(np.asarray(u, float), self.mixer)
            self._mixed = u, list(u), w
        return w if self._w_scale is None else w * self._w_scale

    def advance(self, x: Sequence[float], u: Sequence[float], tick: int, first: int = 0,
                count: int | None = None) -> list[float]:
        n = self.substeps - first if count is None else count
        last, values, arr = self._last
        if x is not last or x != values:
            arr = np.asarray(x, float)
        nxt_arr = advance_state(arr, self._mix(u), self.coefficients, self.h, n, self.method)
        nxt: list[float] = nxt_arr.tolist()
        self._last = nxt, list(nxt), nxt_arr
        return nxt

    def measure(self, x: Sequence[float], tick: int) -> list[float]:
        return list(x[:12])

    def extras_row(self, x: Sequence[float], u: Sequence[float], tick: int) -> list[float]:
        out: list[float] = self._mix(u).tolist()
        return out

    def set_motor_efficiency(self, efficiency: Sequence[float]) -> None:
        """Rotor i gives ``efficiency[i]`` of its thrust: it reaches sqrt(efficiency) of the
        commanded speed (thrust b w^2), as a motor short of power would (the mixer does not know)."""
        healthy = all(e == 1.0 for e in efficiency)
        self._w_scale = None if healthy else np.sqrt(np.asarray(efficiency, float))

    def safe_input(self) -> list[float]:
        """Motors off: zero thrust and torques, so the mixer commands every rotor to w_min."""
        return [0.0, 0.0, 0.0, 0.0]


if TYPE_CHECKING:  # mypy holds the classes to the plugin contract (hil_bridge.core.protocols)
    from hil_bridge.core.protocols import MotorFaults, PlantModel, SensorFaults

    _plant: type[PlantModel] = QuadrotorPlant
    _motors: type[MotorFaults] = QuadrotorPlant
    _sensors: type[SensorFaults] = QuadrotorPlant
