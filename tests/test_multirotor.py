"""The general-layout multirotor against the thesis's quadrotor, the Iris, and PX4's motor order."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hil_bridge.core.constants import GRAVITY_M_S2
from plant_node.multirotor import (
    MultirotorInitial,
    MultirotorParams,
    MultirotorPlant,
    Px4Spec,
    px4_motor_order,
)
from plant_node.quadrotor import QuadrotorInitial, QuadrotorParams, QuadrotorPlant, mix

Q = QuadrotorParams()
L = Q.arm_length_m
PLUS = MultirotorParams(   # the thesis's quadrotor in the general form: "+" layout, k = d / b
    mass_kg=Q.mass_kg, inertia_x_kg_m2=Q.inertia_x_kg_m2, inertia_y_kg_m2=Q.inertia_y_kg_m2,
    inertia_z_kg_m2=Q.inertia_z_kg_m2, rotor_inertia_kg_m2=Q.rotor_inertia_kg_m2,
    thrust_coeff_n_s2=Q.thrust_coeff_n_s2, moment_coeff_m=Q.drag_coeff_n_m_s2 / Q.thrust_coeff_n_s2,
    rot_friction_x_n_m_s2=Q.rot_friction_x_n_m_s2, rot_friction_y_n_m_s2=Q.rot_friction_y_n_m_s2,
    rot_friction_z_n_m_s2=Q.rot_friction_z_n_m_s2, trans_drag_x_n_s_m=Q.trans_drag_x_n_s_m,
    trans_drag_y_n_s_m=Q.trans_drag_y_n_s_m, trans_drag_z_n_s_m=Q.trans_drag_z_n_s_m,
    motor_tau_up_s=Q.motor_tau_s, motor_tau_down_s=Q.motor_tau_s,
    rotor_speed_max_rad_s=Q.rotor_speed_max_rad_s,
    rotor_x_m=(L, 0.0, -L, 0.0), rotor_y_m=(0.0, -L, 0.0, L), rotor_yaw_sign=(-1.0, 1.0, -1.0, 1.0),
    ground_contact=False)


def plant(cls: type, params: object, initial: object, rate_hz: int = 1000) -> object:
    return cls({"params": params, "initial": initial, "px4": Px4Spec()}, 1.0 / rate_hz, 1,
               np.random.default_rng(0))


def test_in_the_plus_layout_it_flies_exactly_like_the_thesis_quadrotor() -> None:
    """2 s of varying thrust and torques: the general torques (sum of y_i F_i, ...) and the
    "+" layout's U2, U3, U4 are the same sums in another order, so the two stay within 1e-9."""
    quad = plant(QuadrotorPlant, Q, QuadrotorInitial())
    multi = plant(MultirotorPlant, PLUS, MultirotorInitial(rotors_at_hover=True))
    xq, xm = quad.initial_state(), multi.initial_state()  # type: ignore[attr-defined]
    assert xq == pytest.approx(xm, rel=1e-12)
    rng = np.random.default_rng(4)
    for k in range(2000):
        if k % 50 == 0:
            u = [Q.mass_kg * GRAVITY_M_S2 * rng.uniform(0.9, 1.2), *rng.uniform(-0.02, 0.02, 2),
                 rng.uniform(-2e-3, 2e-3)]
        xq = quad.advance(xq, u, k)  # type: ignore[attr-defined]
        xm = multi.advance(xm, [w / Q.rotor_speed_max_rad_s for w in mix(Q, u)], k)  # type: ignore[attr-defined]
    assert abs(xq[5]) > 0.01 and abs(xq[0]) > 0.01  # it did turn and move
    assert xm == pytest.approx(xq, rel=1e-9, abs=1e-12)


def test_the_iris_hovers_at_its_hover_command() -> None:
    p = MultirotorParams()
    assert p.hover_command() == pytest.approx(math.sqrt(1.5 * 9.81 / (4 * 5.84e-6)) / 1100)
    assert 0.6 < p.hover_command() < 0.8
    iris = plant(MultirotorPlant, dataclasses.replace(p, ground_contact=False),
                 MultirotorInitial(rotors_at_hover=True))
    x = iris.initial_state()  # type: ignore[attr-defined]
    for k in range(2000):
        x = iris.advance(x, [p.hover_command()] * 4, k)  # type: ignore[attr-defined]
    assert abs(x[2]) < 1e-9 and max(abs(v) for v in x[3:12]) < 1e-9


def test_on_the_ground_it_rests_until_its_thrust_lifts_it() -> None:
    p = MultirotorParams()
    iris = plant(MultirotorPlant, p, MultirotorInitial(rotors_at_hover=False))
    x = iris.initial_state()  # type: ignore[attr-defined]
    for k in range(500):  # disarmed: motors off
        x = iris.advance(x, [0.0] * 4, k)  # type: ignore[attr-defined]
    assert x[2] == 0.0 and x[8] == 0.0
    for k in range(500):  # 20 % above hover: it climbs
        x = iris.advance(x, [1.2 * p.hover_command()] * 4, k)  # type: ignore[attr-defined]
    assert x[2] > 0.1 and x[8] > 0.5


def test_motors_speed_up_and_slow_down_with_their_own_time_constants() -> None:
    p = MultirotorParams()
    iris = plant(MultirotorPlant, p, MultirotorInitial(rotors_at_hover=False), rate_hz=10_000)
    x = iris.initial_state()  # type: ignore[attr-defined]
    for k in range(round(p.motor_tau_up_s * 10_000)):
        x = iris.advance(x, [1.0] * 4, k)  # type: ignore[attr-defined]
    assert x[12] == pytest.approx(p.rotor_speed_max_rad_s * (1 - math.exp(-1)), rel=1e-6)
    x[12:16] = [p.rotor_speed_max_rad_s] * 4
    for k in range(round(p.motor_tau_down_s * 10_000)):
        x = iris.advance(x, [0.0] * 4, k)  # type: ignore[attr-defined]
    assert x[12] == pytest.approx(p.rotor_speed_max_rad_s * math.exp(-1), rel=1e-6)


def order_of(p: MultirotorParams) -> list[int]:
    return px4_motor_order(p.rotor_x_m, p.rotor_y_m, p.rotor_yaw_sign)


def test_px4_motor_order_maps_each_px4_motor_onto_the_rotor_at_its_place() -> None:
    assert order_of(MultirotorParams()) == [0, 1, 2, 3]  # the Iris defaults are in PX4's order
    p = MultirotorParams()
    perm = [2, 0, 3, 1]  # our rotor j is PX4's motor perm[j]
    shuffled = dataclasses.replace(
        p, rotor_x_m=tuple(p.rotor_x_m[i] for i in perm), rotor_y_m=tuple(p.rotor_y_m[i] for i in perm),
        rotor_yaw_sign=tuple(p.rotor_yaw_sign[i] for i in perm))
    order = order_of(shuffled)
    assert [perm[j] for j in order] == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="PX4 motor 1"):
        order_of(dataclasses.replace(p, rotor_yaw_sign=(1.0, -1.0, 1.0, 1.0)))
    a = 0.25 / math.sqrt(2.0)  # the thesis's 0.25 m arms, in PX4's order: matched by quadrant
    thesis = dataclasses.replace(p, rotor_x_m=(a, -a, a, -a), rotor_y_m=(-a, a, a, -a))
    assert order_of(thesis) == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="PX4 motor 1"):  # a "+" layout has no quadrants
        order_of(dataclasses.replace(p, rotor_x_m=(0.25, -0.25, 0.0, 0.0), rotor_y_m=(0.0, 0.0, 0.25, -0.25)))


def test_the_compiled_sub_steps_equal_the_python_model_bit_for_bit() -> None:
    """advance (numba) against make_derivatives + rk4_step: the same sums, the same order."""
    from plant_node.integrators import rk4_step
    from plant_node.multirotor import make_derivatives
    p = MultirotorParams(ground_contact=False)
    iris = plant(MultirotorPlant, p, MultirotorInitial())
    x = [0.1, 0.2, 1.0, 0.05, -0.03, 0.4, 0.3, -0.2, 0.1, 0.02, 0.01, -0.03, 500.0, 520.0, 510.0, 505.0]
    u = [0.8, 0.82, 0.79, 0.81]
    f, w = make_derivatives(p), iris.rotor_commands(u)  # type: ignore[attr-defined]
    ref = list(x)
    for k in range(200):
        ref = rk4_step(f, 0.0, ref, w, 0.001)
        x = iris.advance(x, u, k)  # type: ignore[attr-defined]
    assert x == ref


def test_a_px4_roll_command_rolls_the_iris_right() -> None:
    """PX4 rolls right (FRD roll > 0) by speeding up its left motors (3 front-left, 2 rear-left).
    A positive FLU roll lifts the left (+y) side too: the same motion, so our roll rate is
    positive (roll is the same angle in both frames)."""
    p = MultirotorParams()
    iris = plant(MultirotorPlant, dataclasses.replace(p, ground_contact=False),
                 MultirotorInitial(rotors_at_hover=True))
    h = p.hover_command()
    x = iris.initial_state()  # type: ignore[attr-defined]
    for k in range(100):
        x = iris.advance(x, [h - 0.01, h + 0.01, h + 0.01, h - 0.01], k)  # type: ignore[attr-defined]
    assert x[9] > 0.1 and abs(x[10]) < 0.2 * abs(x[9])
