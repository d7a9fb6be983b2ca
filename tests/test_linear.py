"""The linear margins (hil_bridge.analysis.linear) against closed forms.

The plants and laws below are real plugins (hil_bridge.core.protocols), named by dotted path in
the config, so the margins come through the same path as the quadrotor's: build, trim, linearise
by differences, crossings, eigenvalue checks. Each closed form is derived in its test.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest

from conftest import CONFIGS, hil
from hil_bridge import config
from hil_bridge.analysis.linear import LinearMargins, NotLinearisable, linear_margins
from hil_bridge.core.constants import GRAVITY_M_S2
from hil_bridge.core.protocols import ConfigTypes
from hil_bridge.core.signals import SignalTable


@dataclass(frozen=True)
class Empty:
    pass


class IntegratorPlant:
    """x' = u, integrated exactly over the held input; x measured."""

    state: ClassVar[SignalTable] = SignalTable.of(("x", "m"))
    outputs: ClassVar[SignalTable] = state
    inputs: ClassVar[SignalTable] = SignalTable.of(("u", "m/s"))
    extras: ClassVar[SignalTable] = SignalTable(())

    @classmethod
    def config_types(cls, raw: Mapping[str, Any]) -> ConfigTypes:
        return {"params": Empty}

    def __init__(self, parts: Mapping[str, Any], dt_s: float, substeps: int,
                 rng: np.random.Generator) -> None:
        self.h, self.substeps = dt_s / substeps, substeps

    def initial_state(self) -> list[float]:
        return [0.3]  # off the operating point: the trim search has to find x = 0

    def advance(self, x: Sequence[float], u: Sequence[float], tick: int, first: int = 0,
                count: int | None = None) -> list[float]:
        n = self.substeps - first if count is None else count
        return [x[0] + n * self.h * u[0]]

    def measure(self, x: Sequence[float], tick: int) -> list[float]:
        return [x[0]]

    def extras_row(self, x: Sequence[float], u: Sequence[float], tick: int) -> list[float]:
        return []

    def safe_input(self) -> list[float]:
        return [0.0]


class DoubleIntegratorPlant(IntegratorPlant):
    """x'' = u (x' = v), integrated exactly over the held input; x and v measured."""

    state: ClassVar[SignalTable] = SignalTable.of(("x", "m"), ("v", "m/s"))
    outputs: ClassVar[SignalTable] = state
    inputs: ClassVar[SignalTable] = SignalTable.of(("u", "m/s^2"))

    def initial_state(self) -> list[float]:
        return [0.2, -0.1]

    def advance(self, x: Sequence[float], u: Sequence[float], tick: int, first: int = 0,
                count: int | None = None) -> list[float]:
        t = (self.substeps - first if count is None else count) * self.h
        return [x[0] + x[1] * t + 0.5 * u[0] * t * t, x[1] + u[0] * t]

    def measure(self, x: Sequence[float], tick: int) -> list[float]:
        return [x[0], x[1]]


@dataclass(frozen=True)
class Gains:
    kp: float = 1.0
    kd: float = 0.0


class ProportionalLaw:
    """u = kp (0 - x): no state."""

    inputs: ClassVar[SignalTable] = IntegratorPlant.outputs
    outputs: ClassVar[SignalTable] = IntegratorPlant.inputs
    references: ClassVar[SignalTable] = SignalTable.of(("x_ref", "m"))

    @classmethod
    def config_types(cls, raw: Mapping[str, Any]) -> ConfigTypes:
        return {"params": Gains}

    def __init__(self, parts: Mapping[str, Any], dt_s: float, rng: np.random.Generator) -> None:
        self.g: Gains = parts["params"]

    def initial_state(self) -> tuple[float, ...]:
        return ()

    def reference(self, t: float) -> list[float]:
        return [0.0]

    def step(self, state: tuple[float, ...], y: Sequence[float], ref: Sequence[float],
             t: float) -> tuple[tuple[float, ...], list[float]]:
        return state, [self.g.kp * (ref[0] - y[0])]


class PdLaw(ProportionalLaw):
    """u = kp (0 - x) - kd v, the derivative from the measured rate."""

    inputs: ClassVar[SignalTable] = DoubleIntegratorPlant.outputs
    outputs: ClassVar[SignalTable] = DoubleIntegratorPlant.inputs

    def step(self, state: tuple[float, ...], y: Sequence[float], ref: Sequence[float],
             t: float) -> tuple[tuple[float, ...], list[float]]:
        return state, [self.g.kp * (ref[0] - y[0]) - self.g.kd * y[1]]


class IntegratorAtRest(IntegratorPlant):
    def initial_state(self) -> list[float]:
        return [0.0]


class RelayLaw(ProportionalLaw):
    """u = -kp sign(x): no slope at the operating point x = 0."""

    def step(self, state: tuple[float, ...], y: Sequence[float], ref: Sequence[float],
             t: float) -> tuple[tuple[float, ...], list[float]]:
        return state, [-self.g.kp * math.copysign(1.0, y[0] - ref[0]) if y[0] != ref[0] else 0.0]


def loop_config(plant: str, law: str, rate_hz: int, substeps: int = 1, kp: float = 1.0, kd: float = 0.0,
                down_delay_s: float = 0.0) -> config.Config:
    raw = {"run": {"duration_s": 1.0, "control_rate_hz": rate_hz},
           "plant": {"model": f"test_linear:{plant}", "rate_hz": rate_hz * substeps},
           "controller": {"law": f"test_linear:{law}", "params": {"kp": kp, "kd": kd}},
           "link": {"down": {"delay_s": down_delay_s}}}
    return config.from_dict(raw, "test-loop.toml")


def first_unstable(char: Any, limit: int) -> int:
    """The first delay d (from 0) whose characteristic polynomial ``char(d)`` has a root on or
    outside the unit circle."""
    for d in range(limit):
        if np.max(np.abs(np.roots(char(d)))) >= 1.0:
            return d
    raise AssertionError("no unstable delay below the limit")


# --- an integrator under proportional gain K ---------------------------------------------------
#
# Continuous time: L(s) = K/s crosses |L| = 1 at w = K with 90 degrees of phase margin, so the
# delay margin is pi/(2K). Sampled by a zero-order hold with tick T: P(z) = T/(z - 1), so
# L(e^(jwT)) = KT/(e^(jwT) - 1), |L| = KT/(2 sin(wT/2)), arg L = -(pi/2 + wT/2). The crossover is
# w_c = (2/T) asin(KT/2), the phase margin pi/2 - w_c T/2, and the delay margin
# tau = (pi/2 - asin(KT/2)) T / (2 asin(KT/2)) = pi/(2K) - T/2 - O(K T^2): the hold's half tick.


@pytest.mark.parametrize(("k", "rate_hz"), [(1.0, 100), (10.0, 1000), (2.0, 50)])
def test_integrator_delay_margin_is_the_sampled_closed_form(k: float, rate_hz: int) -> None:
    lm = linear_margins(loop_config("IntegratorPlant", "ProportionalLaw", rate_hz, kp=k))
    t = 1.0 / rate_hz
    a = math.asin(k * t / 2.0)
    assert lm.crossover_rad_s == pytest.approx(2.0 * a / t, rel=1e-9)
    assert lm.phase_margin_rad == pytest.approx(math.pi / 2.0 - a, rel=1e-9)
    assert lm.delay_margin_pm_s == pytest.approx((math.pi / 2.0 - a) * t / (2.0 * a), rel=1e-9)
    # Within the hold's half tick of the continuous-time value, less O(K T^2).
    assert abs(lm.delay_margin_pm_s - (math.pi / (2.0 * k) - t / 2.0)) <= k * t * t
    assert lm.point.state == pytest.approx((0.0,), abs=1e-12)  # the trim found the set point


def test_integrator_whole_tick_margin_matches_the_characteristic_polynomial() -> None:
    """With d ticks of delay the loop is z^d (z - 1) + KT = 0: the first d with a root on or
    outside the unit circle, less one tick, is the largest tolerated delay."""
    k, rate = 1.0, 50
    t = 1.0 / rate
    lm = linear_margins(loop_config("IntegratorPlant", "ProportionalLaw", rate, kp=k))

    def char(d: int) -> list[float]:
        poly = np.zeros(d + 2)
        poly[0], poly[1] = 1.0, -1.0
        poly[d + 1] += k * t
        return list(poly)

    d = first_unstable(char, 200)
    assert lm.delay_margin_s == pytest.approx((d - 1) * t, abs=1e-12)
    assert (d - 1) * t < lm.delay_margin_pm_s <= d * t  # the phase-margin value, exact at whole ticks


def test_integrator_margin_resolves_sub_steps() -> None:
    """N sub-steps a tick, a delay of m ticks and j sub-steps: the plant integrates the previous
    command for j sub-steps, x[k+1] = x[k] - K h ((N - j) x[k-m] + j x[k-m-1]), so the loop is
    z^(m+1) (z - 1) + K h ((N - j) z + j) = 0. The margin is the first unstable delay in
    sub-steps, less one sub-step."""
    k, rate, n = 3.0, 50, 4
    h = 1.0 / (rate * n)

    def char(s: int) -> list[float]:
        m, j = divmod(s, n)
        poly = np.zeros(m + 3)
        poly[0], poly[1] = 1.0, -1.0
        poly[m + 1] += k * h * (n - j)
        poly[m + 2] += k * h * j
        return list(poly)

    s = first_unstable(char, 400)
    lm = linear_margins(loop_config("IntegratorPlant", "ProportionalLaw", rate, substeps=n, kp=k))
    assert lm.delay_margin_s == pytest.approx((s - 1) * h, abs=1e-12)
    assert s % n >= 2  # between whole ticks, and not a whole tick's margin: sub-steps were resolved
    # A constant delay already in the config is the base the margin is counted from.
    base = 3 * h
    on_top = linear_margins(loop_config("IntegratorPlant", "ProportionalLaw", rate, substeps=n, kp=k,
                                        down_delay_s=base))
    assert on_top.base_delay_s == pytest.approx(base)
    assert on_top.delay_margin_s == pytest.approx((s - 1) * h - base, abs=1e-12)


# --- a double integrator under PD --------------------------------------------------------------
#
# L(s) = (kp + kd s)/s^2: |L(jw)| = 1 at w_c^2 = (kd^2 + sqrt(kd^4 + 4 kp^2))/2, where
# arg L = atan(kd w_c / kp) - pi, so the phase margin is atan(kd w_c / kp) and the delay margin
# atan(kd w_c / kp) / w_c. Sampled with a hold at a fine tick T, the loop lags by T/2 more at
# every frequency (the hold), up to O((w T)^2) in gain and phase.


@pytest.mark.parametrize(("kp", "kd"), [(1.0, 1.0), (4.0, 0.5), (100.0, 20.0)])
def test_double_integrator_pd_delay_margin(kp: float, kd: float) -> None:
    rate = 1000
    t = 1.0 / rate
    lm = linear_margins(loop_config("DoubleIntegratorPlant", "PdLaw", rate, kp=kp, kd=kd))
    wc = math.sqrt((kd * kd + math.sqrt(kd**4 + 4.0 * kp * kp)) / 2.0)
    pm = math.atan(kd * wc / kp)
    assert lm.crossover_rad_s == pytest.approx(wc, rel=(wc * t) ** 2 + 1e-9)
    assert lm.phase_margin_rad == pytest.approx(pm - wc * t / 2.0, abs=(wc * t) ** 2)
    assert abs(lm.delay_margin_pm_s - (pm / wc - t / 2.0)) <= wc * t * t
    assert lm.delay_margin_s == pytest.approx((math.ceil(lm.delay_margin_pm_s / t) - 1) * t, abs=1e-12)
    assert lm.point.state == pytest.approx((0.0, 0.0), abs=1e-12)


# --- the jitter margin -------------------------------------------------------------------------
#
# Cervin et al. 2004 (the discrete-time form of Kao and Lincoln's criterion): a delay varying in
# [0, N] ticks keeps the loop stable if N |e^(jw) - 1| |T(e^(jw))| < 1 for all w. For the integrator
# under K, with a = KT: T = a/(z - 1 + a), and |(z - 1) T|^2 = 2 a^2 (1 - cos w)/(1 + c^2 - 2 c cos w)
# with c = 1 - a, which falls with cos w (its slope is -(1 - c)^2 / (...)^2), so it peaks at w = pi:
# 2a/(2 - a). The bound is N < (2 - a)/(2a), i.e. J_m = 1/K - T/2 seconds, below the delay margin
# pi/(2K) - T/2 (the continuous-time criterion's 1/K, less the hold's half tick).


@pytest.mark.parametrize(("k", "rate_hz"), [(1.0, 100), (5.0, 200), (2.0, 50)])
def test_integrator_jitter_margin_is_the_derived_bound(k: float, rate_hz: int) -> None:
    t = 1.0 / rate_hz
    lm = linear_margins(loop_config("IntegratorPlant", "ProportionalLaw", rate_hz, kp=k))
    assert lm.jitter_bound_s == pytest.approx(1.0 / k - t / 2.0, rel=1e-9)
    ticks = (2.0 - k * t) / (2.0 * k * t)
    assert lm.jitter_margin_s == pytest.approx((math.ceil(ticks) - 1) * t, abs=1e-12)
    assert lm.jitter_margin_s < lm.delay_margin_s


def test_jitter_margin_shrinks_to_nothing_at_the_delay_margin() -> None:
    """On top of a constant delay the tolerated jitter is smaller, and none is left once the
    constant delay uses the whole delay margin."""
    k, rate = 2.0, 50
    t = 1.0 / rate
    bare = linear_margins(loop_config("IntegratorPlant", "ProportionalLaw", rate, kp=k))
    halfway = linear_margins(loop_config("IntegratorPlant", "ProportionalLaw", rate, kp=k,
                                         down_delay_s=round(bare.delay_margin_s / 2 / t) * t))
    full = linear_margins(loop_config("IntegratorPlant", "ProportionalLaw", rate, kp=k,
                                      down_delay_s=bare.delay_margin_s))
    assert 0.0 < halfway.jitter_margin_s < bare.jitter_margin_s
    assert full.delay_margin_s == 0.0
    assert full.jitter_margin_s == 0.0


# --- what cannot be linearised, and the quadrotor ----------------------------------------------


def test_a_switching_law_is_refused_naming_the_input() -> None:
    with pytest.raises(NotLinearisable, match=r"test-loop\.toml.*not differentiable in measured x"):
        linear_margins(loop_config("IntegratorAtRest", "RelayLaw", 100))


def test_hil_linear_refuses_a_switching_law_with_exit_2(tmp_path: Path) -> None:
    src = tmp_path / "relay.toml"
    src.write_text('[run]\nduration_s = 1.0\ncontrol_rate_hz = 100\n\n'
                   '[plant]\nmodel = "test_linear:IntegratorAtRest"\nrate_hz = 100\n\n'
                   '[controller]\nlaw = "test_linear:RelayLaw"\n')
    out = hil("linear", str(src))
    assert out.returncode == 2, out.stderr
    assert f"hil linear: {src}: (plant/controller): expected a loop that can be linearised" in out.stderr
    assert "not differentiable in measured x" in out.stderr
    assert "Traceback" not in out.stderr


def _margins(name: str) -> LinearMargins:
    return linear_margins(config.load(CONFIGS / name))


def test_quadrotor_smc_is_linearised_through_its_smooth_part() -> None:
    """SMC's sign(s) has no slope at hover: its hook takes the switching term out, and what is left
    (k1 s) is SC with T = 1/k1, which the configs' gains make equal to quadrotor-sc's."""
    smc, sc = _margins("quadrotor-smc.toml"), _margins("quadrotor-sc.toml")
    assert any("switching terms" in n for n in smc.notes)
    assert smc.delay_margin_s == sc.delay_margin_s > 0.0
    assert smc.jitter_margin_s == sc.jitter_margin_s > 0.0
    assert smc.point.command[0] == pytest.approx(0.486 * GRAVITY_M_S2)  # hover: thrust = weight
    assert smc.delay_margin_s == pytest.approx((math.ceil(smc.delay_margin_pm_s / smc.tick_s) - 1)
                                               * smc.tick_s, abs=1e-12)


def test_hil_linear_prints_the_margins_of_the_pid_cascade() -> None:
    out = hil("linear", str(CONFIGS / "quadrotor-pid.toml"))
    assert out.returncode == 0, out.stderr
    lines = {line.split()[0] + " " + line.split()[1]: line for line in out.stdout.splitlines()
             if line.startswith(("delay margin", "jitter margin"))}
    delay = float(lines["delay margin"].split()[2])
    jitter = float(lines["jitter margin"].split()[2])
    assert 0.0 < jitter <= delay  # ms: a varying delay is tolerated less than a constant one
    assert "never reach its command" in out.stdout  # the integrals of the ki = 0 attitude loops
