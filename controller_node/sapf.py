"""The shunt active filter's controller: SOGI-PLL, DC-link PI, and the inner current loop.

After ``shared/reference/plants-and-controllers.md`` section 2:

- A SOGI-PLL on the source voltage gives theta; a second SOGI, at the PLL's frequency, gives the
  fundamental ``v_f`` of the PCC voltage for the feed-forward.
- The DC-link voltage, averaged over one half-cycle (which removes its 100 Hz ripple exactly),
  feeds a PI whose output is the amplitude k of the source-current reference
  ``i_s* = k sin(theta)``; then ``i_c* = i_s* - i_L``. The PI is designed from (zeta, wn) on the
  power-balance plant K/s with ``K = Vm / (2 C Vc*)``: ``Kp = 2 zeta wn / K``, ``Ki = wn^2 / K``.
- The inner loop acts on ``e = i_c - i_c*`` (``[controller.current]``, chosen by ``kind``):
  ``none`` (gates off: the load alone), ``hysteresis`` (band h), ``smc`` or ``sc``.

Plant: ``Lf di_c/dt = v - Rf i_c - u Vc``. Imposing ``T psi' + psi = 0`` on ``psi = e + lambda
int e`` gives ``u = [v_f - Rf i_c - Lf di_c*/dt + Lf lambda e + Lf psi / T] / Vc``. The
reference writes ``+ Rf i_c``; from the plant equation the sign is minus (``u Vc = v - Rf i_c -
Lf di_c/dt``), which is what this code uses. SMC uses the same equivalent control with
``psi / T`` replaced by the switching term ``k sat(s / phi)`` (``sign`` for phi = 0) on
``s = e + lambda int e``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from hil_bridge.config import ConfigError
from hil_bridge.interfaces import ConfigTypes
from hil_bridge.signals import SignalTable

POS = {"min_exclusive": 0.0}
TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class SapfNominal:
    """The controller's model of the circuit (defaults: the thesis's Table 5.1)."""

    filter_inductance_h: float = field(default=8e-3, metadata=POS)
    filter_resistance_ohm: float = field(default=0.1, metadata={"min": 0.0})
    dc_link_capacitance_f: float = field(default=1100e-6, metadata=POS)
    source_peak_v: float = field(default=50.0, metadata=POS)
    frequency_hz: float = field(default=50.0, metadata=POS)


@dataclass(frozen=True)
class PllGains:
    wn_rad_s: float = field(default=110.0, metadata=POS)
    zeta: float = field(default=0.7, metadata=POS)
    sogi_gain: float = field(default=math.sqrt(2.0), metadata=POS)


@dataclass(frozen=True)
class DcLink:
    reference_v: float = field(default=110.0, metadata=POS)
    step_times_s: tuple[float, ...] = ()
    """Reference steps: at each time, the reference becomes the matching step_values_v."""
    step_values_v: tuple[float, ...] = ()
    zeta: float = field(default=0.7, metadata=POS)
    wn_rad_s: float = field(default=40.0, metadata=POS)
    """Natural frequency of the voltage loop; keep it well below the 100 Hz ripple (628 rad/s)."""
    amplitude_limit_a: float = field(default=25.0, metadata=POS)
    """Bound on k (the source-current amplitude), with the integral clamped to it (anti-windup)."""
    half_cycle_filter: bool = True
    """Average Vc over a half-cycle before the PI (else the 100 Hz ripple leaks into i_s*)."""

    def gains(self, nominal: SapfNominal) -> tuple[float, float]:
        """(Kp, Ki) from (zeta, wn) on the plant K/s, K = Vm / (2 C Vc*)."""
        k = nominal.source_peak_v / (2.0 * nominal.dc_link_capacitance_f * self.reference_v)
        return 2.0 * self.zeta * self.wn_rad_s / k, self.wn_rad_s ** 2 / k


@dataclass(frozen=True)
class NoFilter:
    """Gates off: the diode-bridge load alone on the source."""

    kind: str = field(default="none", metadata={"choices": ("none",)})


@dataclass(frozen=True)
class Hysteresis:
    band_a: float = field(default=0.25, metadata=POS)
    """h: e > h gives u = +1, e < -h gives u = -1, otherwise u holds."""

    kind: str = field(default="hysteresis", metadata={"choices": ("hysteresis",)})


@dataclass(frozen=True)
class SlidingMode:
    k_a_s: float = field(default=2e4, metadata={"min": 0.0})
    """Switching gain on s' (A/s)."""

    kind: str = field(default="smc", metadata={"choices": ("smc",)})
    lambda_1_s: float = field(default=0.0, metadata={"min": 0.0})
    """s = e + lambda int e (0: s = e)."""
    boundary_a: float = field(default=0.0, metadata={"min": 0.0})
    """Phi of sat(s / Phi); 0 switches with sign(s)."""


@dataclass(frozen=True)
class Synergetic:
    t_s: float = field(default=5e-4, metadata=POS)
    """T of the manifold T psi' + psi = 0."""

    kind: str = field(default="sc", metadata={"choices": ("sc",)})
    lambda_1_s: float = field(default=500.0, metadata={"min": 0.0})
    """psi = e + lambda int e."""


CURRENT_LAWS = {"none": NoFilter, "hysteresis": Hysteresis, "smc": SlidingMode, "sc": Synergetic}


@dataclass
class SapfState:
    """The controller's state, updated in place by each step (one object per run)."""

    v1: float = 0.0
    v2: float = 0.0
    theta: float = 0.0
    pll_integral: float = 0.0
    f1: float = 0.0
    f2: float = 0.0
    vs_prev: float = 0.0
    vpcc_prev: float = 0.0
    vc_window: list[float] = field(default_factory=list)
    vc_sum: float = 0.0
    vc_next: int = 0
    vdc_integral: float = 0.0
    e_integral: float = 0.0
    ic_ref_last: float = math.nan
    u_last: float = 1.0
    extras: list[float] = field(default_factory=list)


def sogi(v1: float, v2: float, v_prev: float, v: float, w: float, k: float,
         h: float) -> tuple[float, float]:
    """One step of the second-order generalised integrator: v1 in phase with v, v2 lagging 90 deg.

    ``v1' = w (k (v - v1) - v2)``, ``v2' = w v1``, discretised by the trapezoidal rule (Tustin),
    which keeps the phase at the resonance; forward Euler lags by about 1.2 w h (0.019 rad at
    50 Hz and 20 kHz, measured), and the PLL then locks to the lagging phase.
    """
    a = 0.5 * w * h
    ka = k * a
    det = 1.0 + ka + a * a
    drive = ka * (v_prev + v)
    n1 = (1.0 - ka - a * a) * v1 - 2.0 * a * v2 + drive
    n2 = 2.0 * a * v1 + (1.0 + ka - a * a) * v2 + a * drive
    return n1 / det, n2 / det


class SapfController:
    """The filter's controller as the bridge sees it: the plant's six measurements in, (u, enable)
    out; the DC-link voltage reference is the law's reference."""

    inputs: ClassVar[SignalTable] = SignalTable.of(
        ("v_s", "V"), ("v_pcc", "V"), ("i_s", "A"), ("i_L", "A"), ("i_c", "A"), ("Vc", "V"))
    outputs: ClassVar[SignalTable] = SignalTable.of(("u", "1"), ("gate_enable", "1"))
    references: ClassVar[SignalTable] = SignalTable.of(("Vc_ref", "V"))
    extras: ClassVar[SignalTable] = SignalTable.of(
        ("i_s_ref", "A"), ("i_c_ref", "A"), ("theta", "rad"), ("amplitude", "A"), ("Vc_filtered", "V"),
        ("v_f", "V"))

    @classmethod
    def config_types(cls, raw: Mapping[str, Any]) -> ConfigTypes:
        return {"nominal": SapfNominal, "pll": PllGains, "dc_link": DcLink, "current": CURRENT_LAWS,
                "gates": Gates}

    @classmethod
    def check_config(cls, resolved: Mapping[str, Any], src: str) -> None:
        dc = resolved["controller"]["dc_link"]
        times, values = dc["step_times_s"], dc["step_values_v"]
        if len(times) != len(values):
            raise ConfigError(src, "controller.dc_link.step_values_v",
                              f"expected {len(times)} values (one per step time), got {len(values)}")
        if list(times) != sorted(times):
            raise ConfigError(src, "controller.dc_link.step_times_s", "expected increasing times")
        source = resolved["plant"].get("source", {})
        peak = source.get("peak_v", resolved["controller"]["nominal"]["source_peak_v"])
        peak *= 1.0 + sum(p for p in source.get("harmonic_pct", ())) / 100.0
        for key, v in [("reference_v", dc["reference_v"])] + [("step_values_v", v) for v in values]:
            if v <= peak:
                raise ConfigError(src, f"controller.dc_link.{key}", f"expected a DC-link reference above "
                                  f"the source's peak ({peak:g} V; the inverter cannot shape the "
                                  f"current below it), got {v:g} V")

    def __init__(self, parts: Mapping[str, Any], dt_s: float, rng: np.random.Generator) -> None:
        self.nominal: SapfNominal = parts["nominal"]
        self.pll: PllGains = parts["pll"]
        self.dc: DcLink = parts["dc_link"]
        self.current: Any = parts["current"]
        self.gates: Gates = parts["gates"]
        self.h = dt_s
        self.w0 = TWO_PI * self.nominal.frequency_hz
        self.kp_v, self.ki_v = self.dc.gains(self.nominal)
        self.window = max(1, round(1.0 / (2.0 * self.nominal.frequency_hz * dt_s)))

    def initial_state(self) -> SapfState:
        return SapfState()

    def reference(self, t: float) -> list[float]:
        v = self.dc.reference_v
        for ts, vs in zip(self.dc.step_times_s, self.dc.step_values_v):
            if t >= ts - 1e-12:
                v = vs
        return [v]

    def step(self, st: SapfState, y: Sequence[float], ref: Sequence[float],
             t: float) -> tuple[SapfState, list[float]]:
        v_s, v_pcc, _, i_l, i_c, vc = y
        h, _nom, pll = self.h, self.nominal, self.pll
        # PLL on the source voltage
        w = st.pll_integral + self.w0
        st.v1, st.v2 = sogi(st.v1, st.v2, st.vs_prev, v_s, w, pll.sogi_gain, h)
        st.vs_prev = v_s
        amp = math.hypot(st.v1, st.v2)
        eps = (st.v1 * math.cos(st.theta) + st.v2 * math.sin(st.theta)) / amp if amp > 1e-9 else 0.0
        st.pll_integral += pll.wn_rad_s ** 2 * eps * h
        w_hat = min(max(self.w0 + st.pll_integral + 2.0 * pll.zeta * pll.wn_rad_s * eps, 0.5 * self.w0),
                    1.5 * self.w0)
        st.theta = (st.theta + w_hat * h) % TWO_PI
        st.f1, st.f2 = sogi(st.f1, st.f2, st.vpcc_prev, v_pcc, w, pll.sogi_gain, h)  # the PCC's fundamental
        st.vpcc_prev = v_pcc
        # DC-link PI on Vc averaged over a half-cycle
        if self.dc.half_cycle_filter:
            if len(st.vc_window) < self.window:
                st.vc_window.append(vc)
                st.vc_sum += vc
            else:
                st.vc_sum += vc - st.vc_window[st.vc_next]
                st.vc_window[st.vc_next] = vc
                st.vc_next = (st.vc_next + 1) % self.window
            vc_f = st.vc_sum / len(st.vc_window)
        else:
            vc_f = vc
        ev = ref[0] - vc_f
        limit = self.dc.amplitude_limit_a
        enabled = t >= self.gates.enable_s and not isinstance(self.current, NoFilter)
        if enabled:  # no integration while the gates are off (nothing acts on the error)
            st.vdc_integral = min(max(st.vdc_integral + self.ki_v * ev * h, -limit), limit)
        k = min(max(self.kp_v * ev + st.vdc_integral, -limit), limit)
        i_s_ref = k * math.sin(st.theta)
        i_c_ref = i_s_ref - i_l
        di_ref = 0.0 if math.isnan(st.ic_ref_last) else (i_c_ref - st.ic_ref_last) / h
        st.ic_ref_last = i_c_ref
        e = i_c - i_c_ref
        u = self._inner(st, e, st.f1, i_c, vc, di_ref, enabled)
        st.extras = [i_s_ref, i_c_ref, st.theta, k, vc_f, st.f1]
        return st, [u, 1.0 if enabled else 0.0]

    def _inner(self, st: SapfState, e: float, v_f: float, i_c: float, vc: float, di_ref: float,
               enabled: bool) -> float:
        c = self.current
        if not enabled:
            st.e_integral = 0.0
            return 0.0
        if isinstance(c, Hysteresis):
            if e > c.band_a:
                st.u_last = 1.0
            elif e < -c.band_a:
                st.u_last = -1.0
            return st.u_last
        lf, rf, h = self.nominal.filter_inductance_h, self.nominal.filter_resistance_ohm, self.h
        integral = st.e_integral + e * h
        s = e + c.lambda_1_s * integral
        if isinstance(c, Synergetic):
            drive = s / c.t_s
        else:
            drive = c.k_a_s * (min(max(s / c.boundary_a, -1.0), 1.0) if c.boundary_a > 0
                               else math.copysign(1.0, s) if s != 0.0 else 0.0)
        vc = max(vc, 1.0)  # an unmeasured or discharged link: avoid dividing by ~0
        d = (v_f - rf * i_c - lf * di_ref + lf * c.lambda_1_s * e + lf * drive) / vc
        if -1.0 <= d <= 1.0:
            st.e_integral = integral  # integrate only while unsaturated (anti-windup)
        return float(min(max(d, -1.0), 1.0))

    def extras_row(self, st: SapfState) -> list[float]:
        return list(st.extras) if st.extras else [0.0] * len(self.extras)


@dataclass(frozen=True)
class Gates:
    enable_s: float = field(default=0.0, metadata={"min": 0.0})
    """When the gates are enabled (before that the DC link sits at its diode pre-charge)."""
