"""Fixed-step integrators, kept apart from the models they integrate.

Each one advances ``x`` by one step ``h`` of ``f(t, x, u)`` with ``u`` held constant (zero-order
hold over the step), in a bounded time. States are plain lists of floats: for the small systems of
this bench, Python float arithmetic is several times cheaper than numpy's per-call overhead.
The multirotor (Iris) plant steps with these; the quadrotor has its own compiled RK4
(``plant_node.quadrotor.advance_state``), which its swarm kernel calls too.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

Derivatives = Callable[[float, Sequence[float], Sequence[float]], list[float]]


def rk4_step(f: Derivatives, t: float, x: Sequence[float], u: Sequence[float], h: float) -> list[float]:
    """One classical fourth-order Runge-Kutta step of ``x' = f(t, x, u)``."""
    half = 0.5 * h
    k1 = f(t, x, u)
    k2 = f(t + half, [xi + half * ki for xi, ki in zip(x, k1)], u)
    k3 = f(t + half, [xi + half * ki for xi, ki in zip(x, k2)], u)
    k4 = f(t + h, [xi + h * ki for xi, ki in zip(x, k3)], u)
    sixth = h / 6.0
    return [
        xi + sixth * (a + 2.0 * b + 2.0 * c + d)
        for xi, a, b, c, d in zip(x, k1, k2, k3, k4)
    ]


def euler_step(f: Derivatives, t: float, x: Sequence[float], u: Sequence[float], h: float) -> list[float]:
    """One explicit Euler step (for checking the order of RK4; not used by default)."""
    return [xi + h * ki for xi, ki in zip(x, f(t, x, u))]


Integrator = Callable[[Derivatives, float, Sequence[float], Sequence[float], float], list[float]]

INTEGRATORS: dict[str, Integrator] = {
    "rk4": rk4_step,
    "euler": euler_step,
}
