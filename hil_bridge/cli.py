"""``hil``: the one entry point. Each subcommand has its own arguments; exit codes in exits.py.

A command imports what it needs when it runs, not before: ``hil compare`` never loads the
configuration machinery, ``hil check`` never numba, scipy or matplotlib (tests/test_startup.py).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil_bridge.core.compiled import interpreted
from hil_bridge.core.constants import MODES
from hil_bridge.core.errors import ConfigError
from hil_bridge.core.exits import Exit
from hil_bridge.core.records import RecordError

if TYPE_CHECKING:
    from hil_bridge.config import Config


def _load(args: argparse.Namespace, extra: Sequence[str] = ()) -> Config:
    from hil_bridge import config
    cfg = config.load(args.config, [*extra, *args.set])
    if not getattr(args, "quiet", False):
        for warning in cfg.warnings:
            print(f"hil {args.command}: warning: {args.config}: {warning}", file=sys.stderr)
    from hil_bridge.run.cores import check_cores
    try:
        with interpreted():  # built to be checked, not flown: nothing compiled or loaded (core.compiled)
            check_cores(cfg)
    except ValueError as exc:
        raise ConfigError(args.config, "(plant/controller)", str(exc)) from None
    return cfg


def _with_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="a TOML file (see configs/)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a value, e.g. --set run.duration_s=5 (repeatable; VALUE is TOML)")


def _with_scheduler(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT|local:N", help="run each run as a task on a "
                   "Dask cluster: a scheduler's address, or a LocalCluster of N worker processes "
                   "(default: the local process pool; needs pip install 'hil-bench[dask]')")


def cmd_check(args: argparse.Namespace) -> int:
    cfg = _load(args)
    if args.print:
        import tomli_w
        print(tomli_w.dumps(dict(cfg.resolved)), end="")
        return int(Exit.OK)
    print(f"{args.config}: ok ({cfg.run.ticks} ticks at {cfg.run.control_rate_hz} Hz, "
          f"{cfg.substeps} plant sub-steps per tick, config hash {cfg.hash})")
    return int(Exit.OK)


def _check_link(args: argparse.Namespace, cfg: Config, endpoint: str, roles: Sequence[str]) -> None:
    """The security settings each node needs on ``endpoint``, checked before anything starts."""
    from hil_bridge.link import auth
    problem = auth.endpoint_problem(cfg.link, endpoint)
    if problem is not None:
        raise ConfigError(args.config, "--endpoint", problem)
    for role in roles:
        missing = auth.role_problem(cfg.link, role, endpoint)
        if missing is not None:
            raise ConfigError(args.config, missing.key, f"{missing.expected} (the {role} runs CURVE "
                                     f"on {endpoint})")
    try:
        auth.run_secret()
    except ValueError as exc:
        raise ConfigError("(environment)", auth.RUN_SECRET_ENV, str(exc).partition(": ")[2]) from None
    warning = auth.insecure_warning(cfg.resolved["link"], endpoint)
    if warning is not None and not getattr(args, "quiet", False):
        print(f"hil {args.command}: warning: {warning}", file=sys.stderr)


def cmd_run(args: argparse.Namespace) -> int:
    from hil_bridge.run.launcher import launch, new_run_dir
    cfg = _load(args, [f"run.mode={args.mode!r}"] if args.mode else [])
    if cfg.link.transport == "ardupilot":
        raise ConfigError(cfg.source, "link.transport", "expected zmq, unix or mavlink for `hil run`: "
                          "with \"ardupilot\", ArduPilot is the controller "
                          "(`hil ardupilot CONFIG --ardupilot DIR`)")
    _check_link(args, cfg, cfg.link.endpoint, ("plant", "controller"))
    if args.live is not None and not 0 <= args.live < 65536:
        raise ConfigError(args.config, "--live", f"expected a TCP port (0 to 65535), got {args.live}")
    if args.live is not None and cfg.link.transport == "mavlink":
        raise ConfigError(cfg.source, "--live", "expected a ZeroMQ or unix link (the MAVLink loops have "
                          "no tap yet); got link.transport = \"mavlink\"")
    return launch(cfg, new_run_dir(cfg, args.out), live=args.live)


def _node(args: argparse.Namespace, role: str) -> int:
    from hil_bridge.analysis.summary import format_summary, summarize
    from hil_bridge.link.endpoints import endpoint_problem
    from hil_bridge.run.cores import run_controller, run_plant
    from hil_bridge.run.launcher import auto_endpoint, write_config
    cfg = _load(args)
    if args.endpoint:
        problem = endpoint_problem(cfg.link.transport, args.endpoint)
        if problem:
            raise ConfigError(cfg.source, "--endpoint", f"expected {problem}; got {args.endpoint!r}")
    endpoint = args.endpoint or auto_endpoint(cfg, private=False)
    _check_link(args, cfg, endpoint, (role,))
    if args.tap is not None:
        from hil_bridge.live.tap import prefix_problem
        problem = prefix_problem(args.tap)
        if problem is not None:
            raise ConfigError(cfg.source, "--tap", problem)
        if cfg.link.transport in ("mavlink", "ardupilot"):
            raise ConfigError(cfg.source, "--tap", "expected a ZeroMQ or unix link (the MAVLink and "
                              "ArduPilot loops have no tap yet)")
    out = Path(args.out or f"{cfg.run.out_dir}/{cfg.run.name}-{role}")
    try:
        out.mkdir(parents=True, exist_ok=True)
        if not (out / "config.toml").exists():
            write_config(cfg, out)
    except OSError as exc:
        raise ConfigError(cfg.source, "--out" if args.out else "run.out_dir",
                                 f"expected a folder that can be made; {out}: {exc.strerror}") from None
    node_cfg = cfg.plant if role == "plant" else cfg.controller
    cpu = args.cpu if args.cpu is not None else node_cfg.cpu
    if not args.quiet:
        print(f"{role}: {'binding' if role == 'plant' else 'connecting to'} {endpoint}", flush=True)
    if cfg.link.transport == "ardupilot":
        if role != "plant":
            raise ConfigError(cfg.source, "link.transport", "expected zmq, unix or mavlink for "
                              "`hil controller`: ArduPilot's JSON backend is served by the plant "
                              "(`hil plant`, `hil ardupilot`)")
        from hil_bridge.run import ardupilot
        run = ardupilot.run_plant
    elif cfg.link.transport == "mavlink":
        from hil_bridge.run import px4
        run = px4.run_plant if role == "plant" else px4.run_controller
    else:
        run = run_plant if role == "plant" else run_controller
    if args.tap:  # (zmq or unix: refused above for the others)
        outcome = (run_plant if role == "plant" else run_controller)(cfg, endpoint, out, cpu, args.tap)
    else:
        outcome = run(cfg, endpoint, out, cpu)
    if outcome.code:
        print(f"{role}: {outcome.reason}", file=sys.stderr)
    if not args.quiet:
        print(format_summary(summarize(out, cfg.run.mode, cfg.run.control_rate_hz, cfg.run.name, cfg.hash)))
        print(f"record: {out}")
    return outcome.code


def _mission(path: str) -> tuple[list[tuple[float, float, float]], float]:
    """A mission file: ``waypoints = [[NORTH_M, EAST_M, UP_M], ...]`` (from home) and an optional
    ``acceptance_radius_m``; ConfigError naming the file and key."""
    import tomllib
    try:
        doc = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(path, "--mission", f"expected a readable TOML file: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "--mission", f"expected TOML: {exc}") from None
    unknown = set(doc) - {"waypoints", "acceptance_radius_m"}
    if unknown:
        raise ConfigError(path, sorted(unknown)[0], "expected only waypoints and acceptance_radius_m")
    wps = doc.get("waypoints")
    def number(v: object) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if not isinstance(wps, list) or not wps or not all(
            isinstance(w, list) and len(w) == 3 and all(number(v) for v in w) for w in wps):
        raise ConfigError(path, "waypoints", "expected a list of [north_m, east_m, up_m] from home, "
                          "at least one")
    if not all(0.5 <= w[2] <= 100 for w in wps):
        raise ConfigError(path, "waypoints", "expected each up_m between 0.5 and 100 m")
    radius = doc.get("acceptance_radius_m", 0.5)
    if not number(radius) or not radius > 0:
        raise ConfigError(path, "acceptance_radius_m", f"expected a positive number of metres, "
                          f"got {radius!r}")
    return [(float(a), float(b), float(c)) for a, b, c in wps], float(radius)


def cmd_px4(args: argparse.Namespace) -> int:
    from hil_bridge.analysis.summary import format_summary, summarize
    from hil_bridge.run import autopilot
    from hil_bridge.run.gcs import Waypoint
    from hil_bridge.run.launcher import new_run_dir, write_config
    build = autopilot.px4_build(args.px4 or os.environ.get(autopilot.PX4_SITL_ENV))
    params = autopilot.read_params(args.params, build) if args.params else {}
    waypoints, radius = _mission(args.mission) if args.mission else ([], 0.5)
    script = "mission" if args.mission else args.script
    if script == "mission" and not waypoints:
        raise ConfigError("command line", "--mission", "expected a mission file for --script mission")
    if not args.hold >= 0:
        raise ConfigError("command line", "--hold", f"expected seconds >= 0, got {args.hold:g}")
    cfg = _load(args)
    if cfg.link.transport != "mavlink":
        raise ConfigError(args.config, "link.transport", 'expected "mavlink" (PX4\'s simulator interface), '
                          f"got {cfg.link.transport!r}")
    reservation = autopilot.reserve_instance(args.instance)
    try:
        ports = autopilot.Px4Ports(reservation.instance)
        cfg = _load(args, [f'link.endpoint="tcp:127.0.0.1:{ports.simulator_tcp}"',
                           f"link.autopilot_system_id={ports.system_id}"])
        run_dir = new_run_dir(cfg, args.out)
        config_path = write_config(cfg, run_dir)
    except BaseException:
        reservation.release()
        raise
    if not args.quiet:
        print(f"hil px4: PX4 instance {ports.instance} ({build.folder}), simulator port "
              f"{ports.simulator_tcp}, ground station on udp {ports.gcs_udp}; run folder {run_dir}",
              flush=True)
    verdict = autopilot.fly(run_dir, config_path, build, reservation, params, script, args.hold,
                            cfg.link.connect_timeout_s, cfg.link.timeout_s,
                            [Waypoint(*w) for w in waypoints], radius)
    summary = summarize(run_dir, cfg.run.mode, cfg.run.control_rate_hz, cfg.run.name, cfg.hash,
                        verdict=(verdict.code, verdict.reason))
    if (run_dir / "plant.json").exists():
        from hil_bridge.tools.report import report
        for _ in report(run_dir):
            pass
    if not args.quiet:
        print(format_summary(summary))
        print(f"run folder: {run_dir}")
    if verdict.code:
        print(f"hil px4: {verdict.reason}\n  records kept in {run_dir}", file=sys.stderr)
    return verdict.code

def cmd_ardupilot(args: argparse.Namespace) -> int:
    from hil_bridge.run.ardupilot_launch import launch
    from hil_bridge.run.launcher import new_run_dir
    cfg = _load(args)
    if cfg.link.transport != "ardupilot":
        raise ConfigError(args.config, "link.transport", f"expected \"ardupilot\" for `hil ardupilot` "
                          f"(ArduPilot's JSON physics backend), got {cfg.link.transport!r}")
    if not 0 <= args.instance <= 100:
        raise ConfigError(args.config, "--instance", f"expected 0 to 100, got {args.instance}")
    if not args.speedup > 0:
        raise ConfigError(args.config, "--speedup", f"expected a positive factor, got {args.speedup:g}")
    from hil_bridge.run.ardupilot_launch import find_build
    find_build(args.ardupilot, args.config)  # before a run folder is made
    return launch(cfg, new_run_dir(cfg, args.out), args.ardupilot, args.fly, args.instance, args.speedup,
                  args.altitude, args.hold, args.wall_timeout)


def cmd_sim(args: argparse.Namespace) -> int:
    from hil_bridge.analysis.summary import format_summary, summarize
    from hil_bridge.run.cores import simulate
    from hil_bridge.run.launcher import new_run_dir, write_config
    cfg = _load(args)
    changes = _replayed(args, cfg) if args.replay else None
    run_dir = new_run_dir(cfg, args.out)
    write_config(cfg, run_dir)
    outcome = simulate(cfg, run_dir, changes)
    print(format_summary(summarize(run_dir, "offline", cfg.run.control_rate_hz, cfg.run.name, cfg.hash)))
    print(f"run folder: {run_dir}")
    if outcome.code:
        print(f"hil sim: {outcome.reason}", file=sys.stderr)
    return outcome.code


def _replayed(args: argparse.Namespace, cfg: Config) -> dict[int, list[tuple[str, float]]]:
    """The parameter changes of the run ``--replay`` names, checked against ``cfg``."""
    from hil_bridge.core.records import read_events
    from hil_bridge.live.tap import recorded_changes
    run = Path(args.replay)
    try:
        events = read_events(run)
    except (OSError, ValueError) as exc:
        raise ConfigError(str(run / "events.jsonl"), "--replay",
                          f"expected a run's event log: {exc}") from None
    hashes = {e.get("config_hash") for e in events if e.get("event") == "started"}
    if not hashes:
        raise ConfigError(str(run), "--replay", "expected a run folder of hil run (its events.jsonl "
                          "names the nodes' config hash)")
    if hashes != {cfg.hash}:
        raise ConfigError(args.config, "--replay", f"expected the configuration {run} ran (config hash "
                          f"{', '.join(sorted(map(str, hashes)))}); this one's is {cfg.hash}")
    changes = recorded_changes(events)
    from hil_bridge.core.protocols import Tunes, hook
    if changes and hook(cfg.controller.cls, Tunes) is None:
        raise ConfigError(args.config, "--replay", "expected a law with tunable parameters")
    return changes


def _serve(args: argparse.Namespace, prefix: str | None = None, view: dict[str, Any] | None = None) -> int:
    """The live view's server on 127.0.0.1 until interrupted: nodes' taps, or a finished run."""
    if not 0 <= args.port < 65536:
        print(f"hil {args.command}: --port: expected a TCP port (0 to 65535), got {args.port}",
              file=sys.stderr)
        return int(Exit.CONFIG)
    import socket

    from hil_bridge import config
    from hil_bridge.live.server import Hub, serve
    from hil_bridge.run.launcher import view_listener
    path = getattr(args, "config", None)
    hub = Hub(prefix, list(config.load(path).panels) if path else None)  # its [live] panels
    hub.view = view
    fd = getattr(args, "listen_fd", None)
    try:  # (hil run's launcher binds the port and hands it over: no one can take it meanwhile)
        listener = socket.socket(fileno=fd) if fd is not None else view_listener(args.port)
    except OSError as exc:
        print(f"hil {args.command}: --port {args.port}: expected a free port on 127.0.0.1: {exc.strerror}",
              file=sys.stderr)
        return int(Exit.ENDPOINT)
    serve(hub, listener, exit_with=getattr(args, "exit_with", None))
    return int(Exit.OK)


def cmd_watch(args: argparse.Namespace) -> int:
    from hil_bridge.live.tap import prefix_problem
    problem = prefix_problem(args.prefix)
    if problem is not None:
        print(f"hil watch: {args.prefix}: {problem}", file=sys.stderr)
        return int(Exit.CONFIG)
    return _serve(args, prefix=args.prefix)


def cmd_view(args: argparse.Namespace) -> int:
    from hil_bridge.core.records import records_in
    from hil_bridge.live.server import load_view
    run = Path(args.run)
    if not run.is_dir() or not records_in(run):
        print(f"hil view: {run}: expected a run folder (with plant.json/.f64 or controller.json/.f64)",
              file=sys.stderr)
        return int(Exit.CONFIG)
    return _serve(args, view=load_view(run))


def cmd_compare(args: argparse.Namespace) -> int:
    from hil_bridge.analysis.compare import compare_runs
    report, identical = compare_runs(Path(args.run_a), Path(args.run_b))
    print(report)
    return int(Exit.FAILED) if args.exact and not identical else int(Exit.OK)


def cmd_export(args: argparse.Namespace) -> int:
    from hil_bridge.analysis.compare import export_run
    for path in export_run(Path(args.run), args.format):
        print(path)
    return int(Exit.OK)


def cmd_report(args: argparse.Namespace) -> int:
    from hil_bridge.tools.report import report
    for line in report(Path(args.run)):
        print(line)
    return int(Exit.OK)


def cmd_tune(args: argparse.Namespace) -> int:
    from hil_bridge.tools.tune import tune
    cfg = _load(args)
    out = Path(args.out) if args.out else None
    if out is not None and not (out.parent.is_dir() and os.access(out.parent, os.W_OK)):
        raise ConfigError(cfg.source, "--out", f"expected a file in a writable folder; {out.parent} "
                                 "is not one")  # checked now: the tuner writes only at its end
    if not cfg.tune.variables:
        raise ConfigError(args.config, "tune.variables", "expected at least one decision "
                                 'variable, e.g. "controller.params.x.t_s" = [0.05, 2.0]')
    from hil_bridge.tools.sweep import connect_scheduler
    scheduler = connect_scheduler(args.scheduler)  # exit 2 before the first run for a bad address
    try:
        tuned, history, cost = tune(cfg, Path(args.config), args.method, out=out, scheduler=scheduler)
    except KeyboardInterrupt:
        from hil_bridge.tools.tune import tuned_paths
        tuned, history = tuned_paths(Path(args.config), out)
        print(f"hil tune: interrupted; the best result so far is in {tuned}", file=sys.stderr)
        return int(Exit.INTERRUPTED)
    print(f"best cost {cost:.6g}\ntuned config: {tuned}\ncost history: {history}")
    return int(Exit.OK)


def cmd_table(args: argparse.Namespace) -> int:
    from hil_bridge import config
    from hil_bridge.tools.table import default_out, table
    paths = [Path(c) for c in args.configs]
    for p in paths:  # every config checked before anything runs
        config.load(p, args.set)
    if args.with_bench:
        config.load(args.with_bench)
    margins = None
    if args.margins:
        from hil_bridge.tools.table import margin_columns, parse_margins
        margins = parse_margins(args.margins)
        for p in paths:  # the margins' keys, ranges checked too
            margin_columns(p, args.set, None, margins, Path("."), check_only=True)
    out = Path(args.out) if args.out else default_out()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except (OSError, ValueError) as exc:
        raise ConfigError(str(paths[0]), "--out", f"expected a folder that can be made; {out}: "
                                 f"{getattr(exc, 'strerror', None) or exc}") from None
    for line in table(paths, args.set, Path(args.with_bench) if args.with_bench else None, args.hil, out,
                      margins):
        print(line)
    return int(Exit.OK)


def cmd_linear(args: argparse.Namespace) -> int:
    from hil_bridge.analysis.linear import NotLinearisable, format_margins, linear_margins
    cfg = _load(args)
    try:
        margins = linear_margins(cfg)
    except NotLinearisable as exc:
        raise ConfigError(args.config, "(plant/controller)", f"expected a loop that can be linearised "
                          f"about its operating point: {exc.what}") from None
    for line in format_margins(cfg, margins):
        print(line)
    return int(Exit.OK)


def cmd_sweep(args: argparse.Namespace) -> int:
    from hil_bridge.tools.sweep import main as sweep_main
    return sweep_main(args)


def cmd_margin(args: argparse.Namespace) -> int:
    from hil_bridge.tools.margin import main as margin_main
    return margin_main(args)


def cmd_keys(args: argparse.Namespace) -> int:
    import os

    import zmq.auth
    folder = Path(args.dir)
    public, secret = folder / f"{args.name}.key", folder / f"{args.name}.key_secret"
    def refuse(problem: str) -> int:
        print(f"hil keys: {problem}", file=sys.stderr)
        return int(Exit.CONFIG)

    if not args.name or "/" in args.name or args.name.startswith("."):
        return refuse(f"NAME: expected a plain file name, got {args.name!r}")
    for path in (public, secret):
        if path.exists():
            return refuse(f"{path}: expected no such file: it would be overwritten (remove it, or choose "
                          "another NAME or --dir)")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        old = os.umask(0o077)  # the secret file is never readable by others, not even for a moment
        try:
            zmq.auth.create_certificates(folder, args.name)
        finally:
            os.umask(old)
        public.chmod(0o644)
    except OSError as exc:
        return refuse(f"--dir: expected a folder keys can be written to; {folder}: {exc.strerror}")
    print(f"wrote {public} (public: copy it to the other machine) and {secret} (secret, mode 0600: it "
          "never leaves this machine)\n"
          "in the config of the node that owns this pair:\n"
          f'  link.curve_secret_file = "{secret}"\n'
          "if it is the plant's pair, in each controller's config:\n"
          f'  link.curve_server_public_file = "PATH/TO/{public.name}"\n'
          "if it is a controller's pair, in the plant's config (a folder holding this .key file):\n"
          '  link.curve_allowed_dir = "PATH/TO/ALLOWED"')
    return int(Exit.OK)


def cmd_bench(args: argparse.Namespace) -> int:
    from hil_bridge.tools.bench import main as bench_main
    return bench_main(quick=args.quick, only=args.only)


def cmd_soak(args: argparse.Namespace) -> int:
    import time

    from hil_bridge.tools.soak import soak
    for key, value in (("--duration", args.duration), ("--every", args.every), ("--bare", args.bare)):
        if not value > 0:
            raise ConfigError("command line", key, f"expected a positive number of seconds, "
                                     f"got {value:g}")
    cfg = _load(args, ['run.mode="realtime"', f"run.duration_s={args.duration!r}"])
    out = Path(args.out or f"{cfg.run.out_dir}/soak-{time.strftime('%Y%m%d-%H%M%S')}")
    if out.exists() and any(out.iterdir()):
        print(f"hil soak: --out: {out} already holds files; choose an empty or new folder", file=sys.stderr)
        return int(Exit.CONFIG)
    out.mkdir(parents=True, exist_ok=True)
    return soak(cfg, out, args.every, args.bare, args.warmup)


def parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(prog="hil", description="A two-board HIL bench in software.")
    sub = top.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("run", help="run a paired plant/controller experiment from a config")
    _with_config(p)
    p.add_argument("--out", help="the run folder (default: run.out_dir/NAME-TIMESTAMP)")
    p.add_argument("--mode", choices=MODES, help="override run.mode")
    p.add_argument("--live", type=int, nargs="?", const=0, metavar="PORT",
                   help="serve the live view on 127.0.0.1:PORT while the run goes (default: a free port)")
    p.set_defaults(func=cmd_run)

    for role in ("plant", "controller"):
        p = sub.add_parser(role, help=f"run the {role} node alone (two machines, or a foreign peer)")
        _with_config(p)
        p.add_argument("--endpoint", help="endpoint (overrides link.endpoint); the plant binds it, the "
                       "controller connects to it, e.g. tcp://0.0.0.0:5555 / tcp://plant-host:5555 "
                       "(ZeroMQ), unix:///tmp/bench.unix (transport unix), tcp:0.0.0.0:4560 (MAVLink)")
        p.add_argument("--out", help="folder for this node's record")
        p.add_argument("--cpu", type=int, help=f"pin to this CPU (overrides {role}.cpu)")
        p.add_argument("--tap", metavar="ipc://PATH", help="publish to the live view (hil watch PATH) on "
                       "sockets named after PATH (its folder should be private)")
        p.add_argument("--quiet", action="store_true", help=argparse.SUPPRESS)
        p.set_defaults(func=lambda a, r=role: _node(a, r))

    p = sub.add_parser("px4", help="fly a PX4 SITL build against the plant: plant, PX4 and our ground "
                       "station started, supervised and stopped; one run folder")
    _with_config(p)
    p.add_argument("--px4", metavar="DIR", help="the PX4 SITL build folder (build/px4_sitl_default; "
                   "default: $PX4_SITL_DIR)")
    p.add_argument("--script", choices=("takeoff-hold-land", "mission"), default="takeoff-hold-land",
                   help="what the ground station flies (default takeoff-hold-land)")
    p.add_argument("--mission", metavar="FILE", help="a TOML mission (waypoints from home) to upload and "
                   "fly over the MAVLink mission protocol (implies --script mission)")
    p.add_argument("--hold", type=float, default=10.0, help="seconds of simulated time to hold after the "
                   "take-off (default 10)")
    p.add_argument("--params", metavar="FILE", help="PX4 parameters, NAME VALUE a line, set at PX4's start")
    p.add_argument("--instance", type=int, help="the PX4 instance (default: the first free one of 0-9)")
    p.add_argument("--out", help="the run folder (default: run.out_dir/NAME-TIMESTAMP)")
    p.add_argument("--quiet", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_px4)

    p = sub.add_parser("ardupilot", help="fly ArduCopter SITL against the plant (ArduPilot's JSON backend)")
    _with_config(p)
    p.add_argument("--ardupilot", metavar="DIR", help="ArduPilot's source tree with a SITL build "
                   "(build/sitl/bin/arducopter; default: $ARDUPILOT_SITL_DIR)")
    p.add_argument("--out", help="the run folder (default: run.out_dir/NAME-TIMESTAMP)")
    p.add_argument("--fly", choices=("hover", "mission", "none"), default="hover",
                   help="hover: arm in GUIDED, take off, hold, land (default); mission: upload and fly a "
                   "mission; none: only start both (MAVLink on TCP 5760 + 10 x instance)")
    p.add_argument("--instance", type=int, default=0, help="arducopter's -I (its ports: 5760 + 10 N ...)")
    p.add_argument("--speedup", type=float, default=100.0, help="arducopter's --speedup: its pace limit "
                   "(default 100: as fast as the lockstep allows; 1: real time)")
    p.add_argument("--altitude", type=float, default=5.0, help="take-off altitude (m, default 5)")
    p.add_argument("--hold", type=float, default=10.0, help="hover: seconds held (simulated, default 10)")
    p.add_argument("--wall-timeout", type=float, default=900.0,
                   help="give up after this long (s, default 900)")
    p.set_defaults(func=cmd_ardupilot)

    p = sub.add_parser("sim", help="run plant and controller offline in one process (no sockets)")
    _with_config(p)
    p.add_argument("--out", help="the run folder")
    p.add_argument("--replay", metavar="RUN", help="apply the parameter changes RUN (a live run of this "
                   "config) recorded, each at its tick: the record equals RUN's bit for bit")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("watch", help="serve the live view of nodes started with --tap ipc://PATH")
    p.add_argument("prefix", metavar="ipc://PATH")
    p.add_argument("--exit-with", type=int, metavar="PID", help=argparse.SUPPRESS)  # hil run's launcher
    p.add_argument("--listen-fd", type=int, metavar="FD", help=argparse.SUPPRESS)  # its bound socket
    p.add_argument("--port", type=int, default=0, help="port on 127.0.0.1 (default: a free one)")
    p.add_argument("--config", metavar="CONFIG", help="the nodes' config, for its [live] panels (default: "
                   "the plant's own, without a live THD)")
    p.set_defaults(func=cmd_watch)

    p = sub.add_parser("view", help="open a finished run in the live view's page, with a time cursor")
    p.add_argument("run")
    p.add_argument("--port", type=int, default=0, help="port on 127.0.0.1 (default: a free one)")
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("check", help="validate a config and exit (0 ok, 2 with the problem named)")
    _with_config(p)
    p.add_argument("--print", action="store_true",
                   help="print the resolved configuration: every key, with the defaults filled in")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("compare", help="largest and RMS difference of two runs, signal by signal")
    p.add_argument("run_a")
    p.add_argument("run_b")
    p.add_argument("--exact", action="store_true", help="exit 1 if any value sample differs")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("export", help="write a run's records as CSV or MATLAB .mat")
    p.add_argument("run")
    p.add_argument("--format", choices=("csv", "mat"), required=True)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("report", help="print a run's summary and write its PNG plots")
    p.add_argument("run")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("tune", help="tune [tune.variables] by PSO (or DE) on offline runs")
    _with_config(p)
    p.add_argument("--method", choices=("pso", "de"), help="override tune.method")
    p.add_argument("--out", help="the tuned config (default: CONFIG-tuned.toml beside CONFIG)")
    _with_scheduler(p)
    p.set_defaults(func=cmd_tune)

    p = sub.add_parser("table", help="run several configs and print one comparison table")
    p.add_argument("configs", nargs="+", help="TOML files to compare on their scenarios")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="applied to every config")
    p.add_argument("--with-bench", metavar="FILE", help="also run each over FILE's board, chains and "
                   "link (e.g. configs/quadrotor-pid-ds1104.toml)")
    p.add_argument("--hil", action="store_true", help="run each over two processes instead of offline")
    p.add_argument("--margins", metavar="KEY[=LO:HI],...", help="add each config's tolerated value of "
                   "each KEY (hil margin, offline, criterion diverged) as a column")
    p.add_argument("--out", help="folder for the runs and the table (default runs/table-TIMESTAMP)")
    p.set_defaults(func=cmd_table)

    p = sub.add_parser("linear", help="the loop's delay and jitter margins, linearised about its "
                       "operating point (hover, for the quadrotor)")
    _with_config(p)
    p.set_defaults(func=cmd_linear)

    p = sub.add_parser("sweep", help="run every combination of some config values; one tidy table, plots")
    p.add_argument("configs", nargs="*", metavar="CONFIG", help="TOML files, swept side by side")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...|KEY=START:STOP:N",
                   help="a swept key and its values (repeatable: every combination runs)")
    p.add_argument("--log", action="store_true", help="space START:STOP:N grids logarithmically")
    p.add_argument("--seeds", type=int, default=1, help="runs per point, seeds run.seed, run.seed+1, ...")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="applied to every config")
    p.add_argument("--with-bench", metavar="FILE", help="run over FILE's board, chains and link")
    p.add_argument("--hil", action="store_true", help="each run over two processes in lockstep")
    p.add_argument("--mode", choices=("realtime",), help="each run over two processes in real time")
    p.add_argument("--workers", type=int, default=2, help="offline runs at once (default 2)")
    _with_scheduler(p)
    p.add_argument("--plot", metavar="NAME,...", help="metrics (dotted names or families such as itae) "
                   "to plot (default max_abs_error,itae,chattering,thd_pct)")
    p.add_argument("--keep-records", action="store_true", help="keep each run's records (large)")
    p.add_argument("--out", help="the sweep's folder (new or empty)")
    p.add_argument("--resume", metavar="DIR", help="run only the runs the sweep in DIR is missing")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("margin", help="the largest (or smallest) value of a key the loop tolerates")
    p.add_argument("configs", nargs="+", metavar="CONFIG", help="TOML files, each searched")
    p.add_argument("--key", required=True, help="the dotted config key, e.g. link.up.delay_s")
    p.add_argument("--criterion", default="diverged", help="diverged (default), METRIC<=F*nominal or "
                   "METRIC<=VALUE, e.g. metrics.z.itae<=2*nominal")
    p.add_argument("--range", metavar="LO:HI", help="the values searched (default: doubling from the "
                   "config's value)")
    p.add_argument("--tol", type=float, help="stop when the bracket is this narrow (default 1/64 of it)")
    p.add_argument("--seeds", type=int, default=1, help="runs per value (random impairments)")
    p.add_argument("--quantile", type=float, default=0.5,
                   help="with --seeds: a value fails when this fraction of its runs fails (default 0.5)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="applied to every config")
    p.add_argument("--with-bench", metavar="FILE", help="search over FILE's board, chains and link")
    p.add_argument("--workers", type=int, default=2, help="offline runs at once (default 2)")
    _with_scheduler(p)
    p.add_argument("--linear", action="store_true", help="also the linear prediction (hil linear's delay "
                   "or jitter margin) for a link.up/down.delay_s or jitter_s key")
    p.add_argument("--out", help="folder for margin.json and the runs (default runs/margin-TIMESTAMP)")
    p.set_defaults(func=cmd_margin)

    p = sub.add_parser("keys", help="make a CURVE key pair for the ZeroMQ link over tcp://")
    p.add_argument("name", help="the pair's name: NAME.key (public) and NAME.key_secret (secret)")
    p.add_argument("--dir", default="keys", help="folder to write them into (default: keys)")
    p.set_defaults(func=cmd_keys)

    p = sub.add_parser("soak", help="a long real-time run; nodes' memory, descriptors and misses sampled")
    _with_config(p)
    p.add_argument("--duration", type=float, default=3600.0, help="seconds of real time (default 3600)")
    p.add_argument("--every", type=float, default=60.0, help="sampling interval in seconds (default 60)")
    p.add_argument("--bare", type=float, default=30.0,
                   help="seconds of the bare pacing loop measured first (default 30)")
    p.add_argument("--warmup", type=float, default=60.0,
                   help="growth is counted from the first sample at or after this (s, default 60)")
    p.add_argument("--out", help="folder for soak.csv, soak.json and the run (default run.out_dir/soak-TIME)")
    p.set_defaults(func=cmd_soak)

    p = sub.add_parser("bench", help="measure the loop, the link and real-time pacing")
    p.add_argument("--quick", action="store_true", help="short runs (a smoke check of the benchmark)")
    p.add_argument("--only", choices=("lockstep", "realtime", "filter", "startup", "studies", "live"),
                   help="run one section only (lockstep: the loop against bare exchanges, with where a "
                   "tick goes; filter: the filter against real time; realtime: the real-time rows "
                   "against the bare pacing loop; startup: check, compare and sim against "
                   "the bare interpreter; studies: a sweep and a tuning over impairments, flown at once "
                   "against the process pool; live: lockstep and real time with and without a viewer)")
    p.set_defaults(func=cmd_bench)
    return top


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        code: int = args.func(args)
    except (ConfigError, RecordError) as exc:
        print(f"hil {args.command}: {exc}", file=sys.stderr)
        return int(Exit.CONFIG)
    except KeyboardInterrupt:
        return int(Exit.INTERRUPTED)
    return code


if __name__ == "__main__":
    sys.exit(main())
