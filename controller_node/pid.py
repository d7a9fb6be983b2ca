"""A PID term as a pure step, with the integral clamped (anti-windup)."""

from __future__ import annotations

from dataclasses import dataclass, field

from controller_node.quadrotor_kernels import pid_term


@dataclass(frozen=True)
class PidGains:
    kp: float = field(default=0.0, metadata={"min": 0.0})
    ki: float = field(default=0.0, metadata={"min": 0.0})
    kd: float = field(default=0.0, metadata={"min": 0.0})
    integral_limit: float = field(default=1.0, metadata={"min": 0.0})
    """Bound on |ki * integral of e|, in the units of the loop's output (anti-windup)."""


def pid_step(g: PidGains, integral: float, e: float, e_dot: float, dt: float) -> tuple[float, float]:
    """(integral of e, e, e', dt) -> (new integral, output kp e + ki int e + kd e').

    The integral is clamped so that its contribution never exceeds ``integral_limit``.
    """
    integral, out = pid_term(g.kp, g.ki, g.kd, g.integral_limit, integral, e, e_dot, dt)
    return integral, out
