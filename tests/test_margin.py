"""``hil margin``: margins whose answer is checked by runs of their own (the delay at which the
PID cascade diverges; the smallest roll damping it survives), a metric criterion against the
nominal run, seeds and a quantile, ``hil table --margins``, and bad input refused before any run."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from conftest import QUAD
from hil_bridge import cli, config
from hil_bridge.analysis.summary import summarize
from hil_bridge.run.cores import simulate

SHORT = "run.duration_s=1.5"


def offline(tmp: Path, name: str, *overrides: str) -> dict[str, Any]:
    cfg = config.load(QUAD, [SHORT, *overrides])
    out = tmp / name
    out.mkdir()
    simulate(cfg, out)
    return summarize(out, "offline", cfg.run.control_rate_hz, cfg.run.name, cfg.hash)


def margin(tmp: Path, capsys: pytest.CaptureFixture[str], *args: str) -> tuple[dict[str, Any], str]:
    out = tmp / "m"
    tmp.mkdir(exist_ok=True)
    code = cli.main(["margin", str(QUAD), "--set", SHORT, *args, "--out", str(out)])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    search: dict[str, Any] = json.loads((out / "margin.json").read_text())["searches"][0]
    return search, printed.out


def test_the_delay_at_which_the_cascade_diverges_is_bracketed_by_two_runs_that_say_so(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    s, printed = margin(tmp_path, capsys, "--key", "link.up.delay_s", "--range", "0:0.1", "--tol", "0.002")
    high = s["result"]["high"]
    lo, hi = high["bracket"]
    assert high["margin"] == lo and 0 < hi - lo <= 0.002 and high["within_range"]
    assert "low" not in s["result"]  # the range starts at the nominal value: one side only
    assert offline(tmp_path, "pass", f"link.up.delay_s={lo!r}")["exit"]["code"] == 0
    assert offline(tmp_path, "fail", f"link.up.delay_s={hi!r}")["exit"]["code"] == 6
    # it printed the margin, its bracket and the runs it took, and wrote every run
    assert f"largest tolerated {lo:.6g} (bracket [{lo:.6g}, {hi:.6g}])" in printed
    assert f"; {len(s['runs'])} runs in" in printed and s["result"]["runs"] == len(s["runs"])
    assert {r["value"] for r in s["runs"]} >= {0.0, 0.1, lo, hi}
    assert all(r["pass"] == (r["exit_code"] == 0) for r in s["runs"])


def test_a_criterion_met_over_the_whole_range_says_so(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    s, printed = margin(tmp_path, capsys, "--key", "link.up.delay_s", "--range", "0:0.02")
    assert s["result"]["high"] == {"margin": 0.02, "bracket": None, "within_range": False}
    assert [(r["value"], r["pass"]) for r in s["runs"]] == [(0.0, True), (0.02, True)]
    assert "tolerated over the whole range (largest tried: 0.02; the margin is >= it); 2 runs" in printed


def test_where_less_is_worse_the_smallest_passing_value(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    """Roll damping: the cascade (kd 24) flies with much less, not with none."""
    s, printed = margin(tmp_path, capsys, "--key", "controller.params.phi.kd", "--range", "0:24",
                        "--tol", "0.1")
    low = s["result"]["low"]
    lo, hi = low["bracket"]
    assert low["margin"] == hi and 0 < hi - lo <= 0.1 and "high" not in s["result"]
    assert "smallest tolerated" in printed
    assert offline(tmp_path, "pass", f"controller.params.phi.kd={hi!r}")["exit"]["code"] == 0
    assert offline(tmp_path, "fail", f"controller.params.phi.kd={lo!r}")["exit"]["code"] == 6


def test_a_metric_criterion_against_the_nominal_run(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    s, _ = margin(tmp_path, capsys, "--key", "link.up.delay_s", "--range", "0:0.05",
                  "--criterion", "metrics.z.max_abs_error<=2*nominal", "--tol", "0.002")
    nominal = offline(tmp_path, "nominal")["metrics"]["z"]["max_abs_error"]
    lo, hi = s["result"]["high"]["bracket"]
    at_lo = offline(tmp_path, "lo", f"link.up.delay_s={lo!r}")
    at_hi = offline(tmp_path, "hi", f"link.up.delay_s={hi!r}")
    assert at_lo["exit"]["code"] == 0 and at_lo["metrics"]["z"]["max_abs_error"] <= 2 * nominal
    assert at_hi["exit"]["code"] != 0 or at_hi["metrics"]["z"]["max_abs_error"] > 2 * nominal
    assert hi - lo <= 0.002


def test_random_impairments_fail_when_the_failing_fraction_reaches_the_quantile(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Uniform jitter on a 20 ms delay: of seeds 1-4, one diverges at 50 ms and all at 55 ms (a
    sweep over these seeds shows it), so with a quantile of 1/2 the margin is at least 50 ms."""
    s, _ = margin(tmp_path, capsys, "--key", "link.up.jitter_s", "--range", "0.04:0.06",
                  "--set", "link.up.delay_s=0.02", "--set", "link.up.jitter_s=0.04",
                  "--seeds", "4", "--quantile", "0.5", "--tol", "0.002")
    by_value: dict[float, list[dict[str, Any]]] = {}
    for r in s["runs"]:
        by_value.setdefault(r["value"], []).append(r)
    assert all(sorted(x["seed"] for x in v) == [1, 2, 3, 4] for v in by_value.values())

    def failing(value: float) -> float:
        return sum(not r["pass"] for r in by_value[value]) / 4

    lo, hi = s["result"]["high"]["bracket"]
    assert failing(lo) < 0.5 <= failing(hi) and hi - lo <= 0.002
    assert lo >= 0.05  # where one seed in four already fails


def test_hil_table_adds_the_tolerated_values_as_columns(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["table", str(QUAD), "--set", SHORT, "--margins", "link.up.delay_s=0:0.1",
                     "--out", str(tmp_path / "t")]) == 0
    table = (tmp_path / "t" / "table.csv").read_text().splitlines()
    column = table[0].split(",").index("margin link.up.delay_s")
    values = {line.split(",")[column] for line in table[1:]}
    s, _ = margin(tmp_path, capsys, "--key", "link.up.delay_s", "--range", "0:0.1")
    assert values == {repr(s["result"]["high"]["margin"])}  # one per config, on each of its rows


def test_a_plugin_metric_the_summary_lacks_is_refused_after_the_nominal_run_alone(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The filter's ``power`` section comes from its plant's own summary hook: only a run tells
    its names, so the nominal run tells, and nothing else runs."""
    out = tmp_path / "m"
    assert cli.main(["margin", str(QUAD.with_name("sapf-sc.toml")), "--key", "link.up.delay_s",
                     "--range", "0:0.001", "--criterion", "power.no_such_thd<=5",
                     "--set", "run.duration_s=0.25", "--out", str(out)]) == 2
    assert "--criterion: expected a metric of this config's summary; the nominal run's has no " \
           "'power.no_such_thd'" in capsys.readouterr().err
    assert len(list((out / "runs").iterdir())) == 1


def test_linear_puts_the_linear_prediction_beside_the_nonlinear_margin(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The same numbers as ``hil linear`` (analysis.linear.linear_margins): the delay margin on top
    of the config's command delay; the nonlinear search runs as without --linear."""
    from hil_bridge.analysis.linear import linear_margins
    lm = linear_margins(config.load(QUAD, [SHORT]))
    s, printed = margin(tmp_path, capsys, "--key", "link.down.delay_s", "--range", "0:0.1", "--tol", "0.004",
                       "--linear")
    linear = s["result"]["linear"]
    assert linear["value"] == 0.0 + lm.delay_margin_s and linear["delay_margin_s"] == lm.delay_margin_s
    assert linear["jitter_margin_s"] == lm.jitter_margin_s > 0
    assert f"linear prediction: link.down.delay_s tolerated up to {lm.delay_margin_s:.6g}" in printed
    assert s["result"]["high"]["within_range"]  # the nonlinear margin, found as ever
    s, printed = margin(tmp_path / "j", capsys, "--key", "link.up.jitter_s", "--range", "0:0.002", "--linear")
    assert s["result"]["linear"]["value"] == pytest.approx(lm.jitter_margin_s)  # delay 0: spread [0, J]
    assert "linear prediction: link.up.jitter_s tolerated up to" in printed


def test_linear_refuses_the_filter_which_cannot_be_linearised(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "m"
    assert cli.main(["margin", str(QUAD.with_name("sapf-sc.toml")), "--key", "link.up.delay_s",
                     "--range", "0:0.001", "--linear", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "sapf-sc.toml: --linear: expected a loop that can be linearised" in err and "Traceback" not in err
    assert not out.exists()  # refused before any run


@pytest.mark.parametrize(("args", "named"), [
    (["--key", "controller.params.phi.kd", "--range", "0:24", "--linear"],
     "--linear: expected one of link.up.delay_s, link.down.delay_s, link.up.jitter_s, link.down.jitter_s"),
    (["--key", "link.up.jitter_s", "--range", "0:0.1", "--set", 'link.up.jitter_dist="normal"', "--linear"],
     '--linear: expected link.up.jitter_dist = "uniform"'),
    (["--key", "link.up.no_such_delay", "--range", "0:1"], "link.up.no_such_delay: expected the dotted key"),
    (["--key", "link.up.jitter_dist"], "expected a numeric value to search, but it is 'uniform'"),
    (["--key", "link.up.loss_p", "--range", "0:2"], "link.up.loss_p: expected a value <= 1.0, got 2.0"),
    (["--key", "link.up.delay_s", "--range", "0:1:2"], "--range: expected LO:HI"),
    (["--key", "link.up.delay_s", "--range", "0.1:0.2"], "expected LO <= nominal <= HI"),
    (["--key", "link.up.delay_s"], "--range: expected LO:HI: link.up.delay_s is 0"),
    (["--key", "link.up.delay_s", "--range", "0:0.1", "--criterion", "metrics.q.itae<=2*nominal"],
     "--criterion: expected a metric of this config's summary"),
    (["--key", "link.up.delay_s", "--range", "0:0.1", "--criterion", "itae small"], "--criterion: expected"),
    (["--key", "link.up.delay_s", "--range", "0:0.1", "--quantile", "0"], "--quantile: expected 0 < Q"),
])
def test_bad_input_exits_2_naming_the_problem_before_any_run(
        args: list[str], named: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "m"
    assert cli.main(["margin", str(QUAD), *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err
    assert not out.exists()
