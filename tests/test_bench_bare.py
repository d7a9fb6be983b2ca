"""The bare pacing loop that ``hil bench`` and ``hil soak`` measure the nodes against."""

from __future__ import annotations

import json
from array import array
from pathlib import Path

import numpy as np
import pytest

from hil_bridge.link.codec import Codec, Frame
from hil_bridge.run.clock import bare_loop, bare_missed
from hil_bridge.tools.bench import U_N, Y_N, _answer, against_bare, shares_line, tick_shares


def test_the_bare_loop_paces_every_tick_and_counts_misses_by_the_plants_rule() -> None:
    late = bare_loop(1000, 20, 200_000)
    assert len(late) == 20 and min(late) >= 0
    # a tick misses when it starts more than one period (1 ms at 1 kHz) late
    assert bare_missed(array("q", [0, 999_999, 1_000_000, 1_000_001, 7_000_000]), 1000) == 2
    assert bare_missed(array("q", [100_001, 99_999]), 10_000) == 1


def test_the_goals_are_marked_against_the_bare_loop() -> None:
    ok = against_bare(1000, "zmq", node_p99_us=120.0, node_miss=0.011, bare_p99_us=100.0, bare_miss=0.010)
    assert ok.startswith("p99 1.20x the bare loop's, misses +0.100 pp") and ok.endswith(": met")
    assert against_bare(1000, "zmq", 121.0, 0.010, 100.0, 0.010).endswith("NOT MET")  # p99 over 1.2x
    assert against_bare(1000, "zmq", 50.0, 0.0115, 100.0, 0.010).endswith("NOT MET")  # 0.15 pp more misses
    assert against_bare(10000, "unix", 900.0, 0.014, 100.0, 0.010).endswith(": met")  # p99 has no goal there
    assert against_bare(10000, "unix", 90.0, 0.0151, 100.0, 0.010).endswith("NOT MET")
    assert against_bare(20000, "unix", 90.0, 0.5, 100.0, 0.010).endswith("(no goal)")


def _record(base: Path, columns: dict[str, list[float]]) -> None:
    """A record as a node writes one: a JSON header and float64 rows."""
    names = list(columns)
    base.with_suffix(".json").write_text(json.dumps({"columns": names, "units": ["-"] * len(names)}))
    np.array([columns[n] for n in names], dtype="<f8").T.tofile(base.with_suffix(".f64"))


def test_a_ticks_time_is_split_into_the_plant_the_controller_and_the_link(tmp_path: Path) -> None:
    # 4 ticks in 400 us: round trips of 60-80 us (one not measured, -1), of which the law took 10-30
    _record(tmp_path / "plant", {"tick": [0, 1, 2, 3], "rtt_ns": [60e3, 80e3, -1, 70e3]})
    _record(tmp_path / "controller", {"tick": [0, 1, 2, 3], "compute_ns": [10e3, 30e3, 20e3, 20e3]})
    shares = tick_shares(tmp_path, wall_s=400e-6)
    assert shares == pytest.approx({"tick": 100.0, "plant": 30.0, "controller": 20.0, "link": 50.0})
    assert shares["plant"] + shares["controller"] + shares["link"] == pytest.approx(shares["tick"])
    line = shares_line(shares, bare_per_s=25_000.0)  # a 40 us bare round trip
    assert "link 50.0 (the bare round trip 40.0, the link's own calls and waits +10.0)" in line


def test_the_bare_exchange_answers_with_the_loops_codec() -> None:
    cy, cu = Codec(Y_N), Codec(U_N)
    back = cu.decode(_answer(cy, cu, cy.encode(7, 7, 123, 0, [0.25] * Y_N)))
    assert isinstance(back, Frame) and (back.tick, back.due, back.echo_ns) == (7, 7, 123)
    assert len(back.values) == U_N
