"""The quadrotor's compiled loops over a bench (pairings.quadrotor, hil_bridge.board.plan): for
every impairment they claim, one run (``hil sim``'s lane) and a swarm record what the ordinary
Python loop records, bit for bit, chain statistics included; what they do not claim falls back."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import CONFIGS
from hil_bridge import config
from hil_bridge.analysis.summary import summarize
from hil_bridge.core.records import controller_layout, load_record, plant_layout
from hil_bridge.run.cores import ControllerCore, PlantCore, simulate
from hil_bridge.run.offline import PythonLoop, offline_loop

DS1104 = CONFIGS / "quadrotor-pid-ds1104.toml"
PID = CONFIGS / "quadrotor-pid.toml"
SC_DS1104 = CONFIGS / "quadrotor-sc-ds1104.toml"
NO_LINK = [f"link.{d}.{k}=0.0" for d in ("up", "down") for k in ("delay_s", "jitter_s")]

CASES: dict[str, tuple[Path, list[str]]] = {
    # the DS1104 bench as shipped: noisy 16- and 12-bit ADCs, DACs, uniform jitter both ways
    "ds1104": (DS1104, []),
    "ds1104-sc": (SC_DS1104, []),
    "converters-only": (DS1104, NO_LINK),
    "constant-delay": (PID, ["link.up.delay_s=0.0032", "link.down.delay_s=0.0015"]),
    "delay-over-sub-steps": (DS1104, ["link.up.jitter_s=0.0", "link.down.jitter_s=0.0",
                                      "link.down.delay_s=0.00137"]),
    "uniform-jitter": (PID, ["link.up.delay_s=0.002", "link.up.jitter_s=0.0015",
                             "link.down.delay_s=0.001", "link.down.jitter_s=0.001"]),
    "normal-jitter": (DS1104, ['link.up.jitter_dist="normal"', 'link.down.jitter_dist="normal"',
                               "link.up.jitter_correlation=0.6"]),
    "random-loss": (DS1104, ["link.up.jitter_s=0.0", 'link.up.loss="random"', "link.up.loss_p=0.3",
                             "link.down.jitter_s=0.0", 'link.down.loss="random"', "link.down.loss_p=0.2",
                             'link.down.on_missing="safe"']),
    "gilbert-elliott": (PID, ['link.up.loss="gilbert-elliott"', "link.up.ge_p=0.05", "link.up.ge_r=0.3",
                              "link.up.ge_loss_bad=0.9", "link.up.ge_loss_good=0.01",
                              'link.up.on_missing="safe"']),
    "markov4": (DS1104, ["link.down.jitter_s=0.0", 'link.down.loss="markov4"', "link.down.p13=0.05",
                         "link.down.p14=0.02", "link.down.p23=0.1", "link.down.p31=0.3",
                         "link.down.p32=0.2"]),
    "saturating": (DS1104, ["command.signals.U1.volts_per_unit=2.5",
                            "measure.signals.phi.volts_per_unit=150.0"]),
    "diverging": (PID, ["link.up.delay_s=0.09", "controller.params.phi.kp=60.0"]),
}


def _run(path: Path, overrides: list[str], out: Path, python_loop: bool,
         monkeypatch: pytest.MonkeyPatch) -> type:
    """Simulate into ``out``; returns the class of the loop that flew it."""
    monkeypatch.setenv("HIL_PYTHON_LOOP", "1" if python_loop else "0")
    cfg = config.load(path, ["run.duration_s=1.0", *overrides])
    flown = type(offline_loop(PlantCore(cfg), ControllerCore(cfg)))
    simulate(cfg, out)
    return flown


def _records(run: Path) -> tuple[np.ndarray, np.ndarray, dict[str, object]]:
    node = json.loads((run / "offline.node.json").read_text())
    node.pop("wall_s")
    return load_record(run / "plant").data, load_record(run / "controller").data, node


def _summary(run: Path, cfg: config.Config) -> str:
    """The run's summary as ``hil sim`` writes it, without the wall clock."""
    s = summarize(run, "offline", cfg.run.control_rate_hz, cfg.run.name, cfg.hash)
    return json.dumps({k: v for k, v in s.items() if k not in ("wall_s", "realtime_factor")}, sort_keys=True)


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_lane_records_what_the_python_loop_records(case: str, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    path, overrides = CASES[case]
    assert _run(path, overrides, tmp_path / "python", True, monkeypatch) is PythonLoop
    lane = _run(path, overrides, tmp_path / "lane", False, monkeypatch)
    assert lane.__name__ == "Lane"  # the compiled loop did fly it
    plant_a, ctrl_a, node_a = _records(tmp_path / "python")
    plant_b, ctrl_b, node_b = _records(tmp_path / "lane")
    assert plant_a.shape == plant_b.shape and ctrl_a.shape == ctrl_b.shape
    assert np.array_equal(plant_a, plant_b, equal_nan=True)
    assert np.array_equal(ctrl_a, ctrl_b, equal_nan=True)
    assert node_a == node_b  # exit, ticks and every chain statistic
    cfg = config.load(path, ["run.duration_s=1.0", *overrides])
    assert _summary(tmp_path / "python", cfg) == _summary(tmp_path / "lane", cfg)
    chains = node_a["chains"]
    assert isinstance(chains, dict)
    if case == "diverging":
        assert node_a["exit_code"] != 0 and len(plant_a) < 1000
    if case == "saturating":
        assert chains["controller_adc_saturations"] > 0 and chains["controller_output_saturations"] > 0
    if "loss" in case or case in ("gilbert-elliott", "markov4"):
        assert chains["up"]["lost"] + chains["down"]["lost"] > 0


@pytest.mark.parametrize("case", ["ds1104", "normal-jitter", "random-loss", "markov4", "diverging"])
def test_a_swarm_flies_what_the_python_loop_records(case: str, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """Three seeds of one bench flown at once (prange) give each seed's ordinary records."""
    from pairings.quadrotor import simulate_swarm
    path, overrides = CASES[case]
    cfgs = [config.load(path, ["run.duration_s=1.0", *overrides, f"run.seed={s}"]) for s in (1, 2, 3)]
    flight = simulate_swarm(cfgs)
    assert flight is not None
    for i, cfg in enumerate(cfgs):
        _run(path, [*overrides, f"run.seed={cfg.run.seed}"], tmp_path / str(i), True, monkeypatch)
        plant, ctrl, node = _records(tmp_path / str(i))
        p, c = plant_layout(cfg.plant.cls), controller_layout(cfg.controller.cls)
        assert bool(flight.diverged[i]) == (node["exit_code"] != 0)
        n = len(plant)
        assert np.array_equal(flight.states[i, :n], plant[:, p.span("state")])
        assert np.array_equal(flight.commands[i, :len(ctrl)], ctrl[:, c.span("outputs")])
        assert np.array_equal(flight.references[i, :len(ctrl)], ctrl[:, c.span("references")])
    if case != "diverging":  # the seeds did reach the draws
        assert not np.array_equal(flight.states[0], flight.states[1])


@pytest.mark.parametrize("overrides", [
    ["link.up.duplicate=0.1"],
    ["link.down.reorder=true"],
    ['link.up.jitter_dist="pareto"'],
    ['link.up.loss="random"', "link.up.loss_p=0.1"],  # loss with jitter: the jitter's draws follow it
    ["measure.signals.x.noise_std=0.01"],
    ['command.signals.U1.output="esc"'],
    ['faults=[{kind = "link", direction = "up", start_tick = 20, end_tick = 40}]'],
    ['faults=[{kind = "motor", motor = 2, efficiency = 0.6, start_s = 0.02, end_s = 0.05}]'],
])
def test_a_bench_the_plan_does_not_cover_is_flown_by_the_python_loop(overrides: list[str]) -> None:
    from pairings.quadrotor import simulate_swarm
    cfg = config.load(DS1104, ["run.duration_s=0.1", *overrides])
    assert type(offline_loop(PlantCore(cfg), ControllerCore(cfg))) is PythonLoop
    assert simulate_swarm([cfg]) is None
