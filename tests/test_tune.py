"""The tuner: PSO on standard test functions, reproducibility, input checks, a real tuning."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from conftest import CONFIGS, hil
from hil_bridge import config
from hil_bridge.core.errors import ConfigError
from hil_bridge.tools.tune import DIVERGED_COST, SwarmEvaluator, pso, run_cost

SC = CONFIGS / "quadrotor-sc.toml"


def sphere(x: np.ndarray) -> np.ndarray:
    return np.sum(x**2, axis=1)


def rosenbrock(x: np.ndarray) -> np.ndarray:
    return 100.0 * (x[:, 1] - x[:, 0] ** 2) ** 2 + (1.0 - x[:, 0]) ** 2


@pytest.mark.parametrize("constriction", [False, True])
def test_pso_finds_the_minimum_of_the_sphere(constriction: bool) -> None:
    r = pso(sphere, [-5.0] * 4, [5.0] * 4, 20, 100, np.random.default_rng(1), constriction=constriction)
    assert np.abs(r.best_x).max() < 1e-3 and r.best_cost < 1e-6
    assert r.history == sorted(r.history, reverse=True)  # the best never gets worse
    assert r.evaluations == 20 * 101


def test_pso_finds_the_rosenbrock_valley_floor() -> None:
    """Rosenbrock in 2-D: the minimum (1, 1) lies in a long curved valley; within 1e-2."""
    r = pso(rosenbrock, [-2.0, -1.0], [2.0, 3.0], 30, 200, np.random.default_rng(2))
    assert r.best_x == pytest.approx([1.0, 1.0], abs=1e-2)


def test_pso_is_reproducible_with_a_seed_and_differs_without_it() -> None:
    a = pso(rosenbrock, [-2.0, -1.0], [2.0, 3.0], 10, 20, np.random.default_rng(7))
    b = pso(rosenbrock, [-2.0, -1.0], [2.0, 3.0], 10, 20, np.random.default_rng(7))
    c = pso(rosenbrock, [-2.0, -1.0], [2.0, 3.0], 10, 20, np.random.default_rng(8))
    assert np.array_equal(a.best_x, b.best_x) and a.history == b.history
    assert not np.array_equal(a.best_x, c.best_x)


def test_pso_stays_inside_its_bounds() -> None:
    seen: list[np.ndarray] = []

    def cost(x: np.ndarray) -> np.ndarray:
        seen.append(x.copy())
        return -x[:, 0]  # pushes against the upper bound

    pso(cost, [0.0, 0.0], [1.0, 2.0], 8, 30, np.random.default_rng(3))
    allx = np.concatenate(seen)
    assert allx.min() >= 0.0 and allx[:, 0].max() <= 1.0 and allx[:, 1].max() <= 2.0
    assert allx[:, 0].max() == 1.0


BAD = {
    "min > max": ('tune.variables={"controller.params.x.t_s" = [2.0, 0.1]}', "min < max"),
    "no such key": ('tune.variables={"controller.params.x.tau_s" = [0.1, 2.0]}', "names none"),
    "not numeric": ('tune.variables={"controller.law" = [0.1, 2.0]}', "numeric config value"),
    "unknown cost": ('tune.cost="itse"', "itae, ise, iae"),
    "integer key": ('tune.variables={"plant.rate_hz" = [1000.0, 2000.0]}', "plant.rate_hz is an integer"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_tuner_input_is_refused_before_any_run(case: str) -> None:
    override, fragment = BAD[case]
    with pytest.raises(ConfigError) as info:
        config.load(SC, [override])
    assert fragment in info.value.expected and info.value.key.startswith("tune.")


def test_an_integer_tuning_variable_is_refused_at_load_naming_it() -> None:
    """The tuner writes its variables back as floats: an integer key would pass the check and
    fail at the first evaluation ("expected an integer, got 2000.0"); it is refused up front."""
    r = hil("check", str(SC), "--set", 'tune.variables={"plant.rate_hz" = [1000.0, 2000.0]}')
    assert r.returncode == 2 and 'tune.variables."plant.rate_hz"' in r.stderr and "integer" in r.stderr
    assert "Traceback" not in r.stderr


def test_hil_tune_without_variables_is_refused() -> None:
    r = hil("tune", str(CONFIGS / "quadrotor-pid.toml"))
    assert r.returncode == 2 and "tune.variables" in r.stderr


def test_a_tuned_sc_flies_the_helix_with_smaller_itae(tmp_path: Path) -> None:
    """A small PSO (6 particles, 4 iterations) over the position loops' (lambda, T) on a 5 s
    helix: the tuned config's ITAE is below the untuned one's, and the written config holds it."""
    cfg_path = tmp_path / "sc.toml"
    text = SC.read_text().replace("duration_s = 20.0", "duration_s = 5.0")
    head, _, _ = text.partition("[tune]")  # the shipped [tune] tunes all six loops: too long here
    cfg_path.write_text(head + """[tune]
particles = 6
iterations = 4
seed = 3

[tune.variables]
"controller.params.x.lambda_1_s" = [0.5, 6.0]
"controller.params.x.t_s" = [0.05, 2.0]
"controller.params.y.lambda_1_s" = [0.5, 6.0]
"controller.params.y.t_s" = [0.05, 2.0]
""")
    r = hil("tune", str(cfg_path))
    assert r.returncode == 0, r.stderr
    tuned = tmp_path / "sc-tuned.toml"
    before = run_cost(config.load(cfg_path), config.load(cfg_path).tune)
    after = run_cost(config.load(tuned), config.load(tuned).tune)
    assert after < before
    best = float(re.search(r"best cost ([0-9.e+-]+)", r.stdout).group(1))  # type: ignore[union-attr]
    assert after == pytest.approx(best, rel=1e-5)
    history = np.loadtxt(tmp_path / "sc-tuned-history.csv", delimiter=",", skiprows=1)
    assert history.shape == (5, 2) and history[-1, 1] == pytest.approx(after, rel=1e-5)
    de = hil("tune", str(cfg_path), "--method", "de", "--set", "tune.iterations=2")
    assert de.returncode == 0, de.stderr


def test_hil_table_compares_laws_offline_and_over_the_bench(tmp_path: Path) -> None:
    import csv
    out = tmp_path / "table"
    configs = [str(CONFIGS / f"quadrotor-{law}.toml") for law in ("pid", "smc", "sc")]
    r = hil("table", *configs, "--with-bench", str(CONFIGS / "quadrotor-pid-ds1104.toml"),
            "--set", "run.duration_s=2.0", "--out", str(out))
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(out / "table.csv")))
    assert len(rows) == 3 * 2 * 4  # configs x (ideal, bench) x axes
    chat = {(row["config"], row["setting"]): float(row["chattering"]) for row in rows}
    # Sign-switching SMC chatters: its commands vary far more than SC's, ideal or over the bench.
    assert chat[("quadrotor-smc", "ideal")] > 10 * chat[("quadrotor-sc", "ideal")]
    # The bench's quantisation noise shows in every law's commands.
    assert all(chat[(c, "bench")] > chat[(c, "ideal")] for c in ("quadrotor-pid", "quadrotor-sc"))
    md = (out / "table.md").read_text()
    assert md.startswith("| config | setting | axis |") and "rise_time_s" not in md  # empty on a helix
    ranks = [line for line in r.stdout.splitlines() if "lowest ITAE" in line]
    assert len(ranks) == 2 and ranks[0].startswith("ideal: lowest ITAE x quadrotor-")
    assert "least chattering quadrotor-" in ranks[1]
    assert (out / "errors-overlay.png").stat().st_size > 10_000


def test_an_interrupted_tuning_keeps_its_best_result(tmp_path: Path, procs: object) -> None:
    import signal

    from conftest import wait_for
    cfg_path = tmp_path / "sc.toml"
    cfg_path.write_text(SC.read_text())
    tuned = tmp_path / "sc-tuned.toml"
    p = procs.start("tune", str(cfg_path), "--set", "tune.iterations=1000",  # type: ignore[attr-defined]
                    "--set", "tune.duration_s=2.0")
    history = tmp_path / "sc-tuned-history.csv"
    wait_for(lambda: history.exists() and len(history.read_text().splitlines()) >= 3, 120, "two iterations")
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130 and "the best result so far is in" in err  # stopped, not run to the end
    best = config.load(tuned)  # a whole, loadable config
    assert best.controller.parts["params"].x.lambda_1_s > 0


def test_hil_table_over_two_processes(tmp_path: Path) -> None:
    import csv
    out = tmp_path / "table"
    r = hil("table", str(CONFIGS / "quadrotor-pid.toml"), str(CONFIGS / "quadrotor-sc.toml"), "--hil",
            "--set", "run.duration_s=1.0", "--out", str(out))
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(out / "table.csv")))
    assert {row["exit"] for row in rows} == {"0"} and len(rows) == 8
    assert (out / "quadrotor-pid-ideal" / "plant.node.json").exists()  # it did run two nodes


SWARM_CASES = {
    # law config, decision variables, positions; PID's second particle has a 0.15 s motor lag,
    # which destabilises its attitude loops (see test_e2e): that flight diverges.
    "pid": ("quadrotor-pid.toml",
            {"controller.params.x.kp": [1.0, 4.0], "plant.params.motor_tau_s": [0.01, 0.2]},
            [[2.25, 0.02], [2.0, 0.15], [3.5, 0.03]]),
    "sc": ("quadrotor-sc.toml",
           {"controller.params.x.lambda_1_s": [0.3, 5.0], "controller.params.phi.t_s": [0.03, 0.5]},
           [[1.5, 0.08], [4.0, 0.05], [0.5, 0.3]]),
    "sc-ds1104": ("quadrotor-sc-ds1104.toml",  # over the DS1104 bench: converters, noise, jitter
                  {"controller.params.x.lambda_1_s": [0.3, 5.0], "controller.params.phi.t_s": [0.03, 0.5]},
                  [[1.5, 0.08], [4.0, 0.05], [0.5, 0.3]]),
    "smc": ("quadrotor-smc.toml",
            {"controller.params.x.k": [0.0, 1.0], "controller.vehicle.mass_kg": [0.3, 0.7]},
            [[0.2, 0.486], [0.0, 0.6], [0.8, 0.4]]),
}


def _swarm_config(name: str, duration: float,
                  extra: list[str] | None = None) -> tuple[config.Config, np.ndarray]:
    path, variables, xs = SWARM_CASES[name]
    table = ", ".join(f'"{k}" = {v}' for k, v in variables.items())
    cfg = config.load(CONFIGS / path, [f"run.duration_s={duration}", "tune.duration_s=0.0",
                                       f"tune.variables={{{table}}}", "tune.chattering_weight=1.0",
                                       *(extra or [])])
    return cfg, np.array(xs)


@pytest.mark.parametrize("name", sorted(SWARM_CASES))
def test_a_swarm_flown_at_once_costs_what_its_runs_cost_one_by_one(name: str,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled swarm kernel flies each particle as the offline Python loop does: the same
    costs, bit for bit, including a particle whose flight diverges."""
    cfg, xs = _swarm_config(name, 20.0 if name == "pid" else 3.0)
    batched = SwarmEvaluator(cfg, 2)
    at_once = batched(xs)
    monkeypatch.setenv("HIL_PYTHON_LOOP", "1")  # one by one through the cores, not a compiled lane
    one_by_one = SwarmEvaluator(cfg, 1, batched=False)(xs)
    assert batched.batched_evaluations == len(xs)
    assert at_once.tolist() == one_by_one.tolist()
    assert (at_once == DIVERGED_COST).tolist() == [False, name == "pid", False]
    assert len(set(at_once.tolist())) == 3  # the positions did reach the runs


def test_a_swarm_over_a_bench_the_kernel_does_not_cover_is_flown_by_the_ordinary_loop() -> None:
    """A duplicating link is not in the kernel's plan (hil_bridge.board.plan): such a swarm falls
    back to the offline loop (here in this process) and still costs each particle what run_cost
    says."""
    cfg, xs = _swarm_config("sc", 1.0, ["link.down.delay_s=0.002", "link.down.duplicate=0.1"])
    evaluator = SwarmEvaluator(cfg, 1)
    costs = evaluator(xs[:2])
    assert evaluator.batched_evaluations == 0
    from hil_bridge.tools.tune import with_values
    expected = [run_cost(c, c.tune) for c in (with_values(dict(cfg.resolved), list(cfg.tune.variables),
                                                          list(x), cfg.source) for x in xs[:2])]
    assert costs.tolist() == expected


def test_the_swarm_flies_what_the_offline_records_hold(tmp_path: Path) -> None:
    """One record layout for every loop: the swarm kernel's states, references and commands are
    the offline run's record columns of those groups, bit for bit."""
    from hil_bridge.core.records import controller_layout, load_record, plant_layout
    from hil_bridge.run.cores import simulate
    from pairings.quadrotor import simulate_swarm
    cfg = config.load(CONFIGS / "quadrotor-pid-step.toml", ["run.duration_s=1.0"])
    simulate(cfg, tmp_path)
    plant, ctrl = load_record(tmp_path / "plant").data, load_record(tmp_path / "controller").data
    p, c = plant_layout(cfg.plant.cls), controller_layout(cfg.controller.cls)
    flight = simulate_swarm([cfg])
    assert flight is not None and not flight.diverged[0]
    assert np.array_equal(flight.states[0], plant[:, p.span("state")])
    assert np.array_equal(flight.references[0], ctrl[:, c.span("references")])
    assert np.array_equal(flight.commands[0], ctrl[:, c.span("outputs")])
    assert config.record_columns(cfg.plant.cls, cfg.controller.cls) == plant.shape[1] + ctrl.shape[1]
