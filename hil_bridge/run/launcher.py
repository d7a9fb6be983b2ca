"""``hil run``: start the plant and the controller, supervise them, and summarise the run."""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import FrameType

import tomli_w

from hil_bridge.analysis.summary import format_summary, summarize
from hil_bridge.config import Config
from hil_bridge.core.errors import ConfigError
from hil_bridge.core.exits import Exit
from hil_bridge.core.records import EventLog, record_rows
from hil_bridge.link.auth import RUN_SECRET_ENV, new_run_secret
from hil_bridge.link.base import EndpointError
from hil_bridge.link.endpoints import ensure_endpoint_free, peer_endpoint
from hil_bridge.run.clock import PlacementError, check_cpu

START_FAILURES = frozenset({int(Exit.CONFIG), int(Exit.ENDPOINT)})
"""Exit codes of a node that failed before it could reach its peer."""

GRACE_S = 3.0
"""After one node fails, how long beyond the link timeout the other may take to notice."""

VIEW_START_S = 20.0
"""How long ``hil run --live`` waits for the view's server to listen before starting the nodes
anyway (the page then misses the first rows)."""


def new_run_dir(cfg: Config, out: str | None) -> Path:
    """``out`` if given (refused if it already holds a run), else a fresh folder under run.out_dir.

    A folder that cannot be made is a ConfigError naming ``--out`` or ``run.out_dir``."""
    if out is not None:
        path = Path(out)
        try:
            if path.exists() and any(path.iterdir()):
                raise ConfigError(cfg.source, "--out", f"expected an empty or new folder; {path} "
                                  "already holds files")
            path.mkdir(parents=True, exist_ok=True)
        except (OSError, ValueError) as exc:  # ValueError: a NUL in the path
            raise ConfigError(cfg.source, "--out", f"expected a folder that can be made; {path}: "
                              f"{getattr(exc, 'strerror', None) or exc}") from None
        return path
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(cfg.run.out_dir) / f"{cfg.run.name}-{stamp}"
    path, n = base, 1
    try:
        while path.exists():
            n += 1
            path = base.with_name(f"{base.name}-{n}")
        path.mkdir(parents=True)
    except OSError as exc:
        raise ConfigError(cfg.source, "run.out_dir", f"expected a folder where run folders can be made; "
                          f"{path}: {exc.strerror or exc}") from None
    return path


def write_config(cfg: Config, run_dir: Path) -> Path:
    path = run_dir / "config.toml"
    with open(path, "wb") as f:
        tomli_w.dump(dict(cfg.resolved), f)
    return path


def auto_endpoint(cfg: Config, private: bool) -> str:
    if cfg.link.endpoint != "auto":
        return cfg.link.endpoint
    if cfg.link.transport == "ardupilot":  # ArduPilot's JSON port for a lone plant (instance 0)
        if not private:
            return "udpin:127.0.0.1:9002"
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            return f"udpin:127.0.0.1:{probe.getsockname()[1]}"
    if cfg.link.transport == "mavlink":  # PX4's port for a lone plant; a free loopback port for hil run
        if not private:
            return "tcp:127.0.0.1:4560"
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            return f"tcp:127.0.0.1:{probe.getsockname()[1]}"
    scheme, suffix = ("unix://", ".unix") if cfg.link.transport == "unix" else ("ipc://", ".sock")
    if private:  # in a directory of its own, mode 0700: no other user can reach the socket file
        folder = tempfile.mkdtemp(prefix="hil-")
        atexit.register(shutil.rmtree, folder, ignore_errors=True)  # if launch returns before its run
        return f"{scheme}{folder}/link{suffix}"
    return f"{scheme}/tmp/hil-{cfg.run.name}{suffix}"


def placement(cfg: Config) -> dict[str, int]:
    """The CPU of each node: its own ``cpu`` if set, else what ``run.placement`` says."""
    cpus = sorted(os.sched_getaffinity(0))
    auto = {"same-cpu": (cpus[-1], cpus[-1]), "split": (cpus[0], cpus[-1]), "os": (-1, -1)}
    plant_auto, ctrl_auto = auto[cfg.run.placement]
    return {"plant": cfg.plant.cpu if cfg.plant.cpu >= 0 else plant_auto,
            "controller": cfg.controller.cpu if cfg.controller.cpu >= 0 else ctrl_auto}


def _describe_exit(code: int) -> str:
    if code < 0:
        return f"killed by {signal.Signals(-code).name}"
    return f"exit {code}"


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def view_listener(port: int) -> socket.socket:
    """A listening socket on 127.0.0.1:``port`` (0: one the kernel picks) for the live view's
    server: bound here and handed to it, so that no other process can take the port between its
    choice and the server's start (OSError: the port is taken)."""
    sock = socket.socket()
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", port))
        sock.listen(128)
    except OSError:
        sock.close()
        raise
    return sock


def _answers_http(port: int) -> bool:
    """Whether an HTTP server (not merely a listening socket) answers on 127.0.0.1:``port``."""
    with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=1.0) as probe:
        probe.sendall(b"HEAD /panels HTTP/1.0\r\n\r\n")
        return probe.recv(5) == b"HTTP/"
    return False


def start_view(run_dir: Path, listener: socket.socket, env: dict[str, str], node_cpus: set[int],
               verbose: bool = True) -> tuple[str, subprocess.Popen[bytes]]:
    """The live view's server (``hil watch``) on ``listener`` (:func:`view_listener`), reading
    the nodes' taps under a private folder, with the panels of the run's ``config.toml``: (the
    tap prefix, the server's process). It runs on the CPUs the nodes are not placed on, where
    there are any (its work is the page's, not the loop's)."""
    folder = tempfile.mkdtemp(prefix="hil-tap-")
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    prefix = f"ipc://{folder}/tap"
    port = int(listener.getsockname()[1])
    cmd = [sys.executable, "-m", "hil_bridge.cli", "watch", prefix, "--listen-fd", str(listener.fileno()),
           "--exit-with", str(os.getpid()),  # in a session of its own: it must not outlive the launcher
           "--config", str(run_dir / "config.toml")]
    with open(run_dir / "view.log", "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env=env, pass_fds=(listener.fileno(),))
    listener.close()  # the server's now
    free = set(os.sched_getaffinity(0)) - node_cpus
    if free and -1 not in node_cpus:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(proc.pid, free)
    # Up before the nodes start: the page gets the run from its first rows, and the server's own
    # start-up (its imports, a second of CPU) is not paid while the loop runs.
    give_up = time.monotonic() + VIEW_START_S
    while proc.poll() is None and time.monotonic() < give_up and not _answers_http(port):
        time.sleep(0.05)
    if verbose:
        print(f"live view: http://127.0.0.1:{port}/", flush=True)
    return prefix, proc


def stop_view(proc: subprocess.Popen[bytes], prefix: str) -> None:
    """The view's server told to stop once the nodes said their last (bounded: then killed)."""
    time.sleep(0.3)  # the nodes' last state reaches the pages
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    shutil.rmtree(os.path.dirname(prefix[len("ipc://"):]), ignore_errors=True)


def launch(cfg: Config, run_dir: Path, verbose: bool = True, live: int | None = None) -> int:
    """Run both nodes to the end; returns the exit code of ``hil run``. ``live``: serve the live
    view on this port of 127.0.0.1 (0: a free one) while the run goes."""
    config_path = write_config(cfg, run_dir)
    endpoint = auto_endpoint(cfg, private=True)
    cpus = placement(cfg)
    try:
        ensure_endpoint_free(endpoint)
        if cfg.link.transport == "mavlink":
            peer_endpoint(endpoint)  # refuses a serial port here, before anything starts
    except EndpointError as exc:
        print(f"hil run: {exc}; nothing was started", file=sys.stderr)
        return int(Exit.ENDPOINT)
    try:
        for role, cpu in cpus.items():
            check_cpu(role, cpu)
    except PlacementError as exc:
        print(f"hil run: {exc}; nothing was started", file=sys.stderr)
        return int(Exit.CONFIG)
    events = EventLog(run_dir / "events.jsonl", "launcher")
    events.emit("launch", endpoint=endpoint, placement=cpus, mode=cfg.run.mode)
    procs: dict[str, subprocess.Popen[bytes]] = {}
    # Both nodes prove this secret to each other in the handshake (hil_bridge/auth.py); it goes
    # through their environment, which only this user's processes can read, not their command line.
    env = {**os.environ, RUN_SECRET_ENV: new_run_secret()}
    interrupted: list[tuple[str, float]] = []
    view: tuple[str, subprocess.Popen[bytes]] | None = None
    if live is not None:
        try:
            listener = view_listener(live)
        except OSError as exc:
            print(f"hil run: --live {live}: expected a free port on 127.0.0.1: {exc.strerror}; nothing was "
                  "started", file=sys.stderr)
            return int(Exit.ENDPOINT)
        view = start_view(run_dir, listener, {k: v for k, v in env.items() if k != RUN_SECRET_ENV},
                          set(cpus.values()), verbose)
        events.emit("live_view", pid=view[1].pid)

    def forward(signum: int, frame: FrameType | None) -> None:
        interrupted.append((signal.Signals(signum).name, time.monotonic()))
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)

    # Handlers first, so a Ctrl-C during start-up reaches the children too.
    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    first_failure: tuple[str, int] | None = None
    failed_at = 0.0
    signalled: dict[str, signal.Signals] = {}  # the last signal sent to each node: each sent once
    try:
        for role in ("plant", "controller"):
            if interrupted:
                break
            mine = endpoint
            if role == "controller" and cfg.link.transport == "mavlink":
                mine = peer_endpoint(endpoint)  # the other end of a UDP pair
            cmd = [sys.executable, "-m", "hil_bridge.cli", role, str(config_path), "--out", str(run_dir),
                   "--endpoint", mine, "--cpu", str(cpus[role]), "--quiet"]
            if view is not None:
                cmd += ["--tap", view[0]]
            with open(run_dir / f"{role}.log", "wb") as log:
                procs[role] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                               stdin=subprocess.DEVNULL, start_new_session=True, env=env)
        while any(p.poll() is None for p in procs.values()):
            time.sleep(0.02)
            for role, p in procs.items():
                rc = p.poll()
                if rc is not None and rc != 0 and first_failure is None:
                    first_failure, failed_at = (role, rc), time.monotonic()
                    events.emit("child_failed", role=role, status=_describe_exit(rc))
                    if rc in START_FAILURES:  # it never reached its peer: stop the other at once
                        for other in procs.values():
                            if other.poll() is None:
                                other.send_signal(signal.SIGINT)
            # Bounded: a node that does not stop by itself after its peer failed, or after an
            # interrupt, gets one SIGTERM, then after a grace period one SIGKILL. (A signal sent
            # again and again would restart the node's every wait and keep it from its stop flag.)
            waited = time.monotonic() - (interrupted[0][1] if interrupted else failed_at)
            patience = GRACE_S if interrupted else cfg.link.timeout_s + GRACE_S
            if (first_failure or interrupted) and waited > patience:
                for role, p in procs.items():
                    want = signal.SIGKILL if waited > patience + GRACE_S else signal.SIGTERM
                    if p.poll() is None and signalled.get(role) != want:
                        signalled[role] = want
                        events.emit("child_stopped", role=role, signal=want.name,
                                    why="it did not stop by itself")
                        p.send_signal(want)
    finally:
        if view is not None:
            stop_view(view[1], view[0])
        for s, h in old.items():
            signal.signal(s, h)
        private = endpoint.partition("://")[2] if cfg.link.endpoint == "auto" else ""
        if private:  # the run's own socket folder (auto_endpoint), not left until this process exits
            shutil.rmtree(os.path.dirname(private), ignore_errors=True)

    for role, p in procs.items():
        _node_left(run_dir, role, p.returncode)
    code, reason = int(Exit.OK), "completed"
    nodes = {r: _node_reason(run_dir, r) for r in procs}
    if interrupted:
        code, reason = int(Exit.INTERRUPTED), f"interrupted by {interrupted[0][0]}"
    elif first_failure is not None:
        role, rc = cause({r: p.returncode for r, p in procs.items()}, first_failure)
        why = nodes[role] if rc > 0 and nodes[role] else _describe_exit(rc)
        others = "".join(f"; {r}: {n}" for r, n in nodes.items() if r != role and n)
        code = rc if rc > 0 else int(Exit.FAILED)
        reason = f"the {role} process failed ({_describe_exit(rc)}): {why}{others}"
    summary = summarize(run_dir, cfg.run.mode, cfg.run.control_rate_hz, cfg.run.name, cfg.hash,
                        verdict=(code, reason))
    events.emit("done", code=code, reason=reason)
    if verbose:
        print(format_summary(summary))
        print(f"run folder: {run_dir}")
    if code != 0:
        print(f"hil run: {reason}\n  records kept in {run_dir}", file=sys.stderr)
    return code


def cause(codes: dict[str, int | None], first: tuple[str, int]) -> tuple[str, int]:
    """The node whose failure ended the run: one killed by a signal, else one that failed for a
    reason of its own (not merely because its peer stopped), else the first to fail."""
    for wanted in (lambda c: c < 0, lambda c: c not in (0, int(Exit.PEER_LOST))):
        for role, code in codes.items():
            if code is not None and wanted(code):
                return role, code
    return first


def _node_left(run_dir: Path, role: str, rc: int) -> None:
    """A node killed by a signal writes no outcome of its own: the launcher writes what it saw
    (the node's record, if any, is whole up to its last flush)."""
    path = run_dir / f"{role}.node.json"
    if rc < 0 and not path.exists():
        rows = record_rows(run_dir / role)
        body = {"role": role, "exit_code": rc, "reason": f"{_describe_exit(rc)} before it wrote its outcome",
                "ticks": rows, "wall_s": 0.0, "written_by": "launcher"}
        path.write_text(json.dumps(body, indent=1) + "\n")


def _node_reason(run_dir: Path, role: str) -> str | None:
    path = run_dir / f"{role}.node.json"
    return str(json.loads(path.read_text())["reason"]) if path.exists() else None
