"""Board emulation against theory: converters, PWM, ESC, impairments, and sub-step timing."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from conftest import QUAD
from hil_bridge import config
from hil_bridge.board.chains import CommandIn, CommandSpec, load_profile
from hil_bridge.board.converters import Converter, ConverterSpec, Esc, EscSpec, Pwm, PwmSpec
from hil_bridge.board.impair import Impairment, ImpairmentSpec
from hil_bridge.core.errors import ConfigError

DS1104 = load_profile("ds1104")


def test_ds1104_figures() -> None:
    """The reference's LSBs: 0.305 mV at 16 bits and 4.88 mV at 12 bits over +-10 V."""
    assert Converter(DS1104.adc["adc16"]).lsb == pytest.approx(0.305e-3, rel=1e-3)
    assert Converter(DS1104.adc["adc12"]).lsb == pytest.approx(4.88e-3, rel=1e-3)
    assert DS1104.dac["dac"].channels == 8 and DS1104.adc["adc16"].channels == 4


def test_a_quantised_ramp_is_within_half_an_lsb_and_saturates_outside() -> None:
    adc = Converter(ConverterSpec(bits=12, min_v=-10.0, max_v=10.0))
    inside = np.linspace(-10.0, 10.0 - adc.lsb, 100_001)
    err = np.array([adc(v) for v in inside]) - inside
    assert np.abs(err).max() <= adc.lsb / 2 * (1 + 1e-9)
    assert adc.saturated == 0
    assert adc(12.0) == pytest.approx(10.0 - adc.lsb) and adc(-11.0) == -10.0
    assert adc.saturated == 2


@pytest.mark.parametrize("bits", [8, 12, 16])
def test_sine_snr_is_6_02_n_plus_1_76_db(bits: int) -> None:
    """Bennett's model: quantisation noise uniform over one LSB gives SNR = 6.02 N + 1.76 dB for a
    full-scale sine. It holds when the error is uncorrelated with the signal, which an
    incommensurate frequency and N >= 8 give to within a few tenths of a dB: tolerance 0.3 dB."""
    adc = Converter(ConverterSpec(bits=bits, min_v=-10.0, max_v=10.0))
    n = 1 << 16
    amplitude = 10.0 - adc.lsb  # the top code is +10 V - 1 LSB
    x = amplitude * np.sin(2 * np.pi * 0.1234567 * np.arange(n))
    q = np.array([adc(v) for v in x])
    snr = 10 * np.log10(np.mean(x**2) / np.mean((q - x) ** 2))
    assert snr == pytest.approx(6.02 * bits + 1.76, abs=0.3)


def test_adc_noise_gain_and_offset_errors() -> None:
    rng = np.random.default_rng(4)
    spec = ConverterSpec(bits=16, noise_v=1e-3, offset_v=0.01, gain_error=0.002)
    adc = Converter(spec, rng)
    v = np.array([adc(1.0) for _ in range(20_000)])
    assert v.mean() == pytest.approx(1.0 * 1.002 + 0.01, abs=3 * 1e-3 / math.sqrt(20_000) + adc.lsb)
    # Noise of 1 mV rms plus the quantiser's LSB / sqrt(12).
    assert v.std() == pytest.approx(math.hypot(1e-3, adc.lsb / math.sqrt(12)), rel=0.05)


def test_a_converter_alone_converts_as_a_bank_and_builds_its_bank_once(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The per-value path gives the numbers of a bank of the same converter, noise draws and
    saturation count included; it no longer builds a bank for every value."""
    from hil_bridge.board import converters
    spec = ConverterSpec(bits=10, min_v=-5.0, max_v=5.0, noise_v=2e-3, offset_v=0.01, gain_error=-0.003)
    values = np.linspace(-6.0, 6.0, 2001).tolist()  # past both ends of the range
    alone, banked = Converter(spec, np.random.default_rng(9)), Converter(spec, np.random.default_rng(9))
    bank = converters.ConverterBank([banked])
    built = []
    init = converters.ConverterBank.__init__
    monkeypatch.setattr(converters.ConverterBank, "__init__",
                        lambda self, *a, **k: (built.append(1), init(self, *a, **k))[1])
    got = [alone(v) for v in values]
    assert got == [bank([v])[0] for v in values]
    assert alone.saturated == banked.saturated > 0
    assert built == []  # the converter's bank was built with it, not per value


def test_pwm_average_over_whole_periods_is_the_duty_within_the_resolution() -> None:
    pwm = Pwm(PwmSpec(clock_hz=10e6), carrier_hz=10_000, alignment="center")
    for duty in (0.0, 0.1234567, 0.5, 0.87654, 1.0):
        t1 = 20 * pwm.period_s
        edges = pwm.edges(duty, 0.0, t1)
        on = 0.0
        state, last = 0, 0.0
        for t, s in edges:
            on += (t - last) * state
            state, last = s, t
        on += (t1 - last) * state
        if duty == 1.0:
            on = t1 if not edges else on  # always on: no edge at all
        assert on / t1 == pytest.approx(duty, abs=1 / pwm.period_counts)


def test_pwm_dead_time_delays_each_turn_on_by_its_value() -> None:
    plain = Pwm(PwmSpec(clock_hz=10e6), carrier_hz=10_000, alignment="edge")
    dead = Pwm(PwmSpec(clock_hz=10e6), carrier_hz=10_000, dead_time_s=2e-6, alignment="edge")
    a, b = plain.edges(0.3, 0.0, 1e-3), dead.edges(0.3, 0.0, 1e-3)
    assert len(a) == len(b) == 20
    for (ta, sa), (tb, sb) in zip(a, b):
        assert sa == sb
        assert tb - ta == pytest.approx(2e-6 if sa == 1 else 0.0, abs=1e-12)


def test_pwm_duty_is_quantised_to_the_counter() -> None:
    pwm = Pwm(PwmSpec(clock_hz=1e6), carrier_hz=20_000)  # 50 counts per period
    assert pwm.quantise(0.3333) == pytest.approx(17 / 50)
    assert pwm.quantise(1.7) == 1.0


def test_esc_pulses() -> None:
    esc = Esc(EscSpec(resolution_us=4.0), unit_min=0.0, unit_max=20.0)
    assert esc.pulse_us(10.0) == 1500.0 and esc.pulse_us(0.0) == 1000.0
    assert esc.pulse_us(10.01) == 1500.0  # 0.5 us of change is below the 4 us resolution
    assert esc.value(esc.pulse_us(7.3)) == pytest.approx(7.3, abs=20.0 * 4.0 / 1000 / 2)
    esc.pulse_us(25.0)
    assert esc.saturated == 1


def impair(n: int = 100_000, seed: int = 1, **kw: object) -> Impairment:
    imp = Impairment(ImpairmentSpec(**kw), plant_rate_hz=1_000_000, rng=np.random.default_rng(seed))  # type: ignore[arg-type]
    for k in range(n):
        imp.deliveries(k * 1000)
    return imp


def test_random_loss_rate_within_its_confidence_bound() -> None:
    imp = impair(loss="random", loss_p=0.05)
    sigma = math.sqrt(0.05 * 0.95 / imp.sent)
    assert abs(imp.lost / imp.sent - 0.05) < 4 * sigma


def test_gilbert_elliott_loss_rate_and_burst_length() -> None:
    """Simple Gilbert (loss only in the bad state): loss rate p / (p + r), mean burst 1 / r."""
    p, r = 0.01, 0.25
    imp = impair(n=200_000, loss="gilbert-elliott", ge_p=p, ge_r=r)
    stats = imp.stats()
    assert stats["loss_rate"] == pytest.approx(p / (p + r), rel=0.08)
    assert stats["mean_burst"] == pytest.approx(1 / r, rel=0.05)


def test_four_state_markov_loss_rate_matches_its_stationary_distribution() -> None:
    p13, p14, p23, p31, p32 = 0.002, 0.01, 0.05, 0.3, 0.2
    m = np.array([[1 - p13 - p14, 0, p13, p14], [0, 1 - p23, p23, 0],
                  [p31, p32, 1 - p31 - p32, 0], [1, 0, 0, 0]])
    w, v = np.linalg.eig(m.T)
    pi = np.real(v[:, np.argmin(abs(w - 1))])
    pi /= pi.sum()
    imp = impair(n=300_000, loss="markov4", p13=p13, p14=p14, p23=p23, p31=p31, p32=p32)
    assert imp.lost / imp.sent == pytest.approx(pi[2] + pi[3], rel=0.08)


@pytest.mark.parametrize(("dist", "var_factor"), [("uniform", 1 / 3), ("normal", 1.0), ("pareto", 1.0),
                                                  ("paretonormal", 1.0)])
def test_jitter_moments(dist: str, var_factor: float) -> None:
    """Mean delay_s; variance jitter_s^2 (uniform on +-jitter_s: jitter_s^2 / 3). The bound on
    the mean is 4 standard errors; the variance of the heavy-tailed pareto is looser (15 %)."""
    j = 1e-4
    imp = impair(n=100_000, delay_s=1e-3, jitter_s=j, jitter_dist=dist)
    d = np.asarray(imp.delays_s)
    assert abs(d.mean() - 1e-3) < 4 * math.sqrt(var_factor) * j / math.sqrt(d.size)
    assert d.var() == pytest.approx(var_factor * j * j, rel=0.15 if "pareto" in dist else 0.03)


def test_jitter_correlation_is_the_lag_one_autocorrelation() -> None:
    imp = impair(n=50_000, delay_s=1e-3, jitter_s=1e-4, jitter_dist="normal", jitter_correlation=0.7)
    d = np.asarray(imp.delays_s) - 1e-3
    assert np.corrcoef(d[:-1], d[1:])[0, 1] == pytest.approx(0.7, abs=0.02)
    assert d.std() == pytest.approx(1e-4, rel=0.05)  # the variance is kept


def test_same_seed_same_sequence_and_order_kept() -> None:
    kw = {"delay_s": 2e-3, "jitter_s": 1.5e-3, "jitter_dist": "normal", "loss": "random", "loss_p": 0.1,
          "duplicate": 0.05}
    a, b = (Impairment(ImpairmentSpec(**kw), 10_000, np.random.default_rng(9)) for _ in range(2))  # type: ignore[arg-type]
    seq_a = [a.deliveries(k * 10) for k in range(5000)]
    assert seq_a == [b.deliveries(k * 10) for k in range(5000)]
    flat = [d for ds in seq_a for d in ds]
    assert flat == sorted(flat)  # reorder = false: never out of order, even with 1.5 ms of jitter
    r = Impairment(ImpairmentSpec(**kw, reorder=True), 10_000, np.random.default_rng(9))  # type: ignore[arg-type]
    flat_r = [d for k in range(5000) for d in r.deliveries(k * 10)]
    assert flat_r != sorted(flat_r)  # allowed to reorder, it does


def test_a_step_through_a_1_5_tick_delay_lands_on_its_sub_step() -> None:
    """1 kHz control, 10 sub-steps per tick: a command sent at tick 20 is due 15 sub-steps
    later, i.e. 5 sub-steps into tick 21 - not at tick 21's start, not at tick 22's."""
    down = ImpairmentSpec(delay_s=1.5e-3)
    cin = CommandIn([CommandSpec()], DS1104, down, substeps=10, plant_rate_hz=10_000, initial=[0.0],
                    rng=np.random.default_rng(0))
    timelines = {}
    for k in range(25):
        cin.receive(k, [1.0 if k >= 20 else 0.0])
        timelines[k] = cin.timeline(k)
    assert timelines[20] == [(0, [0.0]), (5, [0.0])]  # tick 19's zero arrives mid-tick 20
    assert timelines[21] == [(0, [0.0]), (5, [1.0])]
    assert timelines[22] == [(0, [1.0]), (5, [1.0])]


@pytest.mark.parametrize("on_missing", ["hold", "safe"])
def test_the_switched_timeline_shortcut_equals_the_general_case(on_missing: str) -> None:
    """Over an ideal link a switching channel needs no queue; the shortcut must cut every tick
    where the general case does, with frames missing now and then (a realtime deadline missed)."""
    specs = [CommandSpec(output="pwm", unit_min=-1.0, unit_max=1.0, carrier_hz=10_000.0, pwm_mode="switching",
                         safe_value=0.0, dead_time_s=2e-6), CommandSpec(safe_value=0.0)]
    link = ImpairmentSpec(on_missing=on_missing)
    rng = np.random.default_rng(7)
    fast, general = (CommandIn(specs, DS1104, link, substeps=50, plant_rate_hz=1_000_000, initial=[0.0, 0.0],
                               rng=np.random.default_rng(1)) for _ in range(2))
    general._one_switching = -1  # the queue and the merging of the general case
    assert fast._one_switching == 0
    for tick in range(400):
        if tick % 7 != 3:
            wire = [float(rng.uniform(-0.1, 1.1)), float(tick % 2)]
            for cin in (fast, general):
                cin.receive(tick, wire)
        assert fast.timeline(tick) == general.timeline(tick), tick
    assert fast.missing == general.missing == 57
    assert fast.inbox.impairment.sent == general.inbox.impairment.sent == 343


def test_pwm_switching_mode_puts_edges_on_their_sub_steps() -> None:
    """A 25 % duty at a 1 kHz carrier, 1 us sub-steps: the gate is high for 250 sub-steps a period."""
    spec = CommandSpec(output="pwm", unit_min=-1.0, unit_max=1.0, carrier_hz=1000.0, pwm_mode="switching",
                       alignment="edge")
    cin = CommandIn([spec], DS1104, ImpairmentSpec(), substeps=1000, plant_rate_hz=1_000_000, initial=[-1.0],
                    rng=np.random.default_rng(0))
    cin.receive(0, [0.25])
    assert cin.timeline(0) == [(0, [1.0]), (250, [-1.0])]


def test_config_errors_name_the_key(tmp_path: Path) -> None:
    cases = {
        "link.up.loss_p": (["link.up.loss=\"random\"", "link.up.loss_p=1.5"], "<= 1.0"),
        "link.down.jitter_dist": (['link.down.jitter_dist="gamma"'], "uniform, normal, pareto, paretonormal"),
        "board.profile": (['board.profile="ds9999"'], "ds1104"),
        "measure.signals.z.adc": (['board.profile="ds1104"', 'measure.signals.z.adc="adc24"'],
                                  "adc16, adc12"),
        "measure.signals.zz": (["measure.signals.zz.gain=2.0"], "unknown signal"),
        "link.up": (['link.up.loss="markov4"', "link.up.p31=0.8", "link.up.p32=0.5"], "p31 + p32"),
    }
    for key, (overrides, fragment) in cases.items():
        with pytest.raises(ConfigError) as info:
            config.load(QUAD, overrides)
        assert info.value.key == key and fragment in info.value.expected, (key, info.value)
    board = tmp_path / "board.toml"
    board.write_text("[adc.a]\nbits = 40\n")
    with pytest.raises(ConfigError, match=r"adc\.a\.bits: expected a value <= 32"):
        config.load(QUAD, [f'board.profile="{board}"'])
    board.write_text("[adc.a]\nmin_v = 5.0\nmax_v = 5.0\n")
    with pytest.raises(ConfigError, match=r"adc\.a\.max_v: expected a value above min_v"):
        config.load(QUAD, [f'board.profile="{board}"'])


def test_too_many_signals_for_the_board_is_told() -> None:
    cfg = config.load(QUAD, ['board.profile="ds1104"', 'measure.dac="dac"', 'measure.adc="adc16"'])
    assert any("adc 'adc16' has 4 channels on a ds1104, but 12 signals use it" in w for w in cfg.warnings)
    quiet = config.load(QUAD, ['board.profile="ds1104"', 'measure.adc="adc16"', "board.warn_channels=false"])
    assert quiet.warnings == ()


def test_a_missing_command_applies_the_safe_value_when_asked() -> None:
    """Every second frame lost (4-state model forced into alternation): those ticks get the
    safe value with on_missing = "safe", and keep the last command with "hold"."""
    cases = [(policy, expected, output) for policy, expected in (("safe", -5.0), ("hold", 2.0))
             for output in ("ideal", "dac")]
    for policy, expected, output in cases:
        link = ImpairmentSpec(loss="markov4", p14=1.0, on_missing=policy)  # 1 -> 4 (lost) -> 1 -> ...
        spec = CommandSpec(output=output, volts_per_unit=1.0, safe_value=-5.0)
        cin = CommandIn([spec], DS1104, link, substeps=4, plant_rate_hz=4000,
                        initial=[0.0], rng=np.random.default_rng(0))
        seen = []
        for k in range(6):
            cin.receive(k, [2.0])
            seen.append(cin.timeline(k)[-1][1][0])
        assert seen[1::2] == [2.0, 2.0, 2.0]  # delivered ticks
        assert seen[0::2] == [0.0 if policy == "hold" else -5.0] + [expected] * 2


def test_before_the_first_frame_the_initial_input_is_held() -> None:
    """Realtime: the first answer can miss its deadline; the actuators then keep the plant's
    initial (safe) input rather than get nothing."""
    for link in (ImpairmentSpec(), ImpairmentSpec(delay_s=0.01)):
        cin = CommandIn([CommandSpec(), CommandSpec()], DS1104, link, substeps=2, plant_rate_hz=2000,
                        initial=[0.0, -1.0], rng=np.random.default_rng(0))
        assert cin.timeline(0) == [(0, [0.0, -1.0])]


def test_the_esc_reads_the_pulse_at_its_own_rate() -> None:
    """A 500 Hz ESC under a 1 kHz loop, 10 kHz sub-steps: a new command is taken only every
    20 sub-steps, so a change sent at an odd tick waits for the next ESC frame."""
    spec = CommandSpec(output="esc", unit_min=0.0, unit_max=10.0, esc=EscSpec(rate_hz=500.0))
    cin = CommandIn([spec], DS1104, ImpairmentSpec(), substeps=10, plant_rate_hz=10_000, initial=[0.0],
                    rng=np.random.default_rng(0))
    out = {}
    for k in range(4):
        cin.receive(k, [Esc(spec.esc, 0.0, 10.0).pulse_us(4.0 if k >= 1 else 2.0)])
        out[k] = cin.timeline(k)
    assert out[0] == [(0, [2.0])]            # ESC frame at sub-step 0
    assert out[1] == [(0, [2.0])]            # tick 1 starts at sub-step 10: no ESC frame in it
    assert out[2] == [(0, [4.0])]            # sub-step 20: the ESC takes the new pulse


BENCH = QUAD.with_name("quadrotor-pid-ds1104.toml")


def test_board_adc_bits_sets_every_adc_and_dac_bits_every_dac_of_the_profile() -> None:
    own = config.load(BENCH)
    assert {n: c.bits for n, c in own.profile.adc.items()} == {"adc16": 16, "adc12": 12}
    cfg = config.load(BENCH, ["board.adc_bits=8"])
    assert {n: c.bits for n, c in cfg.profile.adc.items()} == {"adc16": 8, "adc12": 8}
    assert cfg.profile.dac == own.profile.dac and cfg.hash != own.hash
    cfg = config.load(BENCH, ["board.dac_bits=10"])
    assert cfg.profile.adc == own.profile.adc and cfg.profile.dac["dac"].bits == 10
    assert cfg.profile.adc["adc12"].noise_v == own.profile.adc["adc12"].noise_v  # only the bits change
    assert config.load(BENCH, ["board.adc_bits=0"]).profile == own.profile  # 0: the profile's own


def test_fewer_adc_bits_fly_worse(tmp_path: Path) -> None:
    from hil_bridge.analysis.summary import summarize
    from hil_bridge.run.cores import simulate

    def z_error(*overrides: str) -> float:
        cfg = config.load(BENCH, ["run.duration_s=2.0", *overrides])
        out = tmp_path / str(len(list(tmp_path.iterdir())))
        out.mkdir()
        simulate(cfg, out)
        return float(summarize(out, "offline", cfg.run.control_rate_hz, cfg.run.name, cfg.hash)
                      ["metrics"]["z"]["max_abs_error"])

    assert z_error("board.adc_bits=6") > 2 * z_error("board.adc_bits=16")


@pytest.mark.parametrize("value", ["33", "-1", "1.5", '"8"', "true"])
@pytest.mark.parametrize("key", ["board.adc_bits", "board.dac_bits"])
def test_board_bits_out_of_range_or_not_integers_are_refused(key: str, value: str) -> None:
    with pytest.raises(ConfigError) as info:
        config.load(BENCH, [f"{key}={value}"])
    assert info.value.source == str(BENCH) and info.value.key == key
    assert "expected an integer from 1 to 32" in info.value.expected and "or 0" in info.value.expected


def test_board_bits_on_a_board_without_converters_warn() -> None:
    cfg = config.load(QUAD, ["board.adc_bits=8"])
    assert any(w.startswith("board.adc_bits = 8 changes nothing") for w in cfg.warnings)
    assert not any("bits" in w for w in config.load(BENCH, ["board.adc_bits=8"]).warnings)
