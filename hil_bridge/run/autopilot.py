"""``hil px4``: our plant and a real PX4 SITL instance, supervised, flown by our ground station.

One run starts three things and stops them all: the plant node (``hil plant``, serving PX4's
simulator port in lockstep), PX4 from a build folder (``bin/px4``, in a scratch working folder
inside the run folder, so runs share no parameters or logs), and the ground-station script
(:mod:`hil_bridge.run.gcs`) on PX4's offboard UDP port. The PX4 instance is one whose ports and
lock are free (each instance N has its own: simulator TCP 4560 + N, MAVLink UDP 14540 + N and
others), reserved for the run by a lock of ours. PX4 ignores SIGTERM while it waits for a
simulator, so it gets SIGTERM, then SIGKILL after a grace period; its ``/tmp/px4-sock-N`` and
``/tmp/px4_lock-N`` are removed after it.

The run folder: ``config.toml``, the plant's record and ``plant.tlog``, ``gcs.tlog`` (every
message between PX4 and the ground station), ``px4.log`` (PX4's console), ``px4/`` (its working
folder: parameters, ULog files under ``px4/log``), ``flight.json`` (the script's phases),
``events.jsonl``, ``summary.json`` and the plots of ``hil report``.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import IO, TYPE_CHECKING

from hil_bridge.core.errors import ConfigError
from hil_bridge.core.exits import Exit
from hil_bridge.core.records import EventLog

if TYPE_CHECKING:
    from hil_bridge.run.gcs import Waypoint

PX4_SITL_ENV = "PX4_SITL_DIR"
AIRFRAME_NONE_IRIS = 10016
INSTANCES = range(10)
"""PX4 gives instances 0-9 offboard ports of their own (14540 + N); above that they share one."""
GRACE_S = 3.0
"""How long PX4 (or the plant) may take to stop by itself once asked, before SIGKILL."""
PARAM_NAME = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")


@dataclass(frozen=True)
class Px4Build:
    """A PX4 SITL build folder (``build/px4_sitl_default``): ``bin/px4`` and its ``etc``."""

    folder: Path

    @property
    def binary(self) -> Path:
        return self.folder / "bin" / "px4"

    @property
    def etc(self) -> Path:
        return self.folder / "etc"

    def known_params(self) -> set[str] | None:
        """The parameters this build defines (its ``parameters.json``), if the build has one."""
        path = self.folder / "parameters.json"
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError):
            return None
        params = doc.get("parameters", []) if isinstance(doc, dict) else []
        return {str(p["name"]) for p in params if isinstance(p, dict) and "name" in p}


def px4_build(folder: str | None, key: str = "--px4") -> Px4Build:
    """The build folder ``folder`` (or $PX4_SITL_DIR), checked: ConfigError naming ``key``."""
    if not folder:
        raise ConfigError("command line", key, f"expected a PX4 SITL build folder (--px4 DIR or "
                          f"${PX4_SITL_ENV}), e.g. PX4-Autopilot/build/px4_sitl_default; none was given")
    build = Px4Build(Path(folder).resolve())
    if not build.folder.is_dir():
        raise ConfigError(folder, key, "expected a PX4 SITL build folder; it does not exist")
    missing = [str(p.relative_to(build.folder)) for p in (build.binary, build.etc / "init.d-posix" / "rcS")
               if not p.exists()]
    if missing:
        raise ConfigError(folder, key, f"expected a PX4 SITL build folder (make px4_sitl_default builds "
                          f"one: build/px4_sitl_default); it has no {' and no '.join(missing)}")
    if not os.access(build.binary, os.X_OK):
        raise ConfigError(folder, key, f"expected {build.binary} to be executable")
    return build


def read_params(path: str, build: Px4Build) -> dict[str, str]:
    """A parameter file: one ``NAME VALUE`` a line (``#`` starts a comment). Each name must be one
    of the build's parameters and each value a number: ConfigError naming the file and line."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ConfigError(path, "--params", f"expected a readable parameter file: {exc.strerror}") from None
    known = build.known_params()
    out: dict[str, str] = {}
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        where = f"line {n}"
        if len(parts) != 2 or not PARAM_NAME.match(parts[0]):
            raise ConfigError(path, where, f"expected NAME VALUE (a PX4 parameter name, upper case, and a "
                              f"number), got {raw.strip()!r}")
        name, value = parts
        try:
            float(value)
        except ValueError:
            raise ConfigError(path, f"{where} ({name})", f"expected a number, got {value!r}") from None
        if known is not None and name not in known:
            raise ConfigError(path, f"{where} ({name})", "expected a parameter this PX4 build defines "
                              "(its parameters.json has no such name)")
        out[name] = value
    return out


@dataclass(frozen=True)
class Px4Ports:
    """The ports PX4 SITL instance ``instance`` uses (etc/init.d-posix/px4-rc.mavlink)."""

    instance: int

    @property
    def simulator_tcp(self) -> int:
        return 4560 + self.instance

    @property
    def gcs_udp(self) -> int:
        """Where PX4's offboard link sends (our ground station binds it)."""
        return 14540 + self.instance

    @property
    def px4_udp(self) -> tuple[int, ...]:
        """The UDP ports PX4 itself binds: GCS link, offboard link, payload, gimbal."""
        i = self.instance
        return (18570 + i, 14580 + i, 14280 + i, 13030 + i)

    @property
    def system_id(self) -> int:
        return self.instance + 1  # rcS: param set MAV_SYS_ID $((px4_instance+1))


def bindable(kind: int, port: int, host: str = "127.0.0.1") -> bool:
    """Whether a socket of ``kind`` (SOCK_STREAM or SOCK_DGRAM) can bind ``host:port`` now: an
    autopilot's port that another instance or program holds is found before anything starts."""
    with socket.socket(socket.AF_INET, kind) as probe:
        if kind == socket.SOCK_STREAM:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError:
            return False
    return True


def instance_problem(instance: int) -> str | None:
    """Why PX4 instance ``instance`` cannot be used now (a live PX4 holds its lock, a port is
    taken), or None."""
    ports = Px4Ports(instance)
    lock = Path(f"/tmp/px4_lock-{instance}")
    if lock.exists():
        try:
            with open(lock, "r+b") as f:
                fcntl.lockf(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # PX4 holds it (fcntl) while it runs
        except OSError:
            return f"a PX4 instance {instance} is running ({lock} is locked)"
    if not bindable(socket.SOCK_STREAM, ports.simulator_tcp, "127.0.0.1"):
        return f"TCP port {ports.simulator_tcp} (PX4 instance {instance}'s simulator port) is in use"
    for port in (ports.gcs_udp, *ports.px4_udp):
        if not bindable(socket.SOCK_DGRAM, port, "0.0.0.0"):
            return f"UDP port {port} (of PX4 instance {instance}) is in use"
    return None


def reservation_path(instance: int) -> Path:
    """The file whose flock holds PX4 instance ``instance`` for one run of ours."""
    return Path(f"/tmp/hil-px4-instance-{instance}.lock")


class Reservation:
    """PX4 instance ``instance`` held for one run by an flock of ours (two ``hil px4`` never pick
    the same instance); released by :meth:`release`, which removes the file."""

    def __init__(self, instance: int, file: IO[bytes]) -> None:
        self.instance, self.file = instance, file

    def release(self) -> None:
        """Remove the lock file while it is still locked, then unlock it (one that opened it
        meanwhile finds it gone once it holds the lock: :func:`reserve_instance`)."""
        reservation_path(self.instance).unlink(missing_ok=True)
        self.file.close()


def reserve_instance(wanted: int | None) -> Reservation:
    """Instance ``wanted``, or the first free one; ConfigError if it (or every one) is taken."""
    problems = []
    for i in (wanted,) if wanted is not None else INSTANCES:
        path = reservation_path(i)
        f = open(path, "ab")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            if os.stat(path).st_ino != os.fstat(f.fileno()).st_ino:  # released and removed meanwhile
                raise FileNotFoundError(path)
        except OSError:
            f.close()
            problems.append(f"instance {i} is reserved by another hil px4")
            continue
        problem = instance_problem(i)
        if problem is None:
            return Reservation(i, f)
        Reservation(i, f).release()  # held, not usable: the file goes, as on every release
        problems.append(problem)
    raise ConfigError("command line", "--instance", "expected a free PX4 instance: "
                      + ("; ".join(problems) if wanted is not None else
                         f"none of {INSTANCES.start}-{INSTANCES.stop - 1} is ({problems[0]}, ...)"))


class Px4Process:
    """One PX4 SITL instance: started in its own session and working folder; stopped by
    :meth:`stop` (SIGTERM, SIGKILL after :data:`GRACE_S`), its /tmp files removed."""

    def __init__(self, build: Px4Build, ports: Px4Ports, workdir: Path, log: Path,
                 params: Mapping[str, str] = {}, airframe: int = AIRFRAME_NONE_IRIS) -> None:
        self.build, self.ports, self.workdir, self.log_path = build, ports, workdir, log
        workdir.mkdir(parents=True, exist_ok=True)
        env = {k: v for k, v in os.environ.items() if not k.startswith("PX4_")}
        env.update({"PX4_SYS_AUTOSTART": str(airframe), "PX4_SIM_HOST_ADDR": "127.0.0.1"})
        env.update({f"PX4_PARAM_{k}": v for k, v in params.items()})  # rcS applies them after the reset
        cmd = [str(build.binary), "-d", "-i", str(ports.instance), "-w", str(workdir), str(build.etc)]
        with open(log, "wb") as out:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         start_new_session=True, env=env, cwd=workdir)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll(self) -> int | None:
        return self.proc.poll()

    def stop(self) -> str:
        """Stop PX4 and everything it started; how it ended."""
        how = "exited by itself"
        if self.proc.poll() is None:
            self._signal(signal.SIGTERM)
            try:
                self.proc.wait(GRACE_S)
                how = "stopped on SIGTERM"
            except subprocess.TimeoutExpired:
                how = f"killed (SIGKILL) after ignoring SIGTERM for {GRACE_S:g} s"
        self._signal(signal.SIGKILL)  # whatever is left of its process group
        self.proc.wait()
        for leftover in (f"/tmp/px4-sock-{self.ports.instance}", f"/tmp/px4_lock-{self.ports.instance}"):
            try:
                os.unlink(leftover)
            except FileNotFoundError:
                pass
        return how

    def _signal(self, sig: signal.Signals) -> None:
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            pass

    def tail(self, lines: int = 3) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(t.strip() for t in text[-lines:])


def _stop_node(proc: subprocess.Popen[bytes], patience_s: float) -> str:
    """SIGINT the plant node, then SIGKILL after ``patience_s``; how it ended."""
    if proc.poll() is not None:
        return f"exit {proc.returncode}"
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(patience_s)
        return f"exit {proc.returncode} on SIGINT"
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return "killed (SIGKILL)"


class Interrupt:
    """SIGINT/SIGTERM while a run is supervised: recorded, not raised."""

    def __init__(self) -> None:
        self.name: str | None = None
        self.old: dict[int, object] = {}

    def __enter__(self) -> Interrupt:
        def handler(signum: int, frame: FrameType | None) -> None:
            self.name = signal.Signals(signum).name
        for s in (signal.SIGINT, signal.SIGTERM):
            self.old[s] = signal.signal(s, handler)
        return self

    def __exit__(self, *exc: object) -> None:
        for s, h in self.old.items():
            signal.signal(s, h)  # type: ignore[arg-type]


def node_reason(run_dir: Path, role: str) -> str:
    path = run_dir / f"{role}.node.json"
    try:
        return str(json.loads(path.read_text())["reason"])
    except (OSError, ValueError, KeyError):
        return "it wrote no outcome"


@dataclass
class Verdict:
    code: int
    reason: str


def fly(run_dir: Path, config_path: Path, build: Px4Build, reservation: Reservation,
        params: Mapping[str, str], script: str, hold_s: float, connect_timeout_s: float,
        link_timeout_s: float, waypoints: Sequence[Waypoint], acceptance_m: float) -> Verdict:
    """Start the plant, PX4 and the ground station, supervise them until the script ends (or a
    process dies, or an interrupt), stop everything, and write ``flight.json``."""
    from hil_bridge.run.gcs import PX4, Flight, FlightError, GroundStation, run_script

    ports = Px4Ports(reservation.instance)
    endpoint = f"tcp:127.0.0.1:{ports.simulator_tcp}"
    events = EventLog(run_dir / "events.jsonl", "px4-launcher")
    events.emit("launch", instance=ports.instance, endpoint=endpoint, gcs=f"udpin:127.0.0.1:{ports.gcs_udp}",
                px4=str(build.folder), params=dict(params))
    stop_reason: list[str] = []
    result: list[Flight] = []
    plant: subprocess.Popen[bytes] | None = None
    px4: Px4Process | None = None
    gcs: GroundStation | None = None
    verdict = Verdict(int(Exit.OK), "completed")
    with Interrupt() as interrupt:
        try:
            cmd = [sys.executable, "-m", "hil_bridge.cli", "plant", str(config_path), "--out", str(run_dir),
                   "--endpoint", endpoint, "--quiet"]
            with open(run_dir / "plant.log", "wb") as log:
                plant = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         start_new_session=True)
            px4 = Px4Process(build, ports, run_dir / "px4", run_dir / "px4.log", params)
            events.emit("px4_started", pid=px4.pid, instance=ports.instance)
            gcs = GroundStation(f"udpin:127.0.0.1:{ports.gcs_udp}", run_dir / "gcs.tlog", ports.system_id,
                                PX4, should_stop=lambda: stop_reason[0] if stop_reason else None)
            station = gcs

            def script_thread() -> None:
                # PX4 speaks once it is in lockstep: after the plant's wait for its connection and
                # the free-run before its first answer, each up to the connect timeout.
                result.append(run_script(station, script, hold_s, 2 * connect_timeout_s + 5.0,
                                         waypoints, acceptance_m, {k: float(v) for k, v in params.items()}))
            thread = threading.Thread(target=script_thread, name="gcs", daemon=True)
            thread.start()
            while thread.is_alive():
                thread.join(0.05)
                if stop_reason:
                    continue
                if interrupt.name:
                    stop_reason.append(f"interrupted by {interrupt.name}")
                    verdict = Verdict(int(Exit.INTERRUPTED), stop_reason[0])
                elif plant.poll() is not None:
                    rc = plant.returncode
                    why = node_reason(run_dir, "plant")
                    stop_reason.append(f"the plant stopped (exit {rc}): {why}")
                    verdict = Verdict(rc if rc > 0 else int(Exit.FAILED), stop_reason[0])
                elif px4.poll() is not None:
                    stop_reason.append(f"PX4 exited (code {px4.poll()}) before the flight's end: "
                                       f"{px4.tail()}")
                    verdict = Verdict(int(Exit.FAILED), stop_reason[0])
            flight = result[0] if result else Flight(script, reason="the ground station crashed")
            if verdict.code == int(Exit.OK) and not flight.completed:
                verdict = Verdict(int(Exit.FAILED), f"the flight did not complete: {flight.reason}")
            events.emit("flight_done", completed=flight.completed, reason=flight.reason)
            body = {**flight.as_json(), "instance": ports.instance, "system_id": ports.system_id}
            (run_dir / "flight.json").write_text(json.dumps(body, indent=1) + "\n")
        except FlightError as exc:  # (run_script catches its own; this is the GroundStation's start)
            verdict = Verdict(int(Exit.FAILED), str(exc))
        finally:
            if plant is not None:
                events.emit("stopping", role="plant", how=_stop_node(plant, link_timeout_s + GRACE_S))
            if px4 is not None:
                events.emit("stopping", role="px4", how=px4.stop())
            if gcs is not None:
                gcs.close()
            reservation.release()
    events.emit("done", code=verdict.code, reason=verdict.reason)
    return verdict
