"""``hil sweep``: one tidy row per run, the same numbers as the run alone, seeds, plots, the
two-process path, an interrupted sweep resumed, and every bad input refused before any run."""

from __future__ import annotations

import json
import signal
import sys
from pathlib import Path
from typing import Any

import pytest

from conftest import QUAD, ROOT, Processes, wait_for
from hil_bridge import cli, config
from hil_bridge.analysis.summary import summarize
from hil_bridge.run.cores import simulate
from hil_bridge.tools import sweep as sw

SMC = QUAD.with_name("quadrotor-smc.toml")
BENCH = QUAD.with_name("quadrotor-pid-ds1104.toml")


def offline(cfg: config.Config, out: Path) -> dict[str, Any]:
    """The summary of ``cfg`` run alone, offline (as ``hil sim`` runs it)."""
    out.mkdir(parents=True)
    simulate(cfg, out)
    return summarize(out, "offline", cfg.run.control_rate_hz, cfg.run.name, cfg.hash)


def rows_of(out: Path) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = sw.load_sweep(out).to_dict("records")
    return rows


def test_a_grid_of_two_configs_gives_one_row_per_run_with_the_numbers_of_the_run_alone(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "s"
    code = cli.main(["sweep", str(QUAD), str(SMC), "--grid", "link.up.delay_s=0,0.1",
                     "--grid", "plant.params.motor_tau_s=0.02,0.03", "--set", "run.duration_s=1.5",
                     "--plot", "metrics.z.itae", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    rows = rows_of(out)
    assert len(rows) == 8 and [r["run"] for r in rows] == list(range(8))
    assert {(Path(r["config"]).name, r["link.up.delay_s"], r["plant.params.motor_tau_s"]) for r in rows} == {
        (c.name, d, t) for c in (QUAD, SMC) for d in (0.0, 0.1) for t in (0.02, 0.03)}
    assert {r["seed"] for r in rows} == {config.load(QUAD).run.seed}
    # a 100 ms measurement delay loses both laws within 1.5 s; none without it
    assert {r["exit_code"] for r in rows if r["link.up.delay_s"] == 0.1} == {6}
    assert {r["exit_code"] for r in rows if r["link.up.delay_s"] == 0.0} == {0}
    assert all(r["exit_reason"].startswith("offline: the plant diverged") for r in rows if r["exit_code"])
    # every scalar of the summary, dotted; the wall clock (different every run) left out
    assert {"metrics.z.itae", "commands.U2.chattering", "chains.up.delay_mean_s"} <= set(rows[0])
    assert not {"wall_s", "realtime_factor"} & set(rows[0])
    # row 3: the PID cascade at delay 0.1 s, tau 0.03 s; the same numbers as that run alone
    r = rows[3]
    point = (Path(r["config"]).name, r["link.up.delay_s"], r["plant.params.motor_tau_s"])
    assert point == (QUAD.name, 0.1, 0.03)
    alone = offline(config.load(QUAD, ["run.duration_s=1.5", "link.up.delay_s=0.1",
                                       "plant.params.motor_tau_s=0.03"]), tmp_path / "alone")
    assert alone["exit"]["code"] == 6
    assert r["metrics.z.itae"] == alone["metrics"]["z"]["itae"]
    assert r["commands.U2.chattering"] == alone["commands"]["U2"]["chattering"]
    # the specification beside the rows; two swept keys: a heat map per config
    spec = json.loads((out / "sweep.json").read_text())
    assert [a["key"] for a in spec["axes"]] == ["link.up.delay_s", "plant.params.motor_tau_s"]
    assert sorted(p.name for p in (out / "plots").iterdir()) == [
        "itae-quadrotor-pid-heatmap.png", "itae-quadrotor-smc-heatmap.png"]
    assert not list((out / "runs").rglob("*.f64"))  # records removed; config and summary kept
    assert (out / "runs" / "00003" / "config.toml").exists()


def test_seeds_are_derived_from_run_seed_and_load_sweep_works_without_pandas(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "s"
    code = cli.main(["sweep", str(QUAD), "--grid", "link.up.jitter_s=0.002:0.004:2", "--seeds", "3",
                     "--set", "run.duration_s=0.5", "--set", "run.seed=40", "--set", "link.up.delay_s=0.003",
                     "--plot", "metrics.x.itae", "--workers", "2", "--out", str(out)])
    assert code == 0
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas now raises ImportError
    rows = sw.load_sweep(out)
    assert isinstance(rows, list) and len(rows) == 6
    assert [(r["link.up.jitter_s"], r["seed"]) for r in rows] == [
        (j, s) for j in (0.002, 0.004) for s in (40, 41, 42)]
    itae = [r["metrics.x.itae"] for r in rows]
    assert isinstance(itae[0], float) and len(set(itae)) == 6  # each seed draws its own jitter
    # one line per config against the one swept key (a band over the seeds)
    assert [p.name for p in (out / "plots").iterdir()] == ["itae-vs-link.up.jitter_s.png"]


def test_points_flown_at_once_give_the_rows_of_the_python_loop_one_by_one(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Over the DS1104 bench (noisy converters, jitter both ways), with two workers the points
    of one config are flown in one compiled call (run_batch); each row is the row of that
    point's ordinary Python loop, bit for bit, diverged runs included."""
    args = ["sweep", str(BENCH), "--grid", "link.up.delay_s=0.0005,0.1", "--seeds", "2",
            "--set", "run.duration_s=1.5", "--plot", "metrics.z.itae"]
    batches: list[int] = []
    real = sw.run_batch

    def counted(tasks: Any) -> Any:
        rows = real(tasks)
        batches.append(len(rows or []))
        return rows

    monkeypatch.setattr(sw, "run_batch", counted)
    assert cli.main([*args, "--workers", "2", "--out", str(tmp_path / "at-once")]) == 0
    assert batches == [4]
    monkeypatch.setenv("HIL_PYTHON_LOOP", "1")
    assert cli.main([*args, "--workers", "1", "--out", str(tmp_path / "python")]) == 0
    at_once = sorted(rows_of(tmp_path / "at-once"), key=lambda r: r["run"])
    python = sorted(rows_of(tmp_path / "python"), key=lambda r: r["run"])
    assert {r["exit_code"] for r in python} == {0, 6}  # some diverged, some did not
    assert [sorted(r) for r in at_once] == [sorted(r) for r in python]
    for a, b in zip(at_once, python):
        assert all(a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]) for k in a)  # NaN: an empty cell


def test_points_flown_at_once_write_their_records_only_when_kept(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Flown at once, a point whose records are not kept is summarised from memory: no record
    rows reach the disk, and each folder ends with the files of the Python loop's (which
    writes them and removes them). With --keep-records the records on disk are the Python
    loop's, bit for bit, and so are the rows."""
    from hil_bridge.core import records
    from hil_bridge.core.records import load_record
    opened: list[str] = []

    def spy(path: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
        if str(path).endswith(".f64") and "w" in mode:
            opened.append(str(path))
        return open(path, mode, *args, **kwargs)

    args = ["sweep", str(BENCH), "--grid", "link.up.delay_s=0.0005,0.1", "--seeds", "2",
            "--set", "run.duration_s=0.5", "--plot", "metrics.z.itae"]
    monkeypatch.setattr(records, "open", spy, raising=False)
    assert cli.main([*args, "--workers", "2", "--out", str(tmp_path / "at-once")]) == 0
    assert opened == []
    assert cli.main([*args, "--workers", "2", "--keep-records", "--out", str(tmp_path / "kept")]) == 0
    assert len(opened) == 8  # 4 runs, 2 records each
    monkeypatch.setenv("HIL_PYTHON_LOOP", "1")
    for name, extra in (("python", []), ("python-kept", ["--keep-records"])):
        assert cli.main([*args, "--workers", "1", *extra, "--out", str(tmp_path / name)]) == 0

    def files(out: Path) -> list[list[str]]:
        return [sorted(f.name for f in d.iterdir()) for d in sorted((out / "runs").iterdir())]

    assert files(tmp_path / "at-once") == files(tmp_path / "python")
    assert files(tmp_path / "kept") == files(tmp_path / "python-kept")
    assert any(f.endswith(".f64") for f in files(tmp_path / "kept")[0])
    for a, b in zip(sorted((tmp_path / "kept" / "runs").iterdir()),
                    sorted((tmp_path / "python-kept" / "runs").iterdir())):
        for rec in ("plant", "controller"):
            ra, rb = load_record(a / rec), load_record(b / rec)
            assert len(ra) > 0 and ra.data.tobytes() == rb.data.tobytes()
    for out in ("at-once", "kept"):
        assert (tmp_path / out / "sweep.csv").read_text() == (tmp_path / "python" / "sweep.csv").read_text()


def test_a_point_the_compiled_loops_cannot_fly_sends_the_batch_to_the_pool(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The points of a batch start flying as they are made; one the pairing cannot fly (here the
    second: duplication) ends the batch, the runs started before it are dropped, and every
    point runs over the pool instead, with the Python loop's rows and files."""
    args = ["sweep", str(QUAD), "--grid", "link.up.duplicate=0.0,0.1,0.0", "--set", "run.duration_s=0.3",
            "--plot", "metrics.z.itae"]
    batches: list[object] = []
    real = sw.run_batch

    def counted(tasks: Any) -> Any:
        rows = real(tasks)
        batches.append(rows)
        return rows

    monkeypatch.setattr(sw, "run_batch", counted)
    assert cli.main([*args, "--workers", "2", "--out", str(tmp_path / "batch")]) == 0
    assert batches == [None]
    monkeypatch.setenv("HIL_PYTHON_LOOP", "1")
    assert cli.main([*args, "--workers", "1", "--out", str(tmp_path / "python")]) == 0
    for out in ("batch", "python"):
        assert [sorted(f.name for f in d.iterdir()) for d in sorted((tmp_path / out / "runs").iterdir())] \
            == [["config.toml", "controller.json", "offline.node.json", "plant.json", "summary.json"]] * 3
    assert (tmp_path / "batch" / "sweep.csv").read_text() == (tmp_path / "python" / "sweep.csv").read_text()
    assert len(set(r["chains.up.duplicated"] for r in rows_of(tmp_path / "python"))) == 2


def test_a_swept_link_value_wins_over_the_bench_and_hil_rows_equal_offline_rows(tmp_path: Path) -> None:
    args = ["sweep", str(QUAD), "--grid", "link.up.delay_s=0.004", "--with-bench", str(BENCH),
            "--set", "run.duration_s=0.5", "--plot", "metrics.z.itae"]
    assert cli.main([*args, "--out", str(tmp_path / "off")]) == 0
    assert cli.main([*args, "--hil", "--out", str(tmp_path / "hil")]) == 0
    (off,), (hil,) = rows_of(tmp_path / "off"), rows_of(tmp_path / "hil")
    resolved = config.load(tmp_path / "off" / "runs" / "00000" / "config.toml")
    assert resolved.link.up.delay_s == 0.004 and resolved.board.profile == "ds1104"
    assert off["setting"] == hil["setting"] == "bench"
    assert "link.rtt.p50_us" in hil and "link.rtt.p50_us" not in off  # two processes, a real link
    same = [k for k in off if k.startswith(("metrics.", "commands.", "chains."))]
    assert len(same) > 40 and all(off[k] == hil[k] or off[k] != off[k] for k in same)  # NaN: empty


def test_mode_realtime_runs_over_two_processes_paced_by_the_clock(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    assert cli.main(["sweep", str(QUAD), "--grid", "link.up.delay_s=0.002", "--mode", "realtime",
                     "--set", "run.duration_s=0.2", "--plot", "metrics.z.itae", "--out", str(out)]) == 0
    rows = rows_of(out)
    assert [r["link.up.delay_s"] for r in rows] == [0.002]
    assert all("link.lateness.p50_us" in r for r in rows)  # measured only in real time
    summary = json.loads((out / "runs" / "00000" / "summary.json").read_text())
    assert summary["mode"] == "realtime"


def test_an_interrupted_sweep_keeps_its_rows_and_resume_runs_only_the_missing_ones(
        tmp_path: Path, procs: Processes) -> None:
    out = tmp_path / "s"
    p = procs.start("sweep", str(QUAD), "--grid", "link.up.delay_s=0:0.02:8", "--set", "run.duration_s=2",
                    "--plot", "metrics.z.itae", "--workers", "1", "--out", str(out))
    journal = out / sw.JOURNAL_FILE
    wait_for(lambda: journal.exists() and journal.read_text().count("\n") >= 2, 120, "two finished runs")
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "interrupted" in err and f"--resume {out}" in err
    kept = rows_of(out)
    assert 2 <= len(kept) < 8
    before = {r["run"]: (out / "runs" / f"{r['run']:05d}" / "summary.json").stat().st_mtime_ns for r in kept}
    assert cli.main(["sweep", "--resume", str(out)]) == 0
    rows = rows_of(out)
    assert [r["run"] for r in rows] == list(range(8))
    assert sorted(r["link.up.delay_s"] for r in rows) == pytest.approx([0.02 * i / 7 for i in range(8)])
    after = {r: (out / "runs" / f"{r:05d}" / "summary.json").stat().st_mtime_ns for r in before}
    assert after == before  # the finished runs were not run again
    for r in kept:  # and their rows are as they were
        assert next(x for x in rows if x["run"] == r["run"])["metrics.z.itae"] == r["metrics.z.itae"]


def test_a_fault_of_the_bench_in_one_run_is_a_row_not_the_end_of_the_sweep(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object, **kwargs: object) -> None:
        raise RuntimeError("summary unavailable")

    monkeypatch.setattr(sw, "summarize", broken)
    out = tmp_path / "s"
    assert cli.main(["sweep", str(QUAD), "--grid", "link.up.delay_s=0,0.001", "--set", "run.duration_s=0.1",
                     "--workers", "1", "--plot", "metrics.z.itae", "--out", str(out)]) == 0
    rows = rows_of(out)
    assert [r["exit_code"] for r in rows] == [1, 1]
    assert rows[0]["exit_reason"] == "internal error: RuntimeError: summary unavailable"


@pytest.mark.parametrize(("args", "named"), [
    (["--grid", "plant.params.no_such_key=1,2"], "plant.params.no_such_key: unknown key"),
    (["--grid", "link.up.delay_s=0,fast"], "link.up.delay_s: expected a number, got 'fast'"),
    (["--grid", "run.control_rate_hz=1000,1500.5"], "run.control_rate_hz: expected an integer"),
    (["--grid", "link.up.loss_p=0.5,1.5"], "link.up.loss_p: expected a value <= 1.0, got 1.5"),
    (["--grid", "link.up.delay_s="], "link.up.delay_s: expected at least one value: an empty grid"),
    (["--grid", "link.up.delay_s=0:1:0"], "an empty grid"),
    (["--grid", "link.up=1,2"], "link.up: expected the dotted key of a value; this is a table"),
    ([], "--grid: expected at least one --grid"),
    (["--grid", "link.up.delay_s=0,0.01", "--plot", "metrics.q.itae"], "--plot: expected a metric"),
    (["--grid", "link.up.delay_s=0,0.01", "--seeds", "0"], "--seeds: expected at least 1"),
])
def test_bad_input_exits_2_naming_the_problem_before_any_run(
        args: list[str], named: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "s"
    assert cli.main(["sweep", str(QUAD), *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err
    assert not out.exists()  # nothing ran


def test_resume_refuses_a_folder_without_a_sweep_and_a_config_changed_since(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["sweep", "--resume", str(tmp_path)]) == 2
    assert "--resume: expected the folder of a sweep" in capsys.readouterr().err
    mine = tmp_path / "mine.toml"
    mine.write_text(QUAD.read_text())
    out = tmp_path / "s"
    assert cli.main(["sweep", str(mine), "--grid", "link.up.delay_s=0", "--set", "run.duration_s=0.2",
                     "--plot", "metrics.z.itae", "--out", str(out)]) == 0
    mine.write_text(QUAD.read_text().replace("mass_kg = 0.486", "mass_kg = 0.5"))
    capsys.readouterr()
    assert cli.main(["sweep", "--resume", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{mine}: --resume: expected the config the sweep began with" in err


def test_the_package_import_stays_light() -> None:
    """``hil_bridge.load_sweep`` is found lazily: importing the package loads no tool."""
    import subprocess
    code = ("import sys, hil_bridge; assert 'hil_bridge.tools.sweep' not in sys.modules; "
            "f = hil_bridge.load_sweep; assert 'hil_bridge.tools.sweep' in sys.modules; print(f.__name__)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "load_sweep", done.stderr
