"""The live view: the nodes' tap never blocks, a page's bad request is refused with the reason and
nothing sent, a parameter change is applied at a tick and replays offline bit for bit, a viewer
that leaves changes nothing; and the page itself in Debian's chromium, driven by Playwright."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zmq

from conftest import QUAD, ROOT, Processes, events, hil, outcome, wait_for
from hil_bridge.core.protocols import Tunable
from hil_bridge.core.records import EventLog
from hil_bridge.live.server import Hub
from hil_bridge.live.tap import BATCH_ROWS, TAP_HWM, NodeTap, tap_endpoints

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]
VENDORED = ROOT / "hil_bridge/live/static/vendor/uPlot.iife.min.js"


@pytest.fixture
def prefix() -> Iterator[str]:
    folder = tempfile.mkdtemp(prefix="hil-test-tap-")
    try:
        yield f"ipc://{folder}/tap"
    finally:
        shutil.rmtree(folder, ignore_errors=True)


class Gains:
    """A law's tunable side, as small as it gets: one live gain, one fixed."""

    def __init__(self) -> None:
        self.kp = 1.0

    def tunables(self) -> list[Tunable]:
        return [Tunable("params.kp", self.kp, 0.0, 10.0), Tunable("vehicle.mass_kg", 0.5, 0.0, 10.0, "kg",
                                                                  live=False)]

    def set_tunable(self, name: str, value: float) -> None:
        self.kp = value


def test_the_tap_drops_and_counts_when_nobody_reads_or_the_reader_lags(prefix: str, tmp_path: Path) -> None:
    tap = NodeTap(prefix, "plant", {}, 1, EventLog(tmp_path / "events.jsonl", "plant"))
    try:
        row = [0.0] * 40
        for done in range(1, 501):  # nobody connected: every message dropped, none waited for
            tap.after(done, row)
        assert tap.counters["published"] == 0 and tap.counters["dropped"] >= 500 // BATCH_ROWS
        ctx = zmq.Context()
        reader = ctx.socket(zmq.PULL)
        reader.setsockopt(zmq.RCVHWM, 1)
        reader.connect(tap_endpoints(prefix, "plant")[0])
        wait_for(lambda: (tap.publish("ping"), tap.counters["published"])[1] > 0, 10, "the reader to connect")
        dropped = tap.counters["dropped"]
        for done in range(501, 501 + 400 * TAP_HWM):  # a reader that reads nothing: queues fill, then drops
            tap.after(done, row)
        assert tap.counters["dropped"] > dropped
        assert reader.poll(1000) and msgpack.unpackb(reader.recv())["role"] == "plant"
        ctx.destroy(linger=0)
    finally:
        tap.close("ended", "test", 0)


def test_the_node_refuses_and_counts_bad_requests_and_applies_a_good_one(prefix: str, tmp_path: Path) -> None:
    log = EventLog(tmp_path / "events.jsonl", "controller")
    law = Gains()
    tap = NodeTap(prefix, "controller", {}, 1, log, law)
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.connect(tap_endpoints(prefix, "controller")[1])
    try:
        bad = [b"\xc1\xff garbage", msgpack.packb([1, 2]), msgpack.packb({"op": "pause"}),
               msgpack.packb({"op": "set", "name": "params.nope", "value": 1.0}),
               msgpack.packb({"op": "set", "name": "params.kp", "value": 11.0}),
               msgpack.packb({"op": "set", "name": "params.kp", "value": "2"}),
               msgpack.packb({"op": "set", "name": "vehicle.mass_kg", "value": 0.6})]
        for raw in bad:
            push.send(raw)
        push.send(msgpack.packb({"op": "set", "name": "params.kp", "value": 2.5}))
        hostile = ctx.socket(zmq.PUSH)
        hostile.connect(tap_endpoints(prefix, "controller")[1])
        hostile.send(b"x" * 10_000)  # over the request size: libzmq cuts that sender, no one else
        done, give_up = 0, time.monotonic() + 30  # bounded in time: a loaded machine delivers late
        while tap.counters["requests"] < len(bad) + 1:
            done += 1
            tap.after(done, [0.0])
            assert time.monotonic() < give_up, tap.counters
        assert law.kp == 2.5
        assert tap.counters["malformed"] == 2 and tap.counters["refused_op"] == 1
        assert tap.counters["refused_set"] == 4
        params = [e for e in events(tmp_path) if e["event"] == "param"]
        assert [(e["name"], e["value"], e["old"]) for e in params] == [("params.kp", 2.5, 1.0)]
        assert params[0]["tick"] == done
    finally:
        ctx.destroy(linger=0)  # every socket of the test's, closed
        tap.close("ended", "test", 0)


def test_the_tap_sends_a_window_of_consecutive_rows_when_asked_and_refuses_a_bad_one(
        prefix: str, tmp_path: Path) -> None:
    meta = {"columns": ["tick", "t_s", "i_s", "i_L"]}
    tap = NodeTap(prefix, "plant", meta, 5, EventLog(tmp_path / "events.jsonl", "plant"))
    ctx = zmq.Context()
    reader = ctx.socket(zmq.PULL)
    reader.connect(tap_endpoints(prefix, "plant")[0])
    push = ctx.socket(zmq.PUSH)
    push.connect(tap_endpoints(prefix, "plant")[1])
    try:
        for bad in ({"op": "window", "columns": [4], "ticks": 10},
                    {"op": "window", "columns": [2], "ticks": 0},
                    {"op": "window", "columns": "i_s", "ticks": 10},
                    {"op": "window", "columns": [2], "ticks": 10**6}):
            push.send(msgpack.packb(bad))
        push.send(msgpack.packb({"op": "window", "columns": [3, 2], "ticks": 23}))
        calls, k, give_up = [], 0, time.monotonic() + 30
        while tap.counters["requests"] < 5 or tap._window is not None:  # the plant's loop: k ticks done
            row = [float(k), k / 100.0, 10.0 * k, -float(k)]
            k += 1
            if k >= tap.next:
                calls.append(k)
                tap.after(k, row)
            assert time.monotonic() < give_up, tap.counters
        assert tap.counters["refused_window"] == 4
        got: dict[str, list[Any]] = {"rows": [], "window": []}
        while reader.poll(200):
            msg = msgpack.unpackb(reader.recv())
            if msg["t"] in got:
                got[msg["t"]].append(msg)
        (window,) = got["window"]
        import numpy as np
        values = np.frombuffer(window["values"]).reshape(23, 3)
        start = int(values[0, 0])
        assert window["columns"] == ["i_L", "i_s"] and window["ticks"] == 23
        assert values[:, 0].tolist() == list(range(start, start + 23))  # every tick, none left out
        assert (values[:, 1] == -values[:, 0]).all() and (values[:, 2] == 10.0 * values[:, 0]).all()
        # the decimated rows stay on their ticks (every 5th) while the window is gathered
        assert all((r[0] + 1) % 5 == 0 for m in got["rows"] for r in m["rows"])
        assert set(range(start + 1, start + 24)) <= set(calls)
    finally:
        ctx.destroy(linger=0)
        tap.close("ended", "test", 0)


def test_the_server_computes_the_thd_of_a_window_it_asked_for_and_drops_any_other() -> None:
    import numpy as np

    from hil_bridge.core.panels import PanelSpec
    spec = PanelSpec("thd", ("plant.i_s",), kind="thd", fundamental_hz=50.0)
    hub = Hub("ipc:///unused", [spec])
    hub.meta = {"plant": {"columns": ["tick", "t_s", "i_s"], "rate_hz": 10_000}}
    hub.state = {"plant": {"state": "running"}}
    hub.pages = {object()}  # type: ignore[arg-type]  # a page is open
    role, req = hub.thd_request(100.0) or ("", {})
    assert (role, req) == ("plant", {"op": "window", "columns": [2], "ticks": 2000})  # 10 cycles at 10 kHz
    assert hub.thd_request(100.1) is None  # one at a time
    ticks = np.arange(500, 2500, dtype=float)
    w = 2 * np.pi * 50.0 * ticks / 10_000
    i_s = 10 * np.sin(w) + 1.0 * np.sin(3 * w + 0.3) + 0.5 * np.sin(5 * w)  # THD sqrt(0.1^2 + 0.05^2)

    def window(t: np.ndarray, x: np.ndarray, **fields: Any) -> dict[str, Any]:
        return {"t": "window", "role": "plant", "columns": ["i_s"], "ticks": len(t),
                "values": np.column_stack([t, x]).tobytes(), **fields}

    gapped = ticks.copy()
    gapped[1000:] += 1
    for bad in (window(ticks[:-1], i_s[:-1]), window(gapped, i_s), window(ticks, i_s, columns=["i_L"]),
                window(ticks, i_s) | {"values": b"short"},
                window(ticks, np.where(ticks == 900, np.nan, i_s))):
        hub.take("plant", bad)
    assert hub.counters["malformed"] == 5 and not hub.thd
    hub.take("plant", window(ticks, i_s))
    (entry,) = hub.thd
    assert entry["values"]["plant.i_s"] == pytest.approx(100 * np.hypot(0.1, 0.05), rel=1e-9)
    assert (entry["from_tick"], entry["tick"], entry["t_s"]) == (500, 2499, 0.25)
    hub.take("plant", window(ticks, i_s))  # not asked for any more: dropped
    assert hub.counters["malformed"] == 6 and len(hub.thd) == 1 and hub.pending == [entry]


def hub_with(mode: str = "lockstep") -> Hub:
    hub = Hub()
    hub.meta = {"controller": {"tunables": [vars(t) for t in Gains().tunables()]},
                "plant": {"mode": mode}}
    return hub


@pytest.mark.parametrize(("request_", "reason"), [
    ({"op": "set", "name": "params.nope", "value": 1.0}, "unknown parameter 'params.nope'"),
    ({"op": "set", "name": "params.kp", "value": 10.5}, "expects a value in [0, 10]"),
    ({"op": "set", "name": "params.kp", "value": "abc"}, "expects a number, got 'abc'"),
    ({"op": "set", "name": "params.kp", "value": True}, "expects a number"),
    ({"op": "set", "name": "vehicle.mass_kg", "value": 0.6}, "cannot change while the loop runs"),
    ({"op": "step", "n": 0}, "step expects a whole number of ticks >= 1"),
    ({"op": "launch"}, "unknown request 'launch'"),
    ("pause", "expected a request with an op"),
])
def test_the_server_refuses_a_bad_request_with_its_reason(request_: Any, reason: str) -> None:
    role, why = hub_with().problem(request_)
    assert role is None and why is not None and reason in why


def test_the_server_passes_a_good_request_to_its_node_and_holds_no_real_time_clock() -> None:
    assert hub_with().problem({"op": "set", "name": "params.kp", "value": 3}) == ("controller", None)
    assert hub_with().problem({"op": "step", "n": 5}) == ("plant", None)
    role, why = hub_with("realtime").problem({"op": "pause"})
    assert role is None and why is not None and "only a lockstep run's clock" in why


# -- end to end: hil run --live, a websocket client ---------------------------------------------------


def start_live(procs: Processes, run: Path, port: int, duration_s: float) -> subprocess.Popen[str]:
    return procs.start("run", str(QUAD), "--set", f"run.duration_s={duration_s}", "--live", str(port),
                       "--out", str(run))


def served_port(proc: subprocess.Popen[str], timeout: float = 120) -> int:
    """The port that ``hil run --live 0`` or ``hil view/watch --port 0`` printed (``live view:
    http://127.0.0.1:PORT/``): bound before it is printed, so no other process can have it."""
    found: list[int] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            match = re.search(r"live view: http://127\.0\.0\.1:(\d+)/", line)
            if match:
                found.append(int(match.group(1)))
                return

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(timeout)
    assert found, f"{proc.args}: no 'live view:' line within {timeout} s (exit {proc.poll()})"
    return found[0]


def ws_connect(port: int, timeout: float = 60) -> Any:
    from websockets.sync.client import connect
    end = time.monotonic() + timeout
    while True:
        try:
            return connect(f"ws://127.0.0.1:{port}/ws", open_timeout=5)
        except OSError:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)


def until(ws: Any, want: Any, timeout: float = 120) -> dict[str, Any]:
    """Read the server's messages until ``want(message)``; return that message."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = json.loads(ws.recv(timeout=end - time.monotonic()))
        for m in msg["messages"] if msg["t"] == "batch" else [msg]:
            if want(m):
                return m  # type: ignore[no-any-return]
    raise AssertionError("timed out")


def test_a_change_is_applied_at_a_tick_and_replays_bit_for_bit_and_a_viewer_leaving_changes_nothing(
        procs: Processes, tmp_path: Path) -> None:
    run = tmp_path / "run"
    launcher = start_live(procs, run, 0, 30.0)
    port = served_port(launcher)
    with ws_connect(port) as ws:
        until(ws, lambda m: m.get("t") == "meta" and m["role"] == "controller")
        ws.send(json.dumps({"op": "pause"}))  # held, so that the change lands mid-run however fast it goes
        until(ws, lambda m: m.get("state") == "paused")
        ws.send(json.dumps({"op": "set", "name": "params.z.kp", "value": 9.0}))
        ws.send(json.dumps({"op": "set", "name": "params.z.kp", "value": 1e6}))  # refused: never sent
        assert until(ws, lambda m: m["t"] in ("sent", "refused"))["t"] == "sent"
        assert "expects a value in" in until(ws, lambda m: m["t"] in ("sent", "refused"))["reason"]
        ws.send(json.dumps({"op": "resume"}))
        applied = until(ws, lambda m: m.get("t") == "applied")
    # the viewer leaves mid-run (the with block closes its websocket) ...
    view = next(int(e["pid"]) for e in events(run) if e["event"] == "live_view")  # type: ignore[call-overload]
    os.kill(view, signal.SIGKILL)  # ... and so does the server: the tap just drops
    left = time.time()
    assert launcher.wait(300) == 0, launcher.communicate()
    ended = next(e for e in events(run) if e["source"] == "plant" and e["event"] == "exit")
    assert float(ended["wall_time"]) > left  # type: ignore[arg-type]  # they left while it ran
    params = [e for e in events(run) if e["event"] == "param"]
    assert [(e["tick"], e["name"], e["value"]) for e in params] == [(applied["tick"], "params.z.kp", 9.0)]
    assert 0 < applied["tick"] < 30_000
    replay, plain = tmp_path / "replay", tmp_path / "plain"
    assert hil("sim", str(QUAD), "--set", "run.duration_s=30.0", "--replay", str(run), "--out",
               str(replay)).returncode == 0
    assert hil("compare", str(replay), str(run), "--exact").returncode == 0
    assert hil("sim", str(QUAD), "--set", "run.duration_s=30.0", "--out", str(plain)).returncode == 0
    assert hil("compare", str(plain), str(run), "--exact").returncode == 1  # the change did change it


def test_a_live_port_that_is_taken_is_refused_and_nothing_starts(tmp_path: Path) -> None:
    import socket
    with socket.socket() as taken:  # another process's server on the port asked for
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        run = tmp_path / "run"
        done = hil("run", str(QUAD), "--set", "run.duration_s=0.5", "--live", str(port), "--out", str(run))
        assert done.returncode == 5 and f"--live {port}: expected a free port" in done.stderr, done.stderr
        assert not list(run.glob("*.node.json"))  # no node started


def test_replay_refuses_a_run_of_another_configuration(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "events.jsonl").write_text(json.dumps({"source": "plant", "event": "started",
                                                  "config_hash": "0123456789abcdef"}) + "\n")
    done = hil("sim", str(QUAD), "--set", "run.duration_s=0.01", "--replay", str(run), "--out",
               str(tmp_path / "out"))
    assert done.returncode == 2 and "--replay" in done.stderr and "0123456789abcdef" in done.stderr


@pytest.mark.parametrize(("args", "names"), [
    (["plant", str(QUAD), "--tap", "tcp://127.0.0.1:5999"], ("--tap", "expected ipc://PATH")),
    (["controller", str(QUAD), "--tap", "ipc:///no/such/folder/tap"], ("--tap", "/no/such/folder")),
    (["watch", "ipc://" + "/tmp/" + "x" * 120], ("a unix socket's limit",)),
    (["view", "/no/such/run"], ("/no/such/run", "expected a run folder")),
    (["run", str(QUAD), "--live", "70000"], ("--live", "expected a TCP port")),
    (["plant", str(ROOT / "configs/ardupilot-sitl.toml"), "--tap", "ipc:///tmp/hil-test-tap"],
     ("--tap", "expected a ZeroMQ or unix link")),
    (["run", str(ROOT / "configs/quadrotor-pid-mavlink.toml"), "--live"],
     ("--live", "expected a ZeroMQ or unix link")),
])
def test_a_bad_tap_run_or_port_is_refused_naming_it(args: list[str], names: tuple[str, ...]) -> None:
    done = hil(*args, timeout=60)
    assert done.returncode == 2 and all(n in done.stderr for n in names), done.stderr
    assert "Traceback" not in done.stderr


# -- in a real browser -----------------------------------------------------------------------------


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"no browser: {CHROMIUM} is missing (make setup installs Debian's chromium as root)")
    if not VENDORED.exists():
        pytest.skip(f"{VENDORED} is missing: make setup vendors uPlot from npm")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[dev]')")
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS)
        try:
            yield b
        finally:
            b.close()


def tick(page: Any) -> int:
    return int(page.inner_text("#tick"))


def test_the_page_shows_a_lockstep_run_and_steers_it(browser: Any, procs: Processes, tmp_path: Path) -> None:
    run = tmp_path / "run"
    launcher = start_live(procs, run, 0, 600.0)
    port = served_port(launcher)
    page = browser.new_page(viewport={"width": 1300, "height": 900})
    try:
        wait_for(lambda: _opens(page, port), 60, "the page to open")
        page.wait_for_function("document.querySelector('#state-plant').textContent === 'running'",
                               timeout=120_000)
        first = tick(page)
        page.wait_for_function(f"Number(document.querySelector('#tick').textContent) > {first}")
        assert page.locator(".chart canvas").count() >= 5  # the quadrotor's panels, drawn
        assert page.evaluate("hil.rows.plant.length") > 0

        # bad input: refused on the page with the reason
        row = page.locator("#params tr[data-name='params.z.kp']")
        for value, reason in (("1e9", "expects a value in"), ("abc", "expects a number")):
            row.locator(".pvalue").fill(value)
            row.locator("button").click()
            page.wait_for_function(f"document.querySelector('#message').textContent.includes({reason!r})")
        fixed = page.locator("#params tr[data-name='vehicle.mass_kg']")
        fixed.locator("button").click()
        page.wait_for_function("document.querySelector('#message').textContent.includes('cannot change')")
        other = page.locator("#params tr[data-name='']")
        other.locator(".pname").fill("params.q.kp")
        other.locator(".pvalue").fill("1")
        other.locator("button").click()
        page.wait_for_function("document.querySelector('#message').textContent.includes('unknown parameter')")
        assert not [e for e in events(run) if e["event"] == "param"]

        # a good change reaches the controller and appears in events
        row.locator(".pvalue").fill("4.5")
        row.locator("button").click()
        page.wait_for_function("document.querySelector('#applied').textContent.includes('params.z.kp')")
        wait_for(lambda: [e["value"] for e in events(run) if e["event"] == "param"] == [4.5], 30,
                 "the change in events.jsonl")

        # pause, step, resume
        page.click("#pause")
        page.wait_for_function("document.querySelector('#state-plant').textContent === 'paused'")
        held = tick(page)
        page.fill("#step-n", "25")
        page.click("#step")
        page.wait_for_function(f"Number(document.querySelector('#tick').textContent) === {held + 25}")
        page.wait_for_function("document.querySelector('#state-plant').textContent === 'paused'")
        page.fill("#step-n", "x")
        page.click("#step")
        page.wait_for_function("document.querySelector('#message').textContent.includes('whole number')")
        assert tick(page) == held + 25
        page.click("#resume")
        page.wait_for_function(f"Number(document.querySelector('#tick').textContent) > {held + 25}")
        page.evaluate("document.querySelector('#params-wrap').scrollLeft = 0")
        page.screenshot(path=str(tmp_path / "live.png"))
        if os.environ.get("HIL_SCREENSHOT"):  # the README's picture: HIL_SCREENSHOT=docs/live.png
            page.screenshot(path=os.environ["HIL_SCREENSHOT"])
        assert (tmp_path / "live.png").stat().st_size > 10_000
    finally:
        page.close()
        launcher.send_signal(signal.SIGINT)
        launcher.communicate(timeout=60)
    assert [e["tick"] for e in events(run) if e["event"] == "param"]  # recorded with its tick
    # the bad requests were refused by the server: none reached a node (which would count it)
    assert not outcome(run, "controller")["tap"].get("refused_set")
    assert not outcome(run, "plant")["tap"].get("refused_clock")
    assert outcome(run, "controller")["tap"]["requests"] >= 1


def _opens(page: Any, port: int) -> bool:
    try:
        page.goto(f"http://127.0.0.1:{port}/", timeout=5000)
        return True
    except Exception:
        return False


def test_a_finished_run_opens_with_a_time_cursor(browser: Any, procs: Processes, tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert hil("sim", str(QUAD), "--set", "run.duration_s=2.0", "--out", str(run)).returncode == 0
    viewer = procs.start("view", str(run), "--port", "0")
    port = served_port(viewer)
    page = browser.new_page(viewport={"width": 1300, "height": 900})
    try:
        wait_for(lambda: _opens(page, port), 60, "the page to open")
        page.wait_for_function("hil.charts.length >= 5")
        assert "completed" in page.inner_text("#state-plant")
        page.locator("#cursor").fill("250")
        page.wait_for_function("document.querySelector('#cursor-t').textContent.startsWith('t = 0.5')")
        assert page.locator("#cursor-values tr").count() > 5
        page.screenshot(path=str(tmp_path / "view.png"))
    finally:
        page.close()
        viewer.send_signal(signal.SIGINT)
        viewer.communicate(timeout=30)



SAPF = QUAD.parent / "sapf-sc.toml"
THD_TOLERANCE = 0.10
"""How far (relative) the page's last live THD of i_s may be from the summary's, the THD over the
run's last 10-cycle window. The two windows are different 10-cycle windows of the same steady
state: the filter's THD changes between them only with what changes from one cycle to the next
(the DC link's ripple, the PWM carrier's phase against the source). The summary's own steady
windows of this run (after the first, which holds the gates' enabling) agree within 2 %
(1.94 to 1.98 %); 10 % leaves room for that and still fails a wrong method, which is off by far
more: a window of decimated rows cannot see harmonics at all, and a window that is not whole
cycles leaks the fundamental into its neighbours."""


def test_the_filter_page_shows_a_live_thd_that_agrees_with_the_summary(
        browser: Any, procs: Processes, tmp_path: Path) -> None:
    import numpy as np

    from hil_bridge.analysis import power
    from hil_bridge.core.records import load_record
    run = tmp_path / "run"
    launcher = procs.start("run", str(SAPF), "--live", "0", "--out", str(run))
    port = served_port(launcher)
    page = browser.new_page(viewport={"width": 1300, "height": 900})
    try:
        wait_for(lambda: _opens(page, port), 60, "the page to open")
        page.wait_for_function("hil.charts.some(c => c.kind === 'thd')", timeout=120_000)
        titles = " ".join(page.locator(".chart h3").all_inner_texts())
        assert all(name in titles for name in ("v_s", "i_s", "i_L", "Vc", "THD")), titles
        assert launcher.wait(300) == 0, launcher.communicate()
        page.wait_for_function("hil.thd.some(e => e.from_tick >= 4000)", timeout=30_000)
        last = page.evaluate("hil.thd[hil.thd.length - 1]")
        page.wait_for_function(f"document.querySelector(\".thd-value[data-signal='plant.i_s'] b\")"
                               f".textContent === {last['values']['plant.i_s']:.2f}.toFixed(2)")
        page.screenshot(path=str(tmp_path / "thd.png"))
    finally:
        page.close()
    summary = json.loads((run / "summary.json").read_text())["power"]
    live = last["values"]["plant.i_s"]
    assert last["from_tick"] >= 4000  # in steady state: after the summary's first window
    assert live == pytest.approx(summary["thd_pct"], rel=THD_TOLERANCE)
    assert last["values"]["plant.i_L"] == pytest.approx(summary["thd_other_pct"]["i_L"], rel=THD_TOLERANCE)
    # the summary's code, on the record's rows of the same ticks: the same number
    rec = load_record(run / "plant")
    ticks = slice(last["from_tick"], last["tick"] + 1)
    assert np.array_equal(rec["tick"][ticks], np.arange(last["from_tick"], last["tick"] + 1))
    assert live == pytest.approx(power.thd_pct(power.harmonics(rec["i_s"][ticks], 20_000, 50.0)), rel=1e-12)

    # the finished run: the THD strip holds the summary's own windows
    viewer = procs.start("view", str(run), "--port", "0")
    port = served_port(viewer)
    page = browser.new_page(viewport={"width": 1300, "height": 900})
    try:
        wait_for(lambda: _opens(page, port), 60, "the page to open")
        page.wait_for_function("hil.charts.some(c => c.kind === 'thd')")
        seen = page.evaluate("hil.thd.map(e => [e.t_s, e.values['plant.i_s']])")
        assert [t for t, _ in seen] == pytest.approx([t for t, _ in summary["thd_series"]], rel=1e-12)
        assert [v for _, v in seen] == pytest.approx([v for _, v in summary["thd_series"]], rel=1e-12)
        assert page.inner_text(".thd-value[data-signal='plant.i_s'] b") == f"{summary['thd_pct']:.2f}"
    finally:
        page.close()
        viewer.send_signal(signal.SIGINT)
        viewer.communicate(timeout=30)


def test_the_configs_panels_are_the_pages_live_and_for_a_finished_run(
        browser: Any, procs: Processes, tmp_path: Path) -> None:
    cfg = tmp_path / "quad.toml"
    cfg.write_text(QUAD.read_text() + '\n[[live.panels]]\ntitle = "height against reference"\n'
                   'signals = ["plant.z", "controller.z_ref"]\n\n[[live.panels]]\ntitle = "rotors"\n'
                   'signals = ["plant.*inputs"]\n')
    run = tmp_path / "run"
    launcher = procs.start("run", str(cfg), "--set", "run.duration_s=2.0", "--live", "0", "--out", str(run))
    port = served_port(launcher)
    want = ["height against reference", "rotors"]
    page = browser.new_page(viewport={"width": 1300, "height": 900})
    try:
        wait_for(lambda: _opens(page, port), 60, "the page to open")
        page.wait_for_function("hil.charts.length > 0", timeout=120_000)
        assert page.locator(".chart h3").all_inner_texts() == want
        assert page.evaluate("hil.charts[1].u.series.length") == 1 + 4  # t, then the four rotors' inputs
    finally:
        page.close()
    assert launcher.wait(300) == 0, launcher.communicate()
    viewer = procs.start("view", str(run), "--port", "0")
    port = served_port(viewer)
    page = browser.new_page(viewport={"width": 1300, "height": 900})
    try:
        wait_for(lambda: _opens(page, port), 60, "the page to open")
        page.wait_for_function("hil.charts.length > 0")
        assert page.locator(".chart h3").all_inner_texts() == want
    finally:
        page.close()
        viewer.send_signal(signal.SIGINT)
        viewer.communicate(timeout=30)
