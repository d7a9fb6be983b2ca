"""The summary streams its records: the same numbers as the whole-array metrics, read in blocks."""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil_bridge.analysis import metrics, summary
from hil_bridge.core import records
from hil_bridge.core.records import load_record
from tests.conftest import QUAD, hil


def _blocks(n: int, rng: np.random.Generator) -> list[slice]:
    cuts = np.sort(rng.choice(np.arange(1, n), size=min(n - 1, int(rng.integers(0, 12))), replace=False))
    edges = [0, *cuts.tolist(), n]
    return [slice(a, b) for a, b in itertools.pairwise(edges)]


@pytest.mark.parametrize("seed", range(40))
def test_block_metrics_equal_the_whole_array_ones(seed: int) -> None:
    """Tracking (step metrics included) and effort: bit-equal in one block, equal to float
    rounding in any split (the step at a block edge too)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 400))
    t = np.arange(n) * 1e-3
    ref = np.where(np.arange(n) >= int(rng.integers(1, n)), 1.5, 0.0) if seed % 2 else np.sin(10 * t)
    y = ref * (1 - np.exp(-t / 0.05)) + 0.01 * rng.standard_normal(n)
    whole_t, whole_e = metrics.tracking(t, ref, y), metrics.effort(t, y)
    for split in ([slice(0, n)], _blocks(n, rng)):
        tr, ef = metrics.Tracking(n), metrics.Effort()
        for s in split:
            tr.feed(t[s], ref[s], y[s])
            ef.feed(t[s], y[s])
        for whole, got in ((whole_t, tr.result()), (whole_e, ef.result())):
            assert list(got) == list(whole)
            for k, v in whole.items():
                if len(split) == 1 or v is None:
                    assert got[k] == v, k
                else:
                    assert got[k] == pytest.approx(v, rel=1e-12, abs=1e-300), k


@pytest.mark.parametrize("seed", range(40))
def test_block_percentiles_are_exact(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Bit-equal to np.percentile over the whole array, with few values kept per pass."""
    monkeypatch.setattr(metrics, "GATHER_LIMIT", 1 + seed % 9)
    monkeypatch.setattr(metrics, "HIST_BINS", 2 + seed % 5)
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 3000))
    x = [np.round(rng.lognormal(10, 2, n)), rng.integers(-1, 3, n).astype(float), np.full(n, -1.0)][seed % 3]
    p = metrics.Percentiles()
    while p.begin_pass():
        for s in _blocks(n, rng) if n > 1 else [slice(0, 1)]:
            p.feed(x[s])
    assert p.result() == metrics.percentiles_us(x)


def _old_summary_figures(run: Path) -> dict[str, Any]:
    """The figures as the summary computed them from whole records (before it streamed)."""
    plant, ctrl = load_record(run / "plant"), load_record(run / "controller")
    n = min(len(plant), len(ctrl))
    t = ctrl["t_s"][:n]
    out: dict[str, Any] = {"metrics": {}, "commands": {}}
    for col in ctrl.groups["references"]:
        if col[:-4] in plant:
            out["metrics"][col[:-4]] = metrics.tracking(t, ctrl[col][:n], plant[col[:-4]][:n])
    for col in ctrl.groups["outputs"]:
        out["commands"][col] = metrics.effort(t, ctrl[col][:n])
    rtt = plant["rtt_ns"][:n]
    out["link"] = {"rtt": metrics.percentiles_us(rtt), "missed": int(plant["missed"][:n].sum()),
                   "wire": metrics.percentiles_us(np.where(rtt >= 0, rtt - ctrl["compute_ns"][:n], -1.0))}
    return out


def test_summary_reads_its_records_in_blocks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A lockstep run summarised in 7-row blocks: no read of more rows than that, and the
    figures of the whole-array computation."""
    run = tmp_path / "run"
    r = hil("run", str(QUAD), "--out", str(run), "--set", "run.duration_s=0.3")
    assert r.returncode == 0, r.stderr
    before = json.loads((run / "summary.json").read_text())
    reads: list[int] = []
    fromfile = np.fromfile

    def counting(*args: Any, **kwargs: Any) -> np.ndarray:
        reads.append(int(kwargs.get("count", -1)))
        return fromfile(*args, **kwargs)

    monkeypatch.setattr(summary, "BLOCK_ROWS", 7, raising=False)
    monkeypatch.setattr(records.np, "fromfile", counting)
    s = summary.summarize(run, "lockstep", 1000, before["name"], before["config_hash"])
    monkeypatch.undo()
    widest = max(len(json.loads((run / f"{n}.json").read_text())["columns"]) for n in ("plant", "controller"))
    assert reads and all(0 < c <= 7 * widest for c in reads), sorted(set(reads))[-3:]
    old = _old_summary_figures(run)
    assert s["ticks"] == 300 and s["link"]["missed"] == old["link"]["missed"]
    for section in ("metrics", "commands"):
        assert s[section].keys() == old[section].keys()
        for name, figures in old[section].items():
            for k, v in figures.items():
                assert s[section][name][k] == (v if v is None else pytest.approx(v, rel=1e-12, abs=1e-300))
    for k in ("rtt", "wire"):
        assert s["link"][k] == old["link"][k]  # exact percentiles, whatever the block size


def test_a_summary_made_while_the_plants_record_is_still_empty_has_no_link_figures(tmp_path: Path) -> None:
    """Two nodes started by hand into one folder: the one that ends first prints its summary while
    the other's record may not have a row yet. That summary leaves out the round trips it cannot
    know (it used to divide by the plant's zero rows: a traceback at the node's exit)."""
    run = tmp_path / "run"
    r = hil("run", str(QUAD), "--out", str(run), "--set", "run.duration_s=0.3")
    assert r.returncode == 0, r.stderr
    (run / "plant.f64").write_bytes(b"")  # the plant has not written a row yet
    (run / "plant.node.json").unlink()  # nor ended
    s = summary.summarize(run, "lockstep", 1000, "quadrotor-pid", "")
    assert s["ticks"] == 300 and "rtt" not in s["link"], s["link"]
