"""Shared helpers: real processes started and always stopped by the test that starts them."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
from hypothesis import HealthCheck, settings

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
QUAD = CONFIGS / "quadrotor-pid.toml"

# Property-based tests (tests/test_fuzz.py): the same examples on every run and every machine
# (derandomize, no example database), a bounded number of them, and never a wall-clock deadline
# (CI runs on a loaded machine). HYPOTHESIS_PROFILE=deep searches further, with fresh randomness.
settings.register_profile("ci", derandomize=True, database=None, max_examples=200, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow], print_blob=False)
settings.register_profile("deep", max_examples=20_000, deadline=None, database=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


IN_PROCESS = frozenset({"check", "sim", "compare", "report", "export", "keys", "linear"})
"""The ``hil`` commands that start no process and open no socket: :func:`hil` runs them in the
test's own process, which saves the start-up of an interpreter (about 0.8 s each)."""


def hil(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """Run the ``hil`` command to completion: a command of :data:`IN_PROCESS` in this process, any
    other as a process of its own (bounded by ``timeout``, in seconds)."""
    if args and (args[0] in IN_PROCESS or (args[0] == "table" and "--hil" not in args)):
        return hil_here(*args)  # ``hil table`` without ``--hil`` runs its configs offline, here
    return hil_process(*args, timeout=timeout)


def hil_process(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """``hil ARGS`` as a process of its own, whatever the command (bounded by ``timeout``, s): for a
    test about what a fresh process sees (its environment, a plugin module on its PYTHONPATH)."""
    return subprocess.run([sys.executable, "-m", "hil_bridge.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def hil_here(*args: str) -> subprocess.CompletedProcess[str]:
    """``hil ARGS`` through ``hil_bridge.cli.main`` in this process, in the folder the process
    version runs in, its output captured; its exit code is what ``main`` returns (or argparse's
    exit). An exception ``main`` lets out fails the test: where a process would print a traceback."""
    from hil_bridge import cli
    out, err = io.StringIO(), io.StringIO()
    with contextlib.chdir(ROOT), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main(list(args))
        except SystemExit as exc:  # argparse's refusal of a command line (exit 2), as sys.exit maps it
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return subprocess.CompletedProcess(["hil", *args], code, out.getvalue(), err.getvalue())


class Processes:
    """Processes started by one test; all of them are killed when the test ends."""

    def __init__(self) -> None:
        self.started: list[subprocess.Popen[str]] = []

    def start(self, *args: str) -> subprocess.Popen[str]:
        p = subprocess.Popen([sys.executable, "-m", "hil_bridge.cli", *args], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, cwd=ROOT)
        self.started.append(p)
        return p

    def stop_all(self) -> None:
        for p in self.started:
            if p.poll() is None:
                p.kill()
            p.communicate(timeout=10)


@pytest.fixture
def procs() -> Iterator[Processes]:
    ps = Processes()
    try:
        yield ps
    finally:
        ps.stop_all()


def events(run: Path) -> list[dict[str, object]]:
    path = run / "events.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def wait_for(predicate: object, timeout: float, what: str) -> None:
    """Poll ``predicate`` (a callable) until true; fail the test after ``timeout`` seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():  # type: ignore[operator]
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def ipc_endpoint() -> str:
    return f"ipc:///tmp/hil-test-{uuid.uuid4().hex[:12]}.sock"


def connect_autopilot(port: int, timeout_s: float) -> Any:
    """Connect to a MAVLink plant on loopback TCP ``port`` as PX4 does (the client, system 1),
    retrying until the plant listens (within ``timeout_s``), and send PX4's one heartbeat; returns
    pymavlink's connection."""
    from pymavlink import mavutil
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=1, source_component=1,
                                              dialect="common", retries=0)
            break
        except OSError:
            assert time.monotonic() < deadline, "the plant never listened"
            time.sleep(0.05)
    conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR, mavutil.mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0)
    return conn


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def outcome(run: Path, role: str = "plant") -> dict[str, Any]:
    """How a node ended: its ``ROLE.node.json``."""
    return json.loads((run / f"{role}.node.json").read_text())  # type: ignore[no-any-return]


def node_pid(run: Path, role: str) -> int | None:
    for e in events(run):
        if e["source"] == role and e["event"] == "started":
            return int(e["pid"])  # type: ignore[call-overload]
    return None


def record_rows(run: Path, name: str) -> int:
    path = run / f"{name}.f64"
    cols = len(json.loads((run / f"{name}.json").read_text())["columns"]) if path.exists() else 1
    return path.stat().st_size // (8 * cols) if path.exists() else 0


def kill(pid: int, sig: int = signal.SIGKILL) -> None:
    os.kill(pid, sig)


def hostile_frames() -> list[bytes]:
    """What a broken or hostile process might send to the plant's endpoint, and how the plant
    counts it: undecodable bytes, a wrong length, another schema, NaN and Inf values (two
    ``non_finite``), and a valid frame from a process that is not the peer (``foreign``)."""
    from hil_bridge.core.constants import SCHEMA_VERSION
    from hil_bridge.link.codec import Codec
    four = Codec(4)
    return [
        os.urandom(64),
        msgpack.packb([SCHEMA_VERSION, 5, 5, 0, 0, b"\0" * 8]),
        msgpack.packb([SCHEMA_VERSION + 7, 5, 5, 0, 0, b"\0" * 32]),
        four.encode(5, 5, 0, 0, [math.nan, 0.0, 0.0, 0.0]),
        four.encode(5, 5, 0, 0, [0.0, math.inf, 0.0, 0.0]),
        four.encode(5, 5, 0, 0, [9.0, 9.0, 9.0, 9.0]),
    ]


HOSTILE_COUNTS = {"undecodable": 1, "length": 1, "schema": 1, "non_finite": 2, "foreign": 1}
"""How the plant counts :func:`hostile_frames`."""


def equals_offline(cfg: Path, run: Path, *args: str) -> bool:
    """Whether ``run`` recorded exactly what the offline run of ``cfg`` (with ``args``) records."""
    offline = run.parent / f"{run.name}-offline"
    assert hil("sim", str(cfg), "--out", str(offline), *args).returncode == 0
    return hil("compare", str(offline), str(run), "--exact").returncode == 0
