"""The PID cascade's pieces and the trajectories."""

from __future__ import annotations

import math

import pytest

from controller_node.kernels import pid_term, wrap_angle
from controller_node.pid import PidGains
from controller_node.quadrotor_kernels import attitude_references
from controller_node.trajectories import Helix, Step, VerticalTakeoffLanding
from hil_bridge.core.constants import GRAVITY_M_S2


@pytest.mark.parametrize("accel", [(0.5, -0.3, 0.2), (-1.0, 2.0, -1.5), (0.0, 0.0, 0.0)])
@pytest.mark.parametrize("psi_d", [0.0, 0.7, -2.5])
def test_inverse_kinematics_reproduce_the_requested_acceleration(accel: tuple[float, float, float],
                                                                 psi_d: float) -> None:
    """Feeding (U1, phi_d, th_d) back into the model's translational equations gives (vx, vy, vz)."""
    m = 0.486
    u1, phi, th = attitude_references(m, *accel, psi_d, max_tilt=1.2)
    ux = math.cos(phi) * math.sin(th) * math.cos(psi_d) + math.sin(phi) * math.sin(psi_d)
    uy = math.cos(phi) * math.sin(th) * math.sin(psi_d) - math.sin(phi) * math.cos(psi_d)
    got = (ux * u1 / m, uy * u1 / m, math.cos(phi) * math.cos(th) * u1 / m - GRAVITY_M_S2)
    assert got == pytest.approx(accel, abs=1e-12)


def test_tilt_is_limited() -> None:
    _, phi, th = attitude_references(0.486, 50.0, 50.0, 0.0, 0.0, max_tilt=0.3)
    assert abs(phi) <= 0.3 + 1e-12 and abs(th) <= 0.3 + 1e-12


def pid_step(g: PidGains, integral: float, e: float, e_dot: float, dt: float) -> tuple[float, float]:
    """(new integral, output) of the PID term the cascades compute."""
    integral, out = pid_term(g.kp, g.ki, g.kd, g.integral_limit, integral, e, e_dot, dt)
    return integral, out


def test_pid_integral_is_clamped() -> None:
    g = PidGains(kp=0.0, ki=2.0, kd=0.0, integral_limit=0.5)
    integral, out = 0.0, 0.0
    for _ in range(10_000):
        integral, out = pid_step(g, integral, 1.0, 0.0, 0.001)
    assert out == pytest.approx(0.5)  # 10 s of unit error would give 20 without the clamp
    integral, out = pid_step(g, integral, -1.0, 0.0, 0.001)
    assert out < 0.5  # and it unwinds at once


def test_pid_terms() -> None:
    g = PidGains(kp=2.0, ki=0.0, kd=3.0)
    assert pid_step(g, 0.0, 0.5, -0.1, 0.01)[1] == pytest.approx(2.0 * 0.5 + 3.0 * -0.1)


def test_wrap_angle() -> None:
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-3 * math.pi / 2) == pytest.approx(math.pi / 2)
    assert wrap_angle(0.3) == pytest.approx(0.3)


@pytest.mark.parametrize("traj", [Helix(radius_m=1.5, angular_rate_rad_s=0.8, climb_rate_m_s=0.2),
                                  VerticalTakeoffLanding(height_m=2.0, climb_s=2.0, hold_s=1.0)])
def test_reference_derivatives_match_finite_differences(traj: object) -> None:
    """The analytic first and second derivatives agree with central differences (error O(h^2))."""
    h = 1e-4
    for t in (0.3, 1.1, 2.7, 4.9):
        r0, rp, rm = (traj.reference(t + d) for d in (0.0, h, -h))  # type: ignore[attr-defined]
        for i in range(4):
            assert r0[4 + i] == pytest.approx((rp[i] - rm[i]) / (2 * h), abs=1e-6)
            assert r0[8 + i] == pytest.approx((rp[i] - 2 * r0[i] + rm[i]) / h**2, abs=1e-3)


def test_helix_starts_at_its_radius_and_climbs() -> None:
    h = Helix(radius_m=1.0, angular_rate_rad_s=0.5, climb_rate_m_s=0.1, z0_m=0.2)
    assert h.reference(0.0)[:3] == pytest.approx([1.0, 0.0, 0.2])
    assert h.reference(10.0)[2] == pytest.approx(1.2)


def test_step_jumps_once() -> None:
    s = Step(start=(0.0, 0.0, 1.0, 0.0), target=(1.0, 0.0, 1.0, 0.0), at_s=2.0)
    assert s.reference(1.999)[0] == 0.0 and s.reference(2.0)[0] == 1.0


def test_vtol_lands_where_it_took_off() -> None:
    v = VerticalTakeoffLanding(height_m=1.0, takeoff_at_s=0.5, climb_s=3.0, hold_s=4.0)
    assert v.reference(0.0)[2] == 0.0
    assert v.reference(5.0)[2] == pytest.approx(1.0)
    assert v.reference(20.0)[2] == pytest.approx(0.0, abs=1e-12)


def test_sc_error_decays_with_poles_at_minus_lambda_and_minus_one_over_t() -> None:
    """A double integrator x'' = u under SC from e0 = 1, e0' = 0: the error follows
    e(t) = e0 exp(-lambda t) + psi0 / (lambda - 1/T) (exp(-t/T) - exp(-lambda t)), psi0 = lambda e0.
    Simulated with exact zero-order-hold steps of 0.1 ms, it stays within 1e-3 of that curve
    (the sample-and-hold error is of order lambda * dt)."""
    from controller_node.quadrotor_model_based import ScLoop, sc_law
    g = ScLoop(lambda_1_s=3.0, t_s=0.2)
    dt, x, v = 1e-4, 1.0, 0.0
    lam, inv_t = g.lambda_1_s, 1 / g.t_s
    worst = 0.0
    at: dict[int, float] = {}
    for k in range(1, 30001):
        u = sc_law(g, x, v, 0.0, 0.0, 1.0)
        x, v = x + v * dt + 0.5 * u * dt * dt, v + u * dt
        t = k * dt
        exact = math.exp(-lam * t) + lam / (lam - inv_t) * (math.exp(-inv_t * t) - math.exp(-lam * t))
        worst = max(worst, abs(x - exact))
        if k % 10000 == 0:
            at[k // 10000] = x
    assert worst < 1e-3
    # Once the fast pole (-1/T = -5 /s) has died out, ln e falls at the slow one, -lambda = -3 /s
    # (the fast term still bends it by 0.01 /s between t = 2 and 3 s).
    assert math.log(at[3] / at[2]) == pytest.approx(-lam, abs=0.02)


def test_smc_without_switching_equals_sc_with_k1_one_over_t() -> None:
    from controller_node.quadrotor_model_based import ScLoop, SmcLoop, sc_law, smc_law
    rng = __import__("numpy").random.default_rng(5)
    for _ in range(200):
        lam, t_s = rng.uniform(0.5, 20.0), rng.uniform(0.02, 2.0)
        e, de, acc, f, beta = rng.normal(size=5)
        beta = abs(beta) + 0.1
        a = smc_law(SmcLoop(lambda_1_s=lam, k1_1_s=1 / t_s, k=0.0), e, de, acc, f, beta)
        b = sc_law(ScLoop(lambda_1_s=lam, t_s=t_s), e, de, acc, f, beta)
        assert a == pytest.approx(b, rel=1e-12, abs=1e-12)


def test_smc_switching_term_and_boundary_layer() -> None:
    from controller_node.quadrotor_model_based import SmcLoop, smc_law
    g = SmcLoop(lambda_1_s=1.0, k1_1_s=0.0, k=2.0)
    assert smc_law(g, 1e-9, 0.0, 0.0, 0.0, 1.0) == pytest.approx(-2.0, abs=1e-8)  # sign: full k at once
    layer = SmcLoop(lambda_1_s=1.0, k1_1_s=0.0, k=2.0, boundary=0.1)
    assert smc_law(layer, 0.05, 0.0, 0.0, 0.0, 1.0) == pytest.approx(-1.0)  # -k s / Phi, s = 0.05


@pytest.mark.parametrize("module", ["pid", "trajectories", "kernels"])
def test_the_generic_law_modules_import_nothing_quadrotor_specific(module: str) -> None:
    """A PID term or a trajectory serves any law: its module imports no ``quadrotor_*`` one."""
    import ast

    from conftest import ROOT
    tree = ast.parse((ROOT / "controller_node" / f"{module}.py").read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    names += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert not [n for n in names if "quadrotor" in n]


def test_the_pid_step_takes_its_reference_and_state_arrays_and_sees_changed_lists(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A tick's step takes the array its reference came from and the array of the state it
    returned last, converting only the measurement; a reference list changed in place is
    converted again, and every step equals a fresh law's."""
    import numpy as np

    import controller_node.quadrotor_pid as pid
    from conftest import QUAD
    from hil_bridge import config
    from hil_bridge.run.cores import ControllerCore
    law, fresh = (ControllerCore(config.load(QUAD)).law for _ in range(2))
    converted = 0

    class Counting:
        """numpy, counting its conversions of lists and tuples to arrays."""

        def __getattr__(self, name: str) -> object:
            return getattr(np, name)

        def asarray(self, *args: object, **kw: object) -> np.ndarray:
            nonlocal converted
            converted += 1
            return np.asarray(*args, **kw)  # type: ignore[call-overload,no-any-return]

        def array(self, *args: object, **kw: object) -> np.ndarray:
            nonlocal converted
            converted += 1
            return np.array(*args, **kw)  # type: ignore[call-overload,no-any-return]

    y = [1.0, 0.1, 0.0, 0.01, -0.02, 0.0, 0.0, 0.5, 0.1, 0.0, 0.0, 0.0]
    state, state_f = law.initial_state(), fresh.initial_state()
    monkeypatch.setattr(pid, "np", Counting())
    for k in range(10):
        t = k / 1000
        ref = law.reference(t)
        state, u = law.step(state, y, ref, t)
        monkeypatch.setattr(pid, "np", np)
        state_f, u_f = fresh.step(state_f, list(y), fresh.reference(t), t)
        monkeypatch.setattr(pid, "np", Counting())
        assert (state, u) == (state_f, u_f)
    assert converted == 10 + 1  # the measurement each tick, the initial state once
    ref = law.reference(0.5)
    ref[0] += 0.25  # changed in place: converted again
    monkeypatch.setattr(pid, "np", np)
    assert law.step(state, y, ref, 0.5) == fresh.step(state_f, y, ref, 0.5)
