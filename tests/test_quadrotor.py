"""The quadrotor model against closed-form results."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hil_bridge.core.constants import GRAVITY_M_S2
from plant_node.integrators import euler_step, rk4_step
from plant_node.quadrotor import QuadrotorInitial, QuadrotorParams, QuadrotorPlant, make_derivatives, mix

P = QuadrotorParams()
AT_HOVER = QuadrotorInitial()


def plant(params: QuadrotorParams = P, initial: QuadrotorInitial = AT_HOVER,
          rate_hz: int = 1000, substeps: int = 1) -> QuadrotorPlant:
    return QuadrotorPlant({"params": params, "initial": initial}, 1.0 / rate_hz, substeps,
                          np.random.default_rng(0))


def fly(p: QuadrotorPlant, u: list[float], ticks: int) -> list[float]:
    x = p.initial_state()
    for k in range(ticks):
        x = p.advance(x, u, k)
    return x


def test_hover_speed_is_about_200_rad_s() -> None:
    w = P.hover_speed_rad_s()
    assert w == pytest.approx(math.sqrt(0.486 * 9.81 / (4 * 2.9842e-5)), rel=1e-12)
    assert 195 < w < 205  # the reference: "about 200 rad/s"


def test_hover_holds_altitude() -> None:
    """At w = sqrt(m g / 4 b) thrust equals weight: after 5 s the vehicle has not moved.

    Only rounding remains: the thrust m g is recomputed from w^2 each step, a few ulps off.
    """
    x = fly(plant(), [P.mass_kg * GRAVITY_M_S2, 0.0, 0.0, 0.0], 5000)
    assert abs(x[2]) < 1e-9 and abs(x[8]) < 1e-9
    assert max(abs(v) for v in x[3:6] + x[9:12]) < 1e-12


def test_free_fall_matches_g() -> None:
    """Rotors at rest, no drag: z = -g t^2 / 2 (RK4 is exact for this quadratic)."""
    params = dataclasses.replace(P, trans_drag_z_n_s_m=0.0)
    p = plant(params, QuadrotorInitial(rotors_at_hover=False))
    x = fly(p, p.safe_input(), 1000)
    assert x[2] == pytest.approx(-0.5 * GRAVITY_M_S2 * 1.0**2, rel=1e-12)
    assert x[8] == pytest.approx(-GRAVITY_M_S2, rel=1e-12)


def test_free_fall_with_drag_matches_the_linear_ode() -> None:
    """z'' = -k z' - g  ->  v(t) = -(g/k)(1 - exp(-k t)), with k = Kftz / m."""
    p = plant(initial=QuadrotorInitial(rotors_at_hover=False))
    x = fly(p, p.safe_input(), 2000)
    k = P.trans_drag_z_n_s_m / P.mass_kg
    assert x[8] == pytest.approx(-(GRAVITY_M_S2 / k) * (1 - math.exp(-k * 2.0)), rel=1e-10)


def test_known_torques_give_the_predicted_angular_accelerations() -> None:
    f = make_derivatives(P)
    w = [200.0, 190.0, 205.0, 210.0]
    x = [0.0] * 12 + w
    d = f(0.0, x, w)
    s = [v * v for v in w]
    # At zero body rates the coupling terms vanish: phi'' = b1 U2, th'' = b2 U3, psi'' = b3 U4.
    assert d[9] == pytest.approx(P.arm_length_m / P.inertia_x_kg_m2 * P.thrust_coeff_n_s2 * (s[3] - s[1]),
                                 rel=1e-12)
    assert d[10] == pytest.approx(P.arm_length_m / P.inertia_y_kg_m2 * P.thrust_coeff_n_s2 * (s[2] - s[0]),
                                  rel=1e-12)
    assert d[11] == pytest.approx(P.drag_coeff_n_m_s2 * (-s[0] + s[1] - s[2] + s[3]) / P.inertia_z_kg_m2,
                                  rel=1e-12)


def test_gyroscopic_term_uses_rotor_imbalance() -> None:
    """phi'' gains a3 Wr th' with a3 = -Jr/Ix and Wr = w1 - w2 + w3 - w4."""
    f = make_derivatives(dataclasses.replace(P, rot_friction_x_n_m_s2=0.0))
    w = [210.0, 200.0, 210.0, 200.0]  # Wr = 20 rad/s, U2 = 0
    x = [0.0] * 10 + [0.5, 0.0] + w    # theta' = 0.5 rad/s
    expected = -P.rotor_inertia_kg_m2 / P.inertia_x_kg_m2 * 20.0 * 0.5
    assert f(0.0, x, w)[9] == pytest.approx(expected, rel=1e-12)


def test_mixer_inverts_the_rotor_map() -> None:
    rng = np.random.default_rng(3)
    for _ in range(100):
        w = rng.uniform(150.0, 300.0, 4)
        s = w * w
        u = [P.thrust_coeff_n_s2 * s.sum(), P.thrust_coeff_n_s2 * (s[3] - s[1]),
             P.thrust_coeff_n_s2 * (s[2] - s[0]), P.drag_coeff_n_m_s2 * (-s[0] + s[1] - s[2] + s[3])]
        assert mix(P, u) == pytest.approx(list(w), rel=1e-9)


def test_mixer_clips_to_the_speed_limits() -> None:
    assert mix(P, [0.0, 0.0, 0.0, 0.0]) == [0.0] * 4
    assert mix(P, [1e6, 0.0, 0.0, 0.0]) == [P.rotor_speed_max_rad_s] * 4
    w = mix(P, [1.0, 0.5, 0.0, 0.0])  # more roll than the thrust allows: w2^2 would be negative
    assert w[1] == 0.0 and min(w) >= 0.0


def test_rotors_follow_their_command_with_the_motor_time_constant() -> None:
    p = plant(initial=QuadrotorInitial(rotors_at_hover=False))
    target = mix(P, [P.mass_kg * GRAVITY_M_S2, 0.0, 0.0, 0.0])[0]
    x = fly(p, [P.mass_kg * GRAVITY_M_S2, 0.0, 0.0, 0.0], round(P.motor_tau_s * 1000))
    assert x[12] == pytest.approx(target * (1 - math.exp(-1.0)), rel=1e-6)  # 63 % after one tau


def test_rk4_is_fourth_order() -> None:
    """Halving the step divides RK4's error by about 16 (and Euler's by about 2)."""
    def f(t: float, x: list[float] | tuple[float, ...], u: object) -> list[float]:
        return [x[1], -x[0]]  # harmonic oscillator, x(t) = cos t

    def err(step: object, n: int) -> float:
        x: list[float] = [1.0, 0.0]
        for k in range(n):
            x = step(f, k / n, x, (), 1.0 / n)  # type: ignore[operator]
        return abs(x[0] - math.cos(1.0))

    assert err(rk4_step, 20) / err(rk4_step, 40) == pytest.approx(16.0, rel=0.05)
    assert err(euler_step, 200) / err(euler_step, 400) == pytest.approx(2.0, rel=0.05)


def test_the_compiled_stepping_is_fourth_order_rk4_and_first_order_euler() -> None:
    """The quadrotor steps with its own compiled RK4 (plant_node.quadrotor.advance_state), not
    the Python integrators above. On the rotor lag w' = (w_cmd - w) / tau, exact
    w_cmd + (w0 - w_cmd) exp(-t / tau): halving h divides RK4's error by about 16, Euler's by 2."""
    from plant_node.quadrotor import EULER, RK4, advance_state, coefficients
    c, w_cmd = coefficients(P), np.full(4, 300.0)
    x0 = np.zeros(16)
    x0[12:] = 100.0
    exact = 300.0 + (100.0 - 300.0) * math.exp(-0.1 / P.motor_tau_s)

    def err(method: int, n: int) -> float:
        return abs(float(advance_state(x0, w_cmd, c, 0.1 / n, n, method)[12]) - exact)

    assert err(RK4, 40) / err(RK4, 80) == pytest.approx(16.0, rel=0.1)
    assert err(EULER, 200) / err(EULER, 400) == pytest.approx(2.0, rel=0.05)


def test_substeps_integrate_the_same_trajectory_more_finely() -> None:
    """10 sub-steps per tick at 100 Hz land where 1 sub-step at 1 kHz does (same h)."""
    u = [P.mass_kg * GRAVITY_M_S2 * 1.1, 0.001, -0.002, 0.0005]
    a = fly(plant(rate_hz=100, substeps=10), u, 100)
    b = fly(plant(rate_hz=1000, substeps=1), u, 1000)
    assert a == pytest.approx(b, rel=1e-12, abs=1e-12)


def test_a_tick_mixes_its_input_once_and_a_list_changed_in_place_is_mixed_again(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The record row (extras_row) and the step of a tick take the same input list: one mixer
    call for both. A list changed in place since is mixed again, and a state list changed in
    place is stepped from its new values: the same as a fresh plant's."""
    import plant_node.quadrotor as quad
    calls = 0
    real = quad.mix_speeds

    def counting(u: np.ndarray, mc: np.ndarray) -> np.ndarray:
        nonlocal calls
        calls += 1
        return real(u, mc)

    p, fresh = plant(), plant()
    monkeypatch.setattr(quad, "mix_speeds", counting)
    x = p.initial_state()
    for k in range(10):
        u = [4.8 + 0.01 * k, 0.001, -0.002, 0.0005]
        p.extras_row(x, u, k)
        x = p.advance(x, u, k)
    assert calls == 10
    u[0] = 3.0  # changed in place: mixed again
    x[2] = 5.0  # the state list the last step returned, changed in place
    got = p.extras_row(x, u, 10), p.advance(x, u, 10)
    assert calls == 11  # once more, for both
    monkeypatch.setattr(quad, "mix_speeds", real)
    assert got == (fresh.extras_row(list(x), list(u), 10), fresh.advance(list(x), list(u), 10))
