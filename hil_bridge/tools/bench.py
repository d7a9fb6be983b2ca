"""``hil bench``: speed figures, each against a baseline measured in the same run.

The machines are shared and noisy, so every figure is printed beside a baseline taken minutes
apart at most: the full lockstep loop against a bare pyzmq ping-pong of the same frame size and
placement; the plant's cost per sub-step against that ping-pong's round trip.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
import timeit
from pathlib import Path

import numpy as np
import zmq

from hil_bridge import config
from hil_bridge.core.records import load_record
from hil_bridge.link.codec import Codec
from hil_bridge.run.cores import PlantCore
from hil_bridge.run.launcher import launch

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "quadrotor-pid.toml"


Y_N, U_N = 12, 4
"""The quadrotor's frames: 12 measurements up, 4 commands down."""


def _answer(codec_y: Codec, codec_u: Codec, raw: bytes) -> bytes:
    """What the controller's side of a bare exchange does: unpack the measurement frame, pack a
    command frame that echoes its send time (no law, no records)."""
    f = codec_y.decode(raw)
    assert not isinstance(f, dict)
    return codec_u.encode(f.tick, f.due, time.monotonic_ns(), f.send_ns, [0.5] * U_N)


def _pong(endpoint: str, cpu: int, n: int) -> None:
    """The far end of the ping-pong: answer ``n + 1`` frames, then exit."""
    if cpu >= 0:
        os.sched_setaffinity(0, {cpu})
    ctx = zmq.Context()
    s = ctx.socket(zmq.ROUTER)
    s.bind(endpoint)
    cy, cu = Codec(Y_N), Codec(U_N)
    for _ in range(n + 1):
        ident, msg = s.recv(), s.recv()
        s.send(ident, zmq.SNDMORE)
        s.send(_answer(cy, cu, msg))
    s.close(linger=1000)
    ctx.term()


def pingpong(cpu_a: int, cpu_b: int, n: int) -> float:
    """Round trips per second of a bare DEALER/ROUTER exchange of the loop's frames, each packed
    and unpacked with the loop's codec on both sides (what a tick cannot do without)."""
    endpoint = f"ipc://{tempfile.gettempdir()}/hil-bench-{os.getpid()}.sock"
    server = subprocess.Popen([sys.executable, "-m", "hil_bridge.tools.bench", "--pong", endpoint,
                               str(cpu_b), str(n)])
    old = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {cpu_a})
        ctx = zmq.Context()
        s = ctx.socket(zmq.DEALER)
        s.connect(endpoint)
        cy, cu, y = Codec(Y_N), Codec(U_N), [0.1] * Y_N
        s.send(cy.encode(0, 0, time.monotonic_ns(), 0, y))
        s.recv()
        t0 = time.perf_counter()
        for k in range(n):
            s.send(cy.encode(k, k, time.monotonic_ns(), 0, y))
            cu.decode(s.recv())
        rate = n / (time.perf_counter() - t0)
        s.close(linger=0)
        ctx.term()
    finally:
        os.sched_setaffinity(0, old)
        server.wait(timeout=30)
    return rate


def _recv(sock: socket.socket, busy: bool) -> bytes:
    if not busy:
        return sock.recv(4096)
    while True:
        try:
            return sock.recv(4096, socket.MSG_DONTWAIT)
        except BlockingIOError:
            continue


def _unix_pong(path: str, cpu: int, n: int, busy: bool) -> None:
    """The far end of the Unix-socket ping-pong: answer ``n + 1`` frames, then exit."""
    os.sched_setaffinity(0, {cpu})
    cy, cu = Codec(Y_N), Codec(U_N)
    with socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET) as s:
        s.connect(path)
        for _ in range(n + 1):
            s.send(_answer(cy, cu, _recv(s, busy)))


def unix_pingpong(cpu_a: int, cpu_b: int, n: int, busy: bool) -> float:
    """Round trips per second of a bare exchange of the loop's frames over the unix transport's
    socket (blocking, or spinning as ``link.busy_poll`` does), packed and unpacked as in
    :func:`pingpong`."""
    path = f"{tempfile.gettempdir()}/hil-bench-{os.getpid()}.unix"
    old = os.sched_getaffinity(0)
    with socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET) as listener:
        listener.bind(path)
        listener.listen(1)
        peer = subprocess.Popen([sys.executable, "-m", "hil_bridge.tools.bench", "--unix-pong", path,
                                 str(cpu_b), str(n), str(int(busy))])
        try:
            conn, _ = listener.accept()
            os.sched_setaffinity(0, {cpu_a})
            cy, cu, y = Codec(Y_N), Codec(U_N), [0.1] * Y_N
            with conn:
                conn.send(cy.encode(0, 0, time.monotonic_ns(), 0, y))
                _recv(conn, busy)
                t0 = time.perf_counter()
                for k in range(n):
                    conn.send(cy.encode(k, k, time.monotonic_ns(), 0, y))
                    cu.decode(_recv(conn, busy))
                rate = n / (time.perf_counter() - t0)
        finally:
            os.sched_setaffinity(0, old)
            peer.wait(timeout=30)
            os.unlink(path)
    return rate


def loop_run(overrides: list[str], mode: str = "lockstep", allow_fail: bool = False,
             live: int | None = None) -> dict[str, object]:
    """One ``hil run`` of the quadrotor in a scratch folder; returns its summary figures (a failed
    run raises, unless ``allow_fail``). ``live``: with the live view served on this port."""
    import json
    cfg = config.load(CONFIG, [f"run.mode={mode!r}", *overrides])
    with tempfile.TemporaryDirectory() as tmp:
        code = launch(cfg, Path(tmp), verbose=False, live=live)
        summary: dict[str, object] = json.loads((Path(tmp) / "summary.json").read_text())
        if code == 0:
            summary["per_tick"] = tick_shares(Path(tmp), float(summary["wall_s"]))  # type: ignore[arg-type]
    if code != 0 and not allow_fail:
        raise RuntimeError(f"benchmark run failed: {summary['exit']}")
    return summary


def tick_shares(run_dir: Path, wall_s: float) -> dict[str, float]:
    """Where a lockstep tick's time went, in mean microseconds per tick, from what the nodes
    record anyway (no timing of its own on the tick path): ``tick`` (wall time / ticks) =
    ``plant`` (its model, board and record: the tick less its round trip) + ``controller`` (its
    law and board, the record's ``compute_ns``) + ``link`` (the rest of the round trip: both
    ends' link calls, the transport, and the waits for the peer's CPU)."""
    plant, ctrl = load_record(run_dir / "plant"), load_record(run_dir / "controller")
    rtt = plant["rtt_ns"]
    rtt = rtt[rtt >= 0]
    tick = wall_s / max(1, len(plant)) * 1e6
    rtt_us, compute_us = float(rtt.mean()) / 1e3, float(ctrl["compute_ns"].mean()) / 1e3
    return {"tick": tick, "plant": tick - rtt_us, "controller": compute_us, "link": rtt_us - compute_us}


def shares_line(shares: dict[str, float], bare_per_s: float) -> str:
    """One row's :func:`tick_shares`, the link's share against the bare exchange's round trip
    (the transport and the two codecs alone, measured in the same run)."""
    bare = 1e6 / bare_per_s
    return (f"per tick {shares['tick']:.1f} us = plant {shares['plant']:.1f} + controller "
            f"{shares['controller']:.1f} + link {shares['link']:.1f} (the bare round trip {bare:.1f}, "
            f"the link's own calls and waits {shares['link'] - bare:+.1f})")


def viewed_run(overrides: list[str], mode: str = "lockstep") -> dict[str, object]:
    """:func:`loop_run` with the live view served and a page's worth of websocket client reading
    everything it sends (in a thread of this process, as a browser would)."""
    import threading

    from websockets.exceptions import WebSocketException
    from websockets.sync.client import connect

    from hil_bridge.run.launcher import free_port
    port, done = free_port(), threading.Event()
    got = [0]

    def page() -> None:
        while not done.is_set():
            try:
                with connect(f"ws://127.0.0.1:{port}/ws", open_timeout=2) as ws:
                    for _ in ws:
                        got[0] += 1
            except (OSError, WebSocketException):
                time.sleep(0.1)

    reader = threading.Thread(target=page, daemon=True)
    reader.start()
    try:
        summary = loop_run(overrides, mode, live=port)
    finally:
        done.set()
        reader.join(10)
    if not got[0]:
        raise RuntimeError("benchmark: the page got nothing from the live view")
    return summary


def live_rows(sim_s: float, rt_s: float, rounds: int) -> None:
    """The live view's cost: lockstep runs with and without a viewer, interleaved; and a 1 kHz
    real-time run each way."""
    print(f"\n11. the live view: lockstep {sim_s:g} s runs with and without a viewer (the view's server and "
          f"a page reading it), interleaved, {rounds} of each")
    speed: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(rounds):
        for viewed in (False, True):
            run = viewed_run if viewed else loop_run
            s = run([f"run.duration_s={sim_s}"])
            speed[viewed].append(float(s["ticks"]) / float(s["wall_s"]))  # type: ignore[arg-type]
    bare, seen = float(np.median(speed[False])), float(np.median(speed[True]))
    print(f"   ticks/s, median: without {bare:.0f} ({', '.join(f'{v:.0f}' for v in speed[False])}); with "
          f"{seen:.0f} ({', '.join(f'{v:.0f}' for v in speed[True])}): {seen / bare:.3f}x "
          f"({'meets' if seen >= 0.95 * bare else 'misses'} the 0.95x goal)")
    for viewed in (False, True):
        s = (viewed_run if viewed else loop_run)([f"run.duration_s={rt_s}"], mode="realtime")
        link: dict[str, float] = s["link"]  # type: ignore[assignment]
        print(f"   real time, 1 kHz, {rt_s:g} s, {'with' if viewed else 'without'} a viewer: miss rate "
              f"{link['miss_rate']:.4f}")


def fifo_allowed() -> bool:
    """Whether this process may ask for SCHED_FIFO (asked in a child, so this one is unchanged)."""
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


def chain_cost_us(n: int) -> tuple[float, float]:
    """Per tick: 12 measurements and 4 commands through ds1104 chains and an impaired link, and
    the same calls with ideal chains (the baseline), in microseconds."""
    from hil_bridge.board.chains import CommandIn, CommandOut, MeasureIn, MeasureOut
    costs = []
    bench = config.load(CONFIG.with_name("quadrotor-pid-ds1104.toml"), ["board.warn_channels=false"])
    for cfg in (bench, config.load(CONFIG)):
        rng = np.random.default_rng(0)
        names_y = list(cfg.measure)
        names_u = list(cfg.command)
        mo = MeasureOut([cfg.measure[k] for k in names_y], cfg.profile, cfg.dt_s, rng)
        mi = MeasureIn([cfg.measure[k] for k in names_y], cfg.profile, cfg.link.up, cfg.substeps,
                       cfg.plant.rate_hz, rng)
        co = CommandOut([cfg.command[k] for k in names_u], cfg.profile)
        ci = CommandIn([cfg.command[k] for k in names_u], cfg.profile, cfg.link.down, cfg.substeps,
                       cfg.plant.rate_hz, [0.0] * 4, rng)
        y, u = [0.1 * i for i in range(12)], [4.7, 0.01, -0.01, 0.001]
        t0 = time.perf_counter()
        for k in range(n):
            mi(k, mo(y))
            ci.receive(k, co(u))
            ci.timeline(k)
        costs.append((time.perf_counter() - t0) / n * 1e6)
    return costs[0], costs[1]


def swarm_seconds(particles: int, sim_s: float) -> tuple[float, float, float]:
    """Seconds to evaluate one swarm of SC-tuning particles: at once in the compiled kernel
    (after one warm-up call, which loads or compiles it), over the tuner's process pool, and one
    after the other through the offline loop in this process; the same positions in all three."""
    from hil_bridge.tools.tune import SwarmEvaluator
    cfg = config.load(CONFIG.with_name("quadrotor-sc.toml"),
                      [f"run.duration_s={sim_s}", "tune.duration_s=0.0"])
    keys = list(cfg.tune.variables)
    lo = np.array([cfg.tune.variables[k][0] for k in keys])
    hi = np.array([cfg.tune.variables[k][1] for k in keys])
    xs = lo + np.random.default_rng(0).random((particles, len(keys))) * (hi - lo)
    times = []
    for workers, batched in ((cfg.tune.workers, True), (cfg.tune.workers, False), (1, False)):
        evaluator = SwarmEvaluator(cfg, workers, batched=batched)
        if batched:
            evaluator(xs[:2])
        t0 = time.perf_counter()
        evaluator(xs)
        times.append(time.perf_counter() - t0)
        evaluator.close()
    return times[0], times[1], times[2]


def tuning_seconds() -> tuple[float, int, int]:
    """Wall time of the shipped SC-PSO tuning (``hil tune configs/quadrotor-sc.toml``), with its
    particles and iterations."""
    from hil_bridge.tools.tune import tune
    cfg = config.load(CONFIG.with_name("quadrotor-sc.toml"))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        tune(cfg, CONFIG.with_name("quadrotor-sc.toml"), quiet=True, out=Path(tmp) / "sc-pso.toml")
        return time.perf_counter() - t0, cfg.tune.particles, cfg.tune.iterations


def scheduler_rates(runs: int, sim_s: float) -> dict[str, float]:
    """Runs per second of a delay sweep's offline runs (the quadrotor, ``sim_s`` each) over the
    local process pool of 2 (one run per task, not flown together) and over a Dask LocalCluster
    of 2 worker processes (``--scheduler local:2``), each warmed up by one batch first; the
    cluster's start-up; and Dask's per-task overhead, from no-op tasks (seconds per task, 2
    workers)."""
    from hil_bridge.tools.scheduler import DaskRunner
    from hil_bridge.tools.sweep import Axis, Runner, SweepSpec, resolve_axes, tasks_of
    spec = resolve_axes(SweepSpec((str(CONFIG),), (Axis("link.up.delay_s", tuple(
        0.001 * i for i in range(runs))),), overrides=(f"run.duration_s={sim_s}",)))
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        tasks = tasks_of(spec, Path(tmp))
        t0 = time.perf_counter()
        dask = DaskRunner("local:2")
        out["start_s"] = time.perf_counter() - t0
        for name, runner in (("pool", Runner(2, batch=False)), ("dask", dask)):  # both: a task a run
            with runner:
                runner.run(tasks[:2], lambda row: None)
                t0 = time.perf_counter()
                runner.run(tasks, lambda row: None)
                out[name] = len(tasks) / (time.perf_counter() - t0)
                if name == "dask":
                    n = 400
                    dask.map(abs, range(20))
                    t0 = time.perf_counter()
                    dask.map(abs, range(n))
                    out["overhead_s"] = (time.perf_counter() - t0) / n * 2
    return out


STUDY_GOALS = {"sweep": 10.0, "tune_s": 60.0}
"""Study goals (issue 14): a 30-run delay/jitter sweep of the 20 s helix at least 10 times faster
flown at once than over the per-run process pool; SC tuned over the DS1104 bench (30 x 50) in
60 s at most."""


def sweep_seconds(workers: int) -> tuple[float, float, int]:
    """Wall seconds of the runs of a 30-run delay/jitter sweep of the 20 s helix (the PID
    cascade, ``link.up.delay_s`` x ``link.up.jitter_s``, uniform), as ``hil sweep`` runs them
    (records, summaries, rows; not the plots): over the per-run process pool of ``workers``
    through the Python loop (as before the compiled bench), then flown at once (compiled, on
    ``workers`` threads, after a warm-up call). Also returns how many rows the two share."""
    from hil_bridge.tools import sweep as sw
    spec = sw.SweepSpec((str(CONFIG),), (sw.parse_grid("link.up.delay_s=0:0.004:5"),
                                         sw.parse_grid("link.up.jitter_s=0:0.0025:6")), 1, (), None,
                        "offline", ())
    times, rows = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for name, python in (("pool", True), ("at-once", False)):
            tasks = sw.tasks_of(spec, Path(tmp) / name)
            got: list[dict[str, object]] = []
            os.environ["HIL_PYTHON_LOOP"] = "1" if python else "0"
            try:
                with sw.Runner(workers) as runner:
                    if not python:
                        runner.run(sw.tasks_of(spec, Path(tmp) / "warm")[:2], lambda row: None)
                    t0 = time.perf_counter()
                    runner.run(tasks, got.append)
                    times.append(time.perf_counter() - t0)
            finally:
                del os.environ["HIL_PYTHON_LOOP"]
            rows.append({int(str(r["run"])): r for r in got})
    same = sum(1 for k, r in rows[0].items() if rows[1].get(k) == r)
    return times[0], times[1], same


def tune_ds1104_seconds(workers: int) -> tuple[float, float, int, int]:
    """Wall seconds of ``hil tune configs/quadrotor-sc-ds1104.toml`` (the compiled swarm over the
    DS1104 bench), and of one of its swarm evaluations over the per-run process pool of
    ``workers`` (the Python loop), with its particles and iterations."""
    from hil_bridge.tools.tune import SwarmEvaluator, tune
    path = CONFIG.with_name("quadrotor-sc-ds1104.toml")
    cfg = config.load(path)
    keys = list(cfg.tune.variables)
    lo = np.array([cfg.tune.variables[k][0] for k in keys])
    hi = np.array([cfg.tune.variables[k][1] for k in keys])
    xs = lo + np.random.default_rng(0).random((cfg.tune.particles, len(keys))) * (hi - lo)
    os.environ["HIL_PYTHON_LOOP"] = "1"
    try:
        pool = SwarmEvaluator(cfg, workers, batched=False)
        t0 = time.perf_counter()
        pool(xs)
        one_pool = time.perf_counter() - t0
        pool.close()
    finally:
        del os.environ["HIL_PYTHON_LOOP"]
    SwarmEvaluator(cfg, workers)(xs[:2])  # loads the compiled swarm kernel
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        tune(cfg, path, quiet=True, out=Path(tmp) / "sc-pso-ds1104.toml")
        wall = time.perf_counter() - t0
    return wall, one_pool, cfg.tune.particles, cfg.tune.iterations


def study_rows(workers: int = 2) -> None:
    print(f"\n10. studies over impairments, flown at once (compiled) against the per-run process pool "
          f"({workers} workers, the Python loop), same run")
    pool, at_once, same = sweep_seconds(workers)
    ratio = pool / at_once
    print(f"   30-run delay/jitter sweep of the 20 s helix (quadrotor-pid, link.up.delay_s x jitter_s): "
          f"pool {pool:.2f} s, at once {at_once:.2f} s, {ratio:.1f}x (rows equal: {same}/30); "
          f"goal >= {STUDY_GOALS['sweep']:g}x: {'met' if ratio >= STUDY_GOALS['sweep'] else 'NOT MET'}")
    wall, one_pool, particles, iterations = tune_ds1104_seconds(workers)
    evaluations = iterations + 1
    print(f"   SC tuned over the DS1104 bench ({particles} x {iterations}, 10 s helix): {wall:.1f} s "
          f"(one swarm over the pool: {one_pool:.1f} s, so about {one_pool * evaluations:.0f} s for the "
          f"{evaluations} swarms); goal <= {STUDY_GOALS['tune_s']:g} s: "
          f"{'met' if wall <= STUDY_GOALS['tune_s'] else 'NOT MET'}")
    print(f"   load average while measured: {', '.join(f'{v:.2f}' for v in os.getloadavg())}")


def plant_cost_us(n: int) -> float:
    cfg = config.load(CONFIG)
    core = PlantCore(cfg)
    x, u = core.model.initial_state(), [4.77, 0.0, 0.0, 0.0]
    return timeit.timeit(lambda: core.model.advance(x, u, 3), number=n) / n / cfg.substeps * 1e6


LOCKSTEP_GOAL = 0.5
"""Issue 17: the lockstep loop at half its bare exchange's rate at least (ZeroMQ and the blocking
unix socket, both nodes on one CPU), and the filter over the busy-polling unix socket at 1.5x
real time (:data:`FILTER_GOAL`)."""
FILTER_GOAL = 1.5


def lockstep_rows(n_pp: int, sim_s: float, same: int, other: int) -> None:
    """Section 1: the quadrotor's lockstep loop against a bare exchange of its frames over the same
    transport and placement, each row right after its bare exchange; then where a tick went."""
    print("\n1. lockstep loop (quadrotor + PID + records) against a bare ping-pong of its frames (packed and "
          "unpacked), same transport and placement, same run")
    print(f"   {'transport':<24}{'ping-pong /s':>14}{'loop ticks /s':>15}{'ratio':>8}{'x real time':>13}")
    unix = ['link.transport="unix"']
    rows: list[tuple[str, list[str], bool, int]] = [
        ("zmq same-cpu", ['run.placement="same-cpu"'], False, same),
        ("zmq split", ['run.placement="split"'], False, other),
        ("unix blocking same-cpu", [*unix, 'run.placement="same-cpu"'], False, same),
        ("unix busy-poll split", [*unix, "link.busy_poll=true", 'run.placement="split"'], True, other)]
    for name, overrides, busy, cpu_a in rows:
        if cpu_a == same and "split" in name:
            continue  # one CPU: no split rows
        unix_row = name.startswith("unix")
        pp = unix_pingpong(cpu_a, same, n_pp, busy) if unix_row else pingpong(cpu_a, same, n_pp)
        s = loop_run([f"run.duration_s={sim_s}", *overrides])
        ticks_s = float(s["ticks"]) / float(s["wall_s"])  # type: ignore[arg-type]
        goal = ""
        if name in ("zmq same-cpu", "unix blocking same-cpu"):
            goal = f"  goal >= {LOCKSTEP_GOAL:g}: {'met' if ticks_s / pp >= LOCKSTEP_GOAL else 'NOT MET'}"
        print(f"   {name:<24}{pp:>14.0f}{ticks_s:>15.0f}{ticks_s / pp:>8.2f}{ticks_s / 1000:>13.1f}{goal}")
        shares = s["per_tick"]
        assert isinstance(shares, dict)
        print(f"   {'':<24}{shares_line(shares, pp)}")


def filter_runs(sim_s: float) -> dict[str, float]:
    """Wall seconds of ``sim_s`` of the filter under SC (20 kHz control, 1 us sub-steps, switching
    instants through the PWM unit): offline through the compiled loop (``lane``) and the Python
    loop (``loop``); in lockstep over ZeroMQ (``zmq``, same CPU) and over the unix transport
    busy-polling on split CPUs (``unix``); and the bare ping-pongs of each (round trips /s)."""
    import json

    from hil_bridge.run.cores import simulate
    from hil_bridge.run.launcher import write_config
    cfg = config.load(CONFIG.with_name("sapf-sc.toml"), [f"run.duration_s={sim_s}"])
    out: dict[str, float] = {}
    for name, python_loop in (("lane", "0"), ("loop", "1")):
        os.environ["HIL_PYTHON_LOOP"] = python_loop
        try:
            with tempfile.TemporaryDirectory() as tmp:
                write_config(cfg, Path(tmp))
                out[name] = simulate(cfg, Path(tmp)).wall_s
        finally:
            del os.environ["HIL_PYTHON_LOOP"]
    unix = ['link.transport="unix"', "link.busy_poll=true", 'run.placement="split"']
    for name, overrides in (("zmq", []), ("unix", unix)):
        run_cfg = config.load(CONFIG.with_name("sapf-sc.toml"), [f"run.duration_s={sim_s}", *overrides])
        with tempfile.TemporaryDirectory() as tmp:
            if launch(run_cfg, Path(tmp), verbose=False) != 0:
                raise RuntimeError(f"the filter's lockstep benchmark run over {name} failed")
            out[name] = float(json.loads((Path(tmp) / "summary.json").read_text())["wall_s"])
            for part, us in tick_shares(Path(tmp), out[name]).items():
                out[f"{name}_{part}"] = us
    cpus = sorted(os.sched_getaffinity(0))
    out["zmq_pingpong"] = pingpong(cpus[-1], cpus[-1], 5000)
    out["unix_pingpong"] = unix_pingpong(cpus[0], cpus[-1], 20000, busy=True)
    return out


def filter_rows(f_s: float) -> None:
    """Section 6: the filter offline and in lockstep over both transports, against real time."""
    f = filter_runs(f_s)
    print(f"\n6. the shunt active filter (SC), {f_s:g} s at 20 kHz control and 1 us sub-steps, against "
          "real time")
    print(f"   offline {f['lane']:.2f} s ({f_s / f['lane']:.1f}x real time) in the compiled loop, against "
          f"{f['loop']:.2f} s in the Python loop ({f['loop'] / f['lane']:.1f} times slower)")
    for name, what in (("zmq", "ZeroMQ, same CPU"), ("unix", "unix socket, busy-polling on split CPUs")):
        print(f"   lockstep over {what}: {f[name]:.2f} s ({f_s / f[name]:.2f}x real time; "
              f"{f_s * 20000 / f[name]:.0f} ticks/s against its bare ping-pong's {f[name + '_pingpong']:.0f} "
              "round trips/s)")
        shares = {k: f[f"{name}_{k}"] for k in ("tick", "plant", "controller", "link")}
        met = "met" if f_s / f[name] >= FILTER_GOAL else "NOT MET"
        goal = f"; goal >= {FILTER_GOAL:g}x real time: {met}" if name == "unix" else ""
        print(f"     {shares_line(shares, f[name + '_pingpong'])}{goal}")


GOALS = {(1000, "zmq"): (0.1, 1.2), (10000, "unix"): (0.5, None)}
"""Real-time goals against the bare loop: (rate, carrier) -> (misses at most the bare loop's plus
this many percentage points, p99 lateness at most this many times the bare loop's, or None)."""


def bare_figures(rate: int, ticks: int, spin_us: int, cpu: int, priority: int = 0) -> dict[str, float]:
    """:func:`hil_bridge.run.clock.bare_loop` in this process, pinned to ``cpu`` (and at SCHED_FIFO
    ``priority`` if not 0) as a node would be: p50/p99/max lateness (us), missed ticks, miss rate."""
    from hil_bridge.run.clock import bare_loop, bare_missed
    old_cpus, old_policy = os.sched_getaffinity(0), os.sched_getscheduler(0)
    try:
        if cpu >= 0:
            os.sched_setaffinity(0, {cpu})
        if priority:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        late = bare_loop(rate, ticks, spin_us * 1000)
    finally:
        if priority:
            os.sched_setscheduler(0, old_policy, os.sched_param(0))
        os.sched_setaffinity(0, old_cpus)
    v = np.frombuffer(late, dtype=np.int64) / 1000.0
    p50, p99 = np.percentile(v, [50, 99])
    missed = bare_missed(late, rate)
    return {"p50_us": float(p50), "p99_us": float(p99), "max_us": float(v.max()), "missed": missed,
            "miss_rate": missed / ticks}


def against_bare(rate: int, carrier: str, node_p99_us: float, node_miss: float, bare_p99_us: float,
                 bare_miss: float) -> str:
    """The nodes against the bare loop (p99 as a ratio, misses as a difference in percentage
    points), with the goal for this rate and carrier and whether it is met."""
    ratio = node_p99_us / bare_p99_us if bare_p99_us > 0 else float("inf")
    pp = (node_miss - bare_miss) * 100.0
    text = f"p99 {ratio:.2f}x the bare loop's, misses {pp:+.3f} pp"
    goal = GOALS.get((rate, carrier))
    if goal is None:
        return text + " (no goal)"
    max_pp, max_ratio = goal
    met = pp <= max_pp and (max_ratio is None or ratio <= max_ratio)
    want = f"misses <= bare + {max_pp:g} pp" + (f", p99 <= {max_ratio:g}x bare" if max_ratio else "")
    return f"{text}; goal {want}: {'met' if met else 'NOT MET'}"


def realtime_rows(rt_s: float, same: int, other: int) -> None:
    """Section 2: real-time runs at 1 and 10 kHz over ZeroMQ and 10 and 20 kHz over unix, each
    right after a bare pacing loop of as many ticks on the plant's CPU, and the nodes against it."""
    spin_us = config.load(CONFIG).run.spin_us
    print(f"\n2. realtime pacing, {rt_s:g} s each (ZeroMQ: both nodes on CPU {same}; unix: busy-polling "
          f"on split CPUs); lateness of the tick start; run.spin_us = {spin_us}; each row after a bare "
          "loop (the same sleep-then-spin, no I/O, one process on the plant's CPU, as many ticks)")
    print(f"   {'rate':<8}{'scheduling':<18}{'loop':<7}{'p50 us':>9}{'p99 us':>10}{'max us':>11}"
          f"{'missed':>9}{'miss rate':>11}")
    policies = [("ordinary", 0)] + ([("SCHED_FIFO 50", 50)] if fifo_allowed() else [])
    unix = ['link.transport="unix"', "link.busy_poll=true", 'run.placement="split"']
    rows: list[tuple[int, str, int, list[str]]] = [(rate, policy, prio, []) for rate in (1000, 10000)
                                                   for policy, prio in policies]
    rows += [(rate, "unix, ordinary", 0, unix) for rate in (10000, 20000)]
    for rate, policy, prio, extra in rows:
        carrier = "unix" if extra else "zmq"
        ticks = round(rt_s * rate)
        # A SCHED_FIFO loop that never sleeps (spinning a whole period or more) is throttled by the
        # kernel (sched_rt_runtime_us: 50 ms of every second at the default), which would be the
        # figure measured: at a real-time priority both loops spin half a period at most.
        spin = min(spin_us, 1_000_000 // rate // 2) if prio else spin_us
        bare = bare_figures(rate, ticks, spin, other if extra else same, prio)
        s = loop_run([f"run.duration_s={rt_s}", f"run.control_rate_hz={rate}", f"plant.rate_hz={rate}",
                      f"plant.rt_priority={prio}", f"controller.rt_priority={prio}", f"run.spin_us={spin}",
                      *extra], mode="realtime", allow_fail=True)
        link, end = s["link"], s["exit"]
        assert isinstance(link, dict) and isinstance(end, dict)
        late = link["lateness"]
        print(f"   {rate:<8}{policy:<18}{'bare':<7}{bare['p50_us']:>9.1f}{bare['p99_us']:>10.1f}"
              f"{bare['max_us']:>11.1f}{bare['missed']:>9}{bare['miss_rate']:>11.3%}")
        print(f"   {'':<26}{'nodes':<7}{late['p50_us']:>9.1f}{late['p99_us']:>10.1f}"
              f"{late['max_us']:>11.1f}{link['missed']:>9}{link['miss_rate']:>11.3%}")
        print(f"   {'':<26}" + against_bare(rate, carrier, late["p99_us"], link["miss_rate"], bare["p99_us"],
                                           bare["miss_rate"]))
        if spin != spin_us:
            print(f"   {'':<26}(both loops spun {spin} us, half a period: see the comment in realtime_rows)")
        if end["code"] != 0:  # its ticks were run and recorded; say how it ended
            print(f"   {'':<26}(the run ended with exit {end['code']}: {end['reason']})")
    if not fifo_allowed():
        print("   (SCHED_FIFO refused here: rows with a real-time priority were left out)")


STARTUP_GOALS: dict[str, tuple[str, float]] = {"check": ("over", 0.3), "compare": ("over", 0.3),
                                               "sim": ("total", 0.8)}
"""Start-up goals (issue 13): ``hil check`` and ``hil compare`` at most 0.3 s more than the bare
interpreter (``python -c pass``); ``hil sim`` of the quadrotor, numba's cache warm, done in 0.8 s."""


def startup_seconds(rounds: int) -> dict[str, tuple[float, float]]:
    """Median (wall s, CPU s) of each command, each round a fresh process of each in turn, so that
    a change in the machine's load falls on all of them alike. ``sim`` runs once unmeasured
    first: what is measured is a warm start (compiled kernels loaded from numba's cache, modules
    from their bytecode: ``PYTHONDONTWRITEBYTECODE``, which some shells and CI set, is taken out
    of the commands' environment, as an installed package has its bytecode written)."""
    import resource
    import statistics

    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}

    hil = Path(sys.executable).with_name("hil")
    cli = [str(hil)] if hil.exists() else [sys.executable, "-m", "hil_bridge.cli"]
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in ("bare", "check", "compare", "sim")}
    with tempfile.TemporaryDirectory() as tmp:
        def timed(name: str, args: list[str]) -> None:
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            done = subprocess.run(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
            wall = time.perf_counter() - t0
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            if done.returncode != 0:
                raise RuntimeError(f"{' '.join(args)}: exit {done.returncode}: {done.stderr.strip()}")
            cpu = after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
            times[name].append((wall, cpu))

        sim = [*cli, "sim", str(CONFIG), "--out"]
        subprocess.run([*sim, f"{tmp}/warm"], stdout=subprocess.DEVNULL, check=True, env=env)
        subprocess.run([*cli, "compare", f"{tmp}/warm", f"{tmp}/warm"], stdout=subprocess.DEVNULL, env=env)
        for i in range(rounds):
            timed("bare", [sys.executable, "-c", "pass"])
            timed("check", [*cli, "check", str(CONFIG)])
            timed("compare", [*cli, "compare", f"{tmp}/warm", f"{tmp}/warm"])
            timed("sim", [*sim, f"{tmp}/sim-{i}"])
    return {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v))
            for k, v in times.items()}


def startup_verdicts(medians: dict[str, tuple[float, float]]) -> list[str]:
    """One line per command: its median wall time, against the bare interpreter's, and its goal."""
    bare = medians["bare"][0]
    lines = [f"   {'python -c pass':<16}{bare:>8.3f} s (cpu {medians['bare'][1]:.3f} s)"]
    for name, (kind, limit) in STARTUP_GOALS.items():
        wall, cpu = medians[name]
        figure = wall - bare if kind == "over" else wall
        goal = f"<= bare + {limit:g} s" if kind == "over" else f"<= {limit:g} s"
        lines.append(f"   {'hil ' + name:<16}{wall:>8.3f} s (cpu {cpu:.3f} s), {wall - bare:+.3f} s over "
                     f"bare, {wall / bare:.1f}x; goal {goal}: {'met' if figure <= limit else 'NOT MET'}")
    return lines


def startup_rows(rounds: int) -> None:
    print(f"\n7. start-up: each command in a fresh process against the bare interpreter, median of {rounds}")
    print(f"   (hil check and hil sim: {CONFIG.name}, its whole flight offline, numba's cache warm; "
          "hil compare: two of its runs)")
    for line in startup_verdicts(startup_seconds(rounds)):
        print(line)


def main(quick: bool = False, only: str | None = None) -> int:
    cpus = sorted(os.sched_getaffinity(0))
    same, other = cpus[-1], cpus[0]
    n_pp = 2000 if quick else 20000
    sim_s = 1.0 if quick else 10.0
    rt_s = 1.0 if quick else 20.0
    if only == "realtime":
        realtime_rows(rt_s, same, other)
        return 0
    if only == "lockstep":
        lockstep_rows(n_pp, sim_s, same, other if len(cpus) > 1 else same)
        return 0
    if only == "filter":
        filter_rows(0.2 if quick else 2.0)
        return 0
    if only == "startup":
        startup_rows(3 if quick else 7)
        return 0
    if only == "studies":
        study_rows()
        return 0
    if only == "live":
        live_rows(sim_s, rt_s, 1 if quick else 3)
        return 0
    print(f"hil bench ({'quick' if quick else 'full'}): {len(cpus)} CPUs, python {sys.version.split()[0]}")

    lockstep_rows(n_pp, sim_s, same, other if len(cpus) > 1 else same)

    realtime_rows(rt_s, same, other)

    chains, ideal = chain_cost_us(2000 if quick else 20000)
    print("\n3. board chains, 16 signals (12 measurements, 4 commands; ds1104 converters, delay + jitter)")
    print(f"   {chains:.1f} us per tick against {ideal:.1f} us with ideal chains: "
          f"{chains - ideal:.1f} us added")

    at_once, pool, serial = swarm_seconds(30 if not quick else 4, 10.0 if not quick else 1.0)
    print(f"\n4. a swarm of {30 if not quick else 4} SC-tuning particles, {10 if not quick else 1} s "
          "helix each, against one after the other through the offline loop")
    print(f"   one after the other {serial:.2f} s; process pool {pool:.2f} s ({serial / pool:.2f} times "
          f"faster); compiled swarm kernel {at_once:.2f} s ({serial / at_once:.1f} times faster)")
    if not quick:
        wall, particles, iterations = tuning_seconds()
        print(f"   the shipped SC-PSO tuning ({particles} particles, {iterations} iterations, 10 s helix): "
              f"{wall:.1f} s")

    pp = pingpong(same, same, n_pp)
    cost = plant_cost_us(2000 if quick else 20000)
    print("\n5. plant cost (quadrotor, RK4) per sub-step, against the same-CPU ping-pong round trip")
    print(f"   {cost:.2f} us per sub-step = {cost * pp / 1e6:.3f} round trips ({1e6 / pp:.1f} us each)")

    filter_rows(0.2 if quick else 2.0)

    startup_rows(3 if quick else 7)

    from hil_bridge.tools.px4_bench import px4_rows
    print("\n8. PX4 SITL in lockstep against our plant, against a minimal simulator (no physics), same run")
    for line in px4_rows(os.environ.get("PX4_SITL_DIR"), quick):
        print(line)

    runs, run_s = (6, 0.5) if quick else (30, 5.0)
    d = scheduler_rates(runs, run_s)
    print(f"\n9. a {runs}-run delay sweep ({run_s:g} s helix each, offline) over the local pool of 2 "
          "processes and over a Dask LocalCluster of 2 workers (--scheduler local:2)")
    print(f"   pool {d['pool']:.2f} runs/s; Dask {d['dask']:.2f} runs/s ({d['dask'] / d['pool']:.2f} of the "
          f"pool's); per-task overhead {d['overhead_s'] * 1e3:.2f} ms (no-op tasks on 2 workers); "
          f"the cluster started in {d['start_s']:.1f} s")
    live_rows(sim_s, rt_s, 1 if quick else 3)
    if not quick:
        study_rows()
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--pong":
        _pong(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
    elif len(sys.argv) == 6 and sys.argv[1] == "--unix-pong":
        _unix_pong(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5] == "1")
    else:
        only = next((o for o in ("lockstep", "realtime", "filter", "startup", "studies")
                     if f"--{o}" in sys.argv), None)
        sys.exit(main(quick="--quick" in sys.argv, only=only))
