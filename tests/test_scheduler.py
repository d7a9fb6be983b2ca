"""``--scheduler``: runs on Dask give the rows the local pool gives, bit for bit (a LocalCluster of
2 worker processes on loopback; a scheduler and a worker started as ``dask scheduler`` and ``dask
worker`` are, as on other machines); no process is left; a bad or unreachable address exits 2."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import psutil
import pytest

from conftest import QUAD, ROOT, free_tcp_port, wait_for
from hil_bridge import cli, config
from hil_bridge.tools import scheduler as sch
from hil_bridge.tools.tune import SwarmEvaluator

# random runs (uniform jitter over two seeds), one that diverges: every kind of row
GRID = ["--grid", "link.up.jitter_s=0,0.004", "--grid", "link.up.delay_s=0,0.1", "--seeds", "2",
        "--set", "run.duration_s=1.0", "--plot", "metrics.z.itae"]


def children() -> set[int]:
    """This process's children, less multiprocessing's resource tracker (started with the first
    spawned process, it lives as long as this process and ends with it)."""
    return {p.pid for p in psutil.Process().children(recursive=True)
            if "multiprocessing.resource_tracker" not in " ".join(p.cmdline())}


def sweep_csv(out: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> str:
    code = cli.main(["sweep", str(QUAD), *GRID, *extra, "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    return (out / "sweep.csv").read_text()


def spy(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The number of tasks each DaskRunner.run was given: proof that the cluster ran them."""
    given: list[int] = []
    run = sch.DaskRunner.run

    def counted(self: sch.DaskRunner, tasks: Any, on_row: Any) -> None:
        given.append(len(tasks))
        run(self, tasks, on_row)

    monkeypatch.setattr(sch.DaskRunner, "run", counted)
    return given


def test_a_local_cluster_of_two_workers_gives_the_pools_sweep_csv_and_leaves_no_process(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    before = children()
    given = spy(monkeypatch)
    pool = sweep_csv(tmp_path / "pool", capsys, "--workers", "2")
    assert given == []
    dask = sweep_csv(tmp_path / "dask", capsys, "--scheduler", "local:2")
    assert given == [8]
    assert dask == pool
    rows = pool.splitlines()
    assert len(rows) == 1 + 8
    assert {line.split(",")[rows[0].split(",").index("exit_code")] for line in rows[1:]} == {"0", "6"}
    assert children() <= before  # the cluster's worker processes are gone with it


@pytest.fixture
def dask_cluster(tmp_path: Path) -> Iterator[str]:
    """A ``dask scheduler`` and one ``dask worker`` (no nanny: one process), on loopback, each in
    a session of its own, killed with it when the test ends."""
    port = free_tcp_port()
    address = f"tcp://127.0.0.1:{port}"
    started: list[subprocess.Popen[bytes]] = []

    def start(*args: str) -> None:
        started.append(subprocess.Popen([sys.executable, "-m", "dask", *args], cwd=ROOT,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                        start_new_session=True))

    try:
        start("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard")
        start("worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--no-nanny", "--no-dashboard",
              "--local-directory", str(tmp_path / "worker"))
        runner: list[sch.DaskRunner] = []

        def one_worker() -> bool:
            try:
                runner[:] = runner or [sch.DaskRunner(address)]
            except Exception:
                return False
            return runner[0].workers == 1

        try:
            wait_for(one_worker, 60, "the dask worker to join its scheduler")
        finally:
            for r in runner:
                r.close()
        yield address
    finally:
        for p in started:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)


def test_a_scheduler_and_a_worker_started_apart_give_the_same_rows(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], dask_cluster: str,
        monkeypatch: pytest.MonkeyPatch) -> None:
    pool = sweep_csv(tmp_path / "pool", capsys, "--workers", "2")
    given = spy(monkeypatch)
    assert sweep_csv(tmp_path / "dask", capsys, "--scheduler", dask_cluster) == pool
    assert given == [8]
    # a tuning swarm's costs too: one task per particle's run
    cfg = config.load(QUAD, ["run.duration_s=1.0", "tune.particles=3", "tune.iterations=1",
                             'tune.variables={"controller.params.z.kp" = [1.0, 6.0]}'])
    xs = [[2.0], [4.0], [5.5]]
    local = SwarmEvaluator(cfg, 1, batched=False)(xs)
    with sch.DaskRunner(dask_cluster) as runner:
        far = SwarmEvaluator(cfg, 1, scheduler=runner)(xs)
    assert far.tolist() == local.tolist() and len(set(local.tolist())) == 3


@pytest.mark.parametrize(("command", "address", "named"), [
    ("sweep", "tcp://127.0.0.1", "--scheduler: expected tcp://HOST:PORT"),
    ("sweep", "udp://127.0.0.1:8786", "--scheduler: expected tcp://HOST:PORT"),
    ("margin", "local:0", "--scheduler: expected local:N with N worker processes, 1 to"),
    ("margin", "local:two", "--scheduler: expected local:N"),
    ("sweep", "UNREACHABLE", "--scheduler: expected a reachable Dask scheduler at tcp://127.0.0.1:"),
    ("margin", "UNREACHABLE", "--scheduler: expected a reachable Dask scheduler at tcp://127.0.0.1:"),
    ("tune", "UNREACHABLE", "--scheduler: expected a reachable Dask scheduler at tcp://127.0.0.1:"),
])
def test_a_bad_or_unreachable_scheduler_exits_2_with_the_reason_before_any_run(
        command: str, address: str, named: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sch, "CONNECT_TIMEOUT_S", 2.0)
    if address == "UNREACHABLE":
        address = f"tcp://127.0.0.1:{free_tcp_port()}"  # nothing listens there
    out = tmp_path / ("out.toml" if command == "tune" else "out")
    args = {"sweep": ["sweep", str(QUAD), *GRID, "--out", str(out)],
            "margin": ["margin", str(QUAD), "--key", "link.up.delay_s", "--range", "0:0.1",
                       "--out", str(out)],
            "tune": ["tune", str(QUAD.with_name("quadrotor-sc.toml")), "--out", str(out)]}[command]
    assert cli.main([*args, "--scheduler", address]) == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err
    assert not out.exists()
