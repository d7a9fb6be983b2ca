"""Reference trajectories for the quadrotor: pure functions of time.

Each returns, in the order of ``POSE_REFERENCE``, the desired x, y, z, psi, their first and their
second derivatives, so that the laws can feed the reference's acceleration forward. The
arithmetic is :func:`pose_reference` (compiled, shared with the tuner's swarm kernel); each class
gives its ``code`` and its parameters as ``q``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import ClassVar

import numpy as np

from hil_bridge.core.compiled import kernel
from hil_bridge.core.signals import SignalTable

_AXES = (("x", "m"), ("y", "m"), ("z", "m"), ("psi", "rad"))
POSE_REFERENCE = SignalTable.of(
    *((f"{n}_ref", u) for n, u in _AXES),
    *((f"{n}_ref_dot", f"{u}/s") for n, u in _AXES),
    *((f"{n}_ref_ddot", f"{u}/s^2") for n, u in _AXES),
)
# Indices, read from the table (a kernel sees them as constants).
R_X, R_Y, R_Z, R_PSI = (POSE_REFERENCE.index(f"{n}_ref") for n, _ in _AXES)
R_VX, R_VY, R_VZ, R_DPSI = (POSE_REFERENCE.index(f"{n}_ref_dot") for n, _ in _AXES)
R_AX, R_AY, R_AZ, R_DDPSI = (POSE_REFERENCE.index(f"{n}_ref_ddot") for n, _ in _AXES)

N_POSE = len(POSE_REFERENCE)
POSE = (R_X, R_Y, R_Z, R_PSI)
"""The pose's columns, in the order a step's ``start`` and ``target`` give them."""

HELIX, STEP, VTOL = 0, 1, 2
"""The trajectory kinds, as :func:`pose_reference` takes them (each class's ``code``)."""


@kernel
def _min_jerk(s: float) -> tuple[float, float, float]:
    """Position, velocity and acceleration of the quintic 10s^3 - 15s^4 + 6s^5 on s in [0, 1]."""
    s = min(max(s, 0.0), 1.0)
    return (s**3 * (10 - 15 * s + 6 * s * s), 30 * s * s * (1 - s) ** 2, 60 * s * (1 - s) * (1 - 2 * s))


@kernel
def pose_reference(kind: int, q: np.ndarray, t: float) -> np.ndarray:
    """:data:`POSE_REFERENCE` at ``t``, for the trajectory ``kind`` with parameters ``q`` (each
    class's ``q`` below)."""
    out = np.zeros(N_POSE)
    if kind == HELIX:  # q: radius, angular rate, climb rate, z0, yaw
        r, w = q[0], q[1]
        c, s = math.cos(w * t), math.sin(w * t)
        out[R_X], out[R_Y], out[R_Z], out[R_PSI] = r * c, r * s, q[3] + q[2] * t, q[4]
        out[R_VX], out[R_VY], out[R_VZ] = -r * w * s, r * w * c, q[2]
        out[R_AX], out[R_AY] = -r * w * w * c, -r * w * w * s
    elif kind == STEP:  # q: start (4), target (4), at
        base = 4 if t >= q[8] else 0
        for i in range(len(POSE)):
            out[POSE[i]] = q[base + i]
    else:  # VTOL, q: height, takeoff at, climb time, hold time
        h, d = q[0], q[2]
        land_at = q[1] + d + q[3]
        if t < land_at:
            p, v, a = _min_jerk((t - q[1]) / d)
            out[R_Z], out[R_VZ], out[R_AZ] = h * p, h * v / d, h * a / (d * d)
        else:
            p, v, a = _min_jerk((t - land_at) / d)
            out[R_Z], out[R_VZ], out[R_AZ] = h * (1 - p), -h * v / d, -h * a / (d * d)
    return out



class PoseTrajectory:
    """What the trajectories share: the reference from their ``code`` and parameters ``q``."""

    code: ClassVar[int]

    @property
    def q(self) -> np.ndarray:
        """The parameters :func:`pose_reference` takes for this ``code``."""
        raise NotImplementedError

    def reference(self, t: float) -> list[float]:
        """:data:`POSE_REFERENCE` at time ``t`` (s)."""
        ref: list[float] = self.reference_array(t).tolist()
        return ref

    def reference_array(self, t: float) -> np.ndarray:
        """:meth:`reference` as the array the compiled laws take."""
        out: np.ndarray = pose_reference(self.code, self.q, t)
        return out


@dataclass(frozen=True)
class Helix(PoseTrajectory):
    """``x = r cos(w t), y = r sin(w t), z = z0 + v t``; starts at (r, 0, z0)."""

    kind: str = field(default="helix", metadata={"choices": ("helix",)})
    radius_m: float = field(default=1.0, metadata={"min_exclusive": 0.0})
    angular_rate_rad_s: float = 0.5
    climb_rate_m_s: float = 0.1
    z0_m: float = 0.0
    yaw_rad: float = 0.0

    code: ClassVar[int] = HELIX

    @cached_property
    def q(self) -> np.ndarray:
        return np.array([self.radius_m, self.angular_rate_rad_s, self.climb_rate_m_s, self.z0_m,
                         self.yaw_rad])


@dataclass(frozen=True)
class Step(PoseTrajectory):
    """Hold ``start`` and jump to ``target`` (x, y, z, psi) at ``at_s``."""

    kind: str = field(default="step", metadata={"choices": ("step",)})
    start: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    target: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 0.0)
    at_s: float = field(default=1.0, metadata={"min": 0.0})

    code: ClassVar[int] = STEP

    @cached_property
    def q(self) -> np.ndarray:
        return np.array([*self.start, *self.target, self.at_s])


@dataclass(frozen=True)
class VerticalTakeoffLanding(PoseTrajectory):
    """Rise from the ground to ``height_m`` (minimum-jerk, ``climb_s``), hold, descend alike."""

    kind: str = field(default="vtol", metadata={"choices": ("vtol",)})
    height_m: float = field(default=1.0, metadata={"min_exclusive": 0.0})
    takeoff_at_s: float = field(default=0.5, metadata={"min": 0.0})
    climb_s: float = field(default=3.0, metadata={"min_exclusive": 0.0})
    hold_s: float = field(default=4.0, metadata={"min": 0.0})

    code: ClassVar[int] = VTOL

    @cached_property
    def q(self) -> np.ndarray:
        return np.array([self.height_m, self.takeoff_at_s, self.climb_s, self.hold_s])


POSE_TRAJECTORIES: dict[str, type] = {"helix": Helix, "step": Step, "vtol": VerticalTakeoffLanding}
