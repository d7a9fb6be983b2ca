"""Reference trajectories for the quadrotor: pure functions of time.

Each returns, in the order of ``POSE_REFERENCE``, the desired x, y, z, psi, their first and their
second derivatives, so that the laws can feed the reference's acceleration forward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from hil_bridge.signals import SignalTable

_AXES = (("x", "m"), ("y", "m"), ("z", "m"), ("psi", "rad"))
POSE_REFERENCE = SignalTable.of(
    *((f"{n}_ref", u) for n, u in _AXES),
    *((f"{n}_ref_dot", f"{u}/s") for n, u in _AXES),
    *((f"{n}_ref_ddot", f"{u}/s^2") for n, u in _AXES),
)


@dataclass(frozen=True)
class Helix:
    """``x = r cos(w t), y = r sin(w t), z = z0 + v t``; starts at (r, 0, z0)."""

    kind: str = field(default="helix", metadata={"choices": ("helix",)})
    radius_m: float = field(default=1.0, metadata={"min_exclusive": 0.0})
    angular_rate_rad_s: float = 0.5
    climb_rate_m_s: float = 0.1
    z0_m: float = 0.0
    yaw_rad: float = 0.0

    def reference(self, t: float) -> list[float]:
        r, w = self.radius_m, self.angular_rate_rad_s
        c, s = math.cos(w * t), math.sin(w * t)
        return [r * c, r * s, self.z0_m + self.climb_rate_m_s * t, self.yaw_rad,
                -r * w * s, r * w * c, self.climb_rate_m_s, 0.0,
                -r * w * w * c, -r * w * w * s, 0.0, 0.0]


@dataclass(frozen=True)
class Step:
    """Hold ``start`` and jump to ``target`` (x, y, z, psi) at ``at_s``."""

    kind: str = field(default="step", metadata={"choices": ("step",)})
    start: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    target: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 0.0)
    at_s: float = field(default=1.0, metadata={"min": 0.0})

    def reference(self, t: float) -> list[float]:
        pose = self.target if t >= self.at_s else self.start
        return [*pose, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]


def _min_jerk(s: float) -> tuple[float, float, float]:
    """Position, velocity and acceleration of the quintic 10s^3 - 15s^4 + 6s^5 on s in [0, 1]."""
    s = min(max(s, 0.0), 1.0)
    return (s**3 * (10 - 15 * s + 6 * s * s), 30 * s * s * (1 - s) ** 2, 60 * s * (1 - s) * (1 - 2 * s))


@dataclass(frozen=True)
class VerticalTakeoffLanding:
    """Rise from the ground to ``height_m`` (minimum-jerk, ``climb_s``), hold, descend alike."""

    kind: str = field(default="vtol", metadata={"choices": ("vtol",)})
    height_m: float = field(default=1.0, metadata={"min_exclusive": 0.0})
    takeoff_at_s: float = field(default=0.5, metadata={"min": 0.0})
    climb_s: float = field(default=3.0, metadata={"min_exclusive": 0.0})
    hold_s: float = field(default=4.0, metadata={"min": 0.0})

    def reference(self, t: float) -> list[float]:
        h, d = self.height_m, self.climb_s
        land_at = self.takeoff_at_s + d + self.hold_s
        if t < land_at:
            p, v, a = _min_jerk((t - self.takeoff_at_s) / d)
            z, vz, az = h * p, h * v / d, h * a / (d * d)
        else:
            p, v, a = _min_jerk((t - land_at) / d)
            z, vz, az = h * (1 - p), -h * v / d, -h * a / (d * d)
        return [0.0, 0.0, z, 0.0, 0.0, 0.0, vz, 0.0, 0.0, 0.0, az, 0.0]


POSE_TRAJECTORIES: dict[str, type] = {"helix": Helix, "step": Step, "vtol": VerticalTakeoffLanding}
