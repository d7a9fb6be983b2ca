"""The ``[link]`` section: transport, endpoint, timeouts, authentication, impairments."""

from __future__ import annotations

from dataclasses import dataclass, field

from hil_bridge.board.impair import ImpairmentSpec


@dataclass(frozen=True)
class LinkSection:
    transport: str = field(default="zmq", metadata={"choices": ("zmq", "unix", "mavlink", "ardupilot")})
    """``zmq``: our frames over ZeroMQ (one machine or two); ``unix``: our frames over a
    Unix-domain socket (one machine, the fastest exchange); ``mavlink``: PX4's simulator
    interface (the plant listens on TCP); ``ardupilot``: ArduPilot's JSON physics backend (the
    plant listens on UDP, ``udpin:HOST:PORT``)."""
    endpoint: str = "auto"
    """The endpoint the plant binds and the controller connects to; ``auto`` picks a private path
    per run (for ``hil run``), or ``ipc:///tmp/hil-<run.name>.sock`` (``unix://`` and ``.unix``
    for transport unix) for one node. Checked at load against the transport's grammar
    (:func:`endpoint_problem`): ``ipc://PATH`` or ``tcp://HOST:PORT`` for zmq, ``unix://PATH`` for
    unix, pymavlink's strings for mavlink (:func:`hil_bridge.link.mavlink_transport.parse_address`)."""
    timeout_s: float = field(default=2.0, metadata={"min_exclusive": 0.0})
    """A peer silent for this long is lost."""
    connect_timeout_s: float = field(default=15.0, metadata={"min_exclusive": 0.0})
    """How long to wait for the peer at start-up (the other machine may start later)."""
    heartbeat_s: float = field(default=0.2, metadata={"min_exclusive": 0.0})
    busy_poll: bool = False
    """``unix`` only: wait for the peer's frames by spinning on the socket instead of sleeping in
    the kernel. Each node then keeps a CPU busy, so it needs one of its own (``run.placement =
    "split"``); in exchange the wake-up latency is gone."""
    signing_key_file: str = ""
    """``mavlink`` only: sign the link with MAVLink 2 signing, the secret read from this file
    (64 hex digits; both ends need the same key). Empty: unsigned, as PX4's simulator link is."""
    autopilot_system_id: int = field(default=1, metadata={"min": 1, "max": 255})
    """``mavlink`` only: the autopilot's MAVLink system id. The plant reads only this system's
    messages; our controller sends as it. PX4 SITL instance N is system N + 1 (``hil px4`` sets it)."""
    curve_secret_file: str = ""
    """``zmq`` over tcp://: this node's CURVE secret key file (``NAME.key_secret`` from ``hil keys``,
    mode 0600). Empty: no CURVE (refused on a non-loopback endpoint unless ``insecure``)."""
    curve_server_public_file: str = ""
    """The controller, with CURVE: the plant's public key file (``NAME.key``)."""
    curve_allowed_dir: str = ""
    """The plant, with CURVE: a directory of the public key files (``*.key``) of the controllers it
    admits; any other client is refused by the plant's ZAP handler and counted ``curve_denied``."""
    insecure: bool = False
    """Allow a non-loopback tcp:// endpoint without CURVE (the summary then carries a warning)."""
    up: ImpairmentSpec = ImpairmentSpec()
    """Impairments of the plant -> controller direction (measurements)."""
    down: ImpairmentSpec = ImpairmentSpec()
    """Impairments of the controller -> plant direction (commands)."""
