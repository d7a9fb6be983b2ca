"""The six-loop PID cascade for the quadrotor.

Outer loops (x, y, z) turn position errors into desired accelerations (vx, vy, vz), with the
reference's acceleration fed forward. The inverse kinematics of the reference (section 1) give the
thrust and the attitude references::

    U1 = m sqrt(vx^2 + vy^2 + (vz + g)^2),  ux = m vx / U1,  uy = m vy / U1
    phi_d = asin(ux sin psi_d - uy cos psi_d),  th_d = asin((ux cos psi_d + uy sin psi_d) / cos phi_d)

(checked: substituting the model's ux, uy gives back sin(phi) and cos(phi) sin(th)). Inner loops
(phi, theta, psi) are PIDs on the angle error with the derivative taken on the measured rate,
scaled by the input gains b1 = l/Ix, b2 = l/Iy, b3 = 1/Iz; they do not cancel the model's coupling
terms (that is what the model-based SMC and SC laws do).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from controller_node.pid import PidGains
from controller_node.quadrotor_kernels import LOOPS, PID, QUAD_COMMAND, QUAD_MEASUREMENT, cascade_step
from controller_node.trajectories import POSE_REFERENCE, POSE_TRAJECTORIES
from hil_bridge.core.coordinates import euler_rates
from hil_bridge.core.protocols import ConfigTypes, Tunable, VehicleTruth
from hil_bridge.core.signals import SignalTable


@dataclass(frozen=True)
class QuadrotorNominal:
    """The controller's own model of the vehicle (defaults: the reference's nominal values)."""

    mass_kg: float = field(default=0.486, metadata={"min_exclusive": 0.0})
    arm_length_m: float = field(default=0.25, metadata={"min_exclusive": 0.0})
    inertia_x_kg_m2: float = field(default=3.8278e-3, metadata={"min_exclusive": 0.0})
    inertia_y_kg_m2: float = field(default=3.8278e-3, metadata={"min_exclusive": 0.0})
    inertia_z_kg_m2: float = field(default=7.6566e-3, metadata={"min_exclusive": 0.0})
    max_tilt_rad: float = field(default=0.5, metadata={"min_exclusive": 0.0, "max": 1.5})
    max_thrust_n: float = field(default=19.0, metadata={"min_exclusive": 0.0})


@dataclass(frozen=True)
class PidCascadeParams:
    """Gains of the six loops. Chosen by pole placement on the double integrators, see README."""

    x: PidGains = PidGains(kp=2.25, ki=0.1, kd=2.7, integral_limit=0.5)
    y: PidGains = PidGains(kp=2.25, ki=0.1, kd=2.7, integral_limit=0.5)
    z: PidGains = PidGains(kp=4.0, ki=0.5, kd=4.0, integral_limit=2.0)  # covers a 20 % weight error
    phi: PidGains = PidGains(kp=225.0, ki=0.0, kd=24.0)
    theta: PidGains = PidGains(kp=225.0, ki=0.0, kd=24.0)
    psi: PidGains = PidGains(kp=36.0, ki=0.0, kd=12.0)


class QuadrotorCascade:
    """What the PID, SC and SMC cascades share: their signals, the trajectory, and one compiled
    step (:func:`controller_node.quadrotor_kernels.cascade_step`). A subclass sets ``gains``,
    ``model``, ``nominal``, ``trajectory`` and ``dt``, then calls ``_warm_up``."""

    inputs: ClassVar[SignalTable] = QUAD_MEASUREMENT
    outputs: ClassVar[SignalTable] = QUAD_COMMAND
    references: ClassVar[SignalTable] = POSE_REFERENCE
    law_kind: ClassVar[int]
    vehicle: QuadrotorNominal
    gains: np.ndarray
    model: np.ndarray
    nominal: np.ndarray
    trajectory: Any
    dt: float

    def _warm_up(self) -> None:
        """Load the compiled kernels now, not in the first tick (see hil_bridge.core.compiled)."""
        self._scratch = np.zeros(len(LOOPS))  # the integrals of the laws that keep none
        self._ref: tuple[Sequence[float], list[float], np.ndarray] = ([], [], np.empty(0))
        """The last reference given (the list, a copy of it, the array it came from): the step
        of the same tick takes the array, unless the list was changed in place since."""
        self._integrals: tuple[tuple[float, ...], np.ndarray] = ((), self._scratch)
        """The last state :meth:`step` returned and the array that holds the same values: the
        next step updates that array in place instead of making one from the tuple."""
        self.step(self.initial_state(), [0.0] * len(QUAD_MEASUREMENT), self.reference(0.0), 0.0)

    def initial_state(self) -> tuple[float, ...]:
        return ()

    def reference(self, t: float) -> list[float]:
        arr = self.trajectory.reference_array(t)
        ref: list[float] = arr.tolist()
        self._ref = ref, list(ref), arr
        return ref

    def operating_reference(self) -> list[float]:
        """Hover where the trajectory starts: its pose at t = 0 (m, rad) held, every derivative
        zero (the linear margins' operating point, :mod:`hil_bridge.analysis.linear`)."""
        start = self.reference(0.0)
        return [*start[:4], *([0.0] * (len(start) - 4))]

    def step(self, state: tuple[float, ...], y: Sequence[float], ref: Sequence[float],
             t: float) -> tuple[tuple[float, ...], list[float]]:
        last, integrals = self._integrals
        if state is not last:  # (a tuple: unchanged if it is the one returned last)
            integrals = np.array(state) if state else self._scratch
        given, values, r = self._ref
        if ref is not given or ref != values:
            r = np.asarray(ref, float)
        u = cascade_step(self.law_kind, self.gains, self.model, self.nominal, integrals,
                         np.asarray(y, float), r, self.dt)
        if not state:
            return state, u.tolist()
        nxt = tuple(integrals.tolist())
        self._integrals = nxt, integrals
        return nxt, u.tolist()

    # -- the autopilot's part over MAVLink (hil_bridge.core.protocols.Px4Law) ----------------------

    @staticmethod
    def from_truth(truth: VehicleTruth) -> list[float]:
        """The 12 measured signals from ground truth: the Euler rates from the body rates."""
        phi, theta, _ = truth.attitude_rad
        return [*truth.position_enu_m, *truth.attitude_rad, *truth.velocity_enu_m_s,
                *euler_rates(phi, theta, *truth.body_rates_flu_rad_s)]

    def wrench(self, u: Sequence[float]) -> list[float]:
        """(U1, U2, U3, U4) as a body wrench: U2 and U3 are forces at the arm's end (l U2, l U3 are
        the roll and pitch torques), U1 the thrust, U4 the yaw torque."""
        arm = self.vehicle.arm_length_m
        return [u[0], u[1] * arm, u[2] * arm, u[3]]


class QuadrotorPidCascade(QuadrotorCascade):
    @classmethod
    def config_types(cls, raw: Mapping[str, Any]) -> ConfigTypes:
        return {"params": PidCascadeParams, "vehicle": QuadrotorNominal, "trajectory": POSE_TRAJECTORIES}

    law_kind: ClassVar[int] = PID

    def __init__(self, parts: Mapping[str, Any], dt_s: float, rng: np.random.Generator) -> None:
        g: PidCascadeParams = parts["params"]
        self.vehicle: QuadrotorNominal = parts["vehicle"]
        self.trajectory = parts["trajectory"]
        self.dt = dt_s
        loops: list[PidGains] = [getattr(g, n) for n in LOOPS]
        self.gains = np.array([[p.kp, p.ki, p.kd, p.integral_limit] for p in loops])
        self.model = np.zeros(12)  # PID cancels no model terms
        self.nominal = nominal_array(self.vehicle)
        self._warm_up()

    def initial_state(self) -> tuple[float, ...]:
        return (0.0,) * len(LOOPS)  # one integral per loop

    # -- online changes (hil_bridge.core.protocols.Tunes) ------------------------------------------

    def tunables(self) -> list[Tunable]:
        """The four gains of each loop (live, within :data:`LIVE_LIMITS`), and the nominal mass,
        listed but fixed while running (the compiled step's vehicle figures are set at start)."""
        out = [Tunable(f"params.{loop}.{gain}", float(self.gains[i, j]), 0.0, LIVE_LIMITS[gain],
                       GAIN_UNITS[gain][i >= 3])
               for i, loop in enumerate(LOOPS) for j, gain in enumerate(GAINS)]
        return [*out, Tunable("vehicle.mass_kg", self.vehicle.mass_kg, 0.0, 10.0, "kg", live=False)]

    def set_tunable(self, name: str, value: float) -> None:
        """A gain ``params.LOOP.GAIN`` from the next step on (the loop's integral is kept)."""
        _, loop, gain = name.split(".")
        self.gains[LOOPS.index(loop), GAINS.index(gain)] = float(value)


GAINS = ("kp", "ki", "kd", "integral_limit")
"""A loop's gains, in the order of a row of ``QuadrotorCascade.gains``."""
LIVE_LIMITS = {"kp": 1000.0, "ki": 100.0, "kd": 100.0, "integral_limit": 20.0}
"""Upper limits of an online change (the lower ones are 0): a slip of the finger is refused,
any gain the reference's tuning uses (kp 225 on the inner loops) is within them."""
GAIN_UNITS = {"kp": ("1/s^2", "1/s^2"), "ki": ("1/s^3", "1/s^3"), "kd": ("1/s", "1/s"),
              "integral_limit": ("m/s^2", "rad/s^2")}
"""Units of each gain (outer loops, inner loops): desired accelerations from errors in m or rad."""


def nominal_array(v: QuadrotorNominal) -> np.ndarray:
    """The vehicle figures as :func:`controller_node.quadrotor_kernels.cascade_step` takes them."""
    return np.array([v.mass_kg, v.arm_length_m, v.inertia_x_kg_m2, v.inertia_y_kg_m2, v.inertia_z_kg_m2,
                     v.max_tilt_rad, v.max_thrust_n])


if TYPE_CHECKING:  # mypy holds the classes to the plugin contract (hil_bridge.core.protocols)
    from hil_bridge.core.protocols import ControlLaw, Px4Law, Tunes

    _law: type[ControlLaw[tuple[float, ...]]] = QuadrotorPidCascade
    _tunes: type[Tunes] = QuadrotorPidCascade
    _px4: type[Px4Law] = QuadrotorCascade
