"""The tap: what a node shows the live view, and the channel the view steers it by.

Each node binds two ZeroMQ sockets beside its link, on ``ipc://`` paths derived from one prefix
(:func:`tap_endpoints`): ``out``, a PUSH socket on which it publishes decimated record rows, its
state and its counters, and ``in``, a PULL socket from which it takes the view's requests
(parameter changes, pause, step, resume). The view (:mod:`hil_bridge.live.server`) connects to
both.

It never blocks the tick. Every message goes out with ``NOBLOCK``; when nobody reads (no view
connected) or the reader lags (``TAP_HWM`` messages queued), the message is dropped and counted
(``drops``). The node looks at the tap once every ``every`` ticks only (an integer comparison on
the other ticks), and reads what the view sent without waiting. A request that is not well formed,
not for this node or not acceptable (a change out of limits) is counted and answered ``refused``,
never obeyed and never fatal.

Messages are msgpack maps with a type ``t``: ``meta`` (columns, units, tunables, rates), ``rows``
(a row of the node's record), ``state`` (``running``, ``paused``, ``ended``), ``stats``
(counters), ``applied`` and ``refused`` (a parameter change), and ``window``: the view's live
THD needs whole cycles of a signal at the full control rate, which the decimated rows do not
hold. Asked (op ``window``: record columns, a number of ticks), the tap keeps those columns of
every row for that many consecutive ticks (an index and an append a tick) and sends them in one
message; the THD itself is computed by the view, never on the tick.
"""

from __future__ import annotations

import time
from array import array
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any, cast

import msgpack
import zmq

from hil_bridge.core.constants import NS_PER_S
from hil_bridge.core.panels import MAX_SIGNALS, THD_MAX_SAMPLES
from hil_bridge.core.protocols import Tunable, Tunes
from hil_bridge.core.records import EventLog

TAP_HWM = 64
"""Messages a tap queues for a slow reader before it drops (about half a second of rows)."""
MAX_REQUEST_BYTES = 4096
"""A request from the view is small; anything larger is cut by libzmq (ZMQ_MAXMSGSIZE)."""
STATS_EVERY_NS = NS_PER_S // 2
"""How often a running node publishes its counters and state (wall time)."""
ROWS_PER_S = 100
"""Rows per second of virtual time a tap publishes (every ``control_rate_hz // 100`` ticks)."""
IPC_PATH_MAX = 107
"""The longest path of a unix socket file (sun_path less its NUL)."""
BATCH_ROWS = 10
"""Rows a tap sends in one message, and how many of its calls pass between two looks at the
view's requests: one message and two socket queries every ``10 * every`` ticks."""
HOLD_SLICE_MS = 50
"""A paused node's wait for the view's next request, between the link's heartbeats."""
WINDOW_MAX_VALUES = THD_MAX_SAMPLES
"""Values (columns x ticks, the tick column included) one ``window`` holds at most: 512 KiB, under
the view's message limit (1 MiB); the limit the config checks a THD panel against."""
WINDOW_MAX_COLUMNS = MAX_SIGNALS


class TapError(ValueError):
    """A tap prefix that cannot be used (the message names what is expected)."""


def tap_endpoints(prefix: str, role: str) -> tuple[str, str]:
    """(out, in) endpoints of ``role``'s tap under ``prefix`` (``ipc://PATH``)."""
    problem = prefix_problem(prefix)
    if problem is not None:
        raise TapError(problem)
    return f"{prefix}.{role}.out", f"{prefix}.{role}.in"


def prefix_problem(prefix: str) -> str | None:
    """Why ``prefix`` cannot be a tap's, or None. Only ``ipc://`` on this machine: its socket
    files, in a private folder, let only this user steer a node."""
    if not prefix.startswith("ipc://") or len(prefix) <= len("ipc://"):
        return f"expected ipc://PATH (a path prefix on this machine), got {prefix!r}"
    path = prefix[len("ipc://"):]
    if len(f"{path}.controller.out".encode()) > IPC_PATH_MAX:
        return f"expected a path of at most {IPC_PATH_MAX - 15} bytes (a unix socket's limit), got {path!r}"
    folder = Path(path).parent
    if not folder.is_dir():
        return f"expected ipc://PATH in an existing folder; {folder} is not one"
    return None


def every_ticks(control_rate_hz: int) -> int:
    """The tap's decimation: a row every this many ticks (:data:`ROWS_PER_S` of virtual time)."""
    return max(1, control_rate_hz // ROWS_PER_S)


class NodeTap:
    """One node's tap: ``after(done, row)`` once ``done >= next`` (ticks completed).

    The plant's tap holds the lockstep clock (``pause``, ``step``, ``resume``); the controller's
    applies parameter changes to its law (``set``), from the tick after the one just stepped.
    """

    def __init__(self, prefix: str, role: str, meta: Mapping[str, Any], every: int,
                 events: EventLog, tunes: Tunes | None = None, lockstep: bool = True,
                 stats: Callable[[], Mapping[str, Any]] = dict) -> None:
        self.role, self.every, self.events, self.tunes = role, every, events, tunes
        self.lockstep, self.stats = lockstep, stats
        self.meta = dict(meta)
        self.counters: Counter[str] = Counter()
        """``published``, ``dropped`` (nobody read, or the reader lagged), ``requests``, and each
        reason a request was refused."""
        self.next = every
        """The tick count at which the loop calls :meth:`after` next."""
        self.state = "running"
        self.paused = False
        self.hold_at: int | None = None
        """Stepping: the tick count at which to pause again."""
        self._stats_ns = 0
        self._batch: list[Sequence[float]] = []
        self._sent_meta = False
        self._window: tuple[list[int], int, array[float]] | None = None
        """A ``window`` being gathered: (record columns, ticks asked, values: tick then the
        columns of each row)."""
        self._meta_asked = False
        """Until the view has asked for the meta once, it goes out with every stats message (the
        first may have gone before the view was connected, and dropped)."""
        out_ep, in_ep = tap_endpoints(prefix, role)
        self.ctx = zmq.Context()
        self.out = self.ctx.socket(zmq.PUSH)
        self.out.setsockopt(zmq.SNDHWM, TAP_HWM)
        self.out.setsockopt(zmq.LINGER, 0)
        self.inp = self.ctx.socket(zmq.PULL)
        self.inp.setsockopt(zmq.RCVHWM, TAP_HWM)
        self.inp.setsockopt(zmq.MAXMSGSIZE, MAX_REQUEST_BYTES)
        self.inp.setsockopt(zmq.LINGER, 0)
        for sock, ep in ((self.out, out_ep), (self.inp, in_ep)):
            path = Path(ep[len("ipc://"):])
            path.unlink(missing_ok=True)  # a file left by a node that was killed
            sock.bind(ep)
            path.chmod(0o600)

    # -- publishing ------------------------------------------------------------------------
    def publish(self, kind: str, **fields: Any) -> None:
        """Send one message, or drop it (counted) if nobody takes it now: never waits. (Asking the
        socket first is cheaper than the exception a refused send raises: about 1 us against 10.)"""
        if not cast(int, self.out.get(zmq.EVENTS)) & zmq.POLLOUT:
            self.counters["dropped"] += 1
            return
        try:
            self.out.send(msgpack.packb({"t": kind, "role": self.role, **fields}), zmq.NOBLOCK)
            self.counters["published"] += 1
        except zmq.Again:
            self.counters["dropped"] += 1

    def publish_meta(self) -> None:
        tunables = [asdict(t) for t in self.tunes.tunables()] if self.tunes is not None else []
        self.publish("meta", **self.meta, every=self.every, tunables=tunables, state=self.state)

    def set_state(self, state: str, **fields: Any) -> None:
        self.state = state
        self.publish("state", state=state, **fields)

    def publish_stats(self, done: int) -> None:
        self.publish("stats", tick=done, state=self.state, tap=dict(self.counters), **self.stats())

    # -- the loop's call -----------------------------------------------------------------
    def after(self, done: int, row: Sequence[float], hold: Callable[[], None] = lambda: None) -> None:
        """``done`` ticks are complete and ``row`` is the last one's record row: publish it, take
        the view's requests, and, paused, hold here (``hold``: the link's keep-alive) until told
        to go on."""
        if self._window is not None:
            self._gather(row)
            if done % self.every and not (self.hold_at is not None and done >= self.hold_at):
                # a row for the window only: the decimated rows stay on the same ticks
                self.next = done + 1 if self._window is not None else (done // self.every + 1) * self.every
                if self.hold_at is not None:
                    self.next = min(self.next, self.hold_at)
                return
        self.next = (done // self.every + 1) * self.every  # both nodes on the same ticks, a step or not
        if self._window is not None:
            self.next = done + 1
        self._batch.append(row)
        stepped = self.hold_at is not None and done >= self.hold_at
        if len(self._batch) < BATCH_ROWS and not stepped and not self.paused:
            if self.hold_at is not None:
                self.next = min(self.next, self.hold_at)
            return
        if not self._sent_meta:
            self._sent_meta = True
            self.publish_meta()
            self.set_state("running", tick=done)
        self.publish("rows", tick=done, rows=self._batch)
        self._batch = []
        self._take(done)
        if self.hold_at is not None and done >= self.hold_at:
            self.hold_at, self.paused = None, True
        if self.paused:
            self._hold(done, hold)
        now = time.monotonic_ns()
        if now - self._stats_ns > STATS_EVERY_NS:
            self._stats_ns = now
            if not self._meta_asked:
                self.publish_meta()
            self.publish_stats(done)
        if self.hold_at is not None:
            self.next = min(self.next, self.hold_at)
        if self._window is not None:
            self.next = min(self.next, done + 1)

    def _gather(self, row: Sequence[float]) -> None:
        """One row into the window being gathered; the window sent once it is whole."""
        assert self._window is not None
        columns, ticks, values = self._window
        values.append(row[0])
        for c in columns:
            values.append(row[c])
        if len(values) >= ticks * (len(columns) + 1):
            self._window = None
            self.publish("window", columns=[self.meta["columns"][c] for c in columns], ticks=ticks,
                         values=values.tobytes())

    def _hold(self, done: int, hold: Callable[[], None]) -> None:
        self.set_state("paused", tick=done)
        self.publish_stats(done)
        while self.paused:
            hold()
            if self.inp.poll(HOLD_SLICE_MS):
                self._take(done)
        self.set_state("running", tick=done)

    def _take(self, done: int) -> None:
        """Every request waiting now, none waited for."""
        while cast(int, self.inp.get(zmq.EVENTS)) & zmq.POLLIN:
            try:
                raw = self.inp.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            self.counters["requests"] += 1
            try:
                msg = msgpack.unpackb(raw, raw=False, strict_map_key=True)
            except Exception:  # msgpack raises several kinds on hostile bytes
                self._refuse("malformed", "not a msgpack message")
                continue
            if not isinstance(msg, dict) or not isinstance(msg.get("op"), str):
                self._refuse("malformed", "expected a map with an op")
                continue
            self._request(msg, done)

    def _refuse(self, counter: str, reason: str, **fields: Any) -> None:
        self.counters[counter] += 1
        self.publish("refused", reason=reason, **fields)

    def _request(self, msg: Mapping[str, Any], done: int) -> None:
        op = msg["op"]
        if op == "meta":
            self._meta_asked = True
            self.publish_meta()
            self.publish_stats(done)
        elif op in ("pause", "step", "resume") and self.role == "plant":
            if not self.lockstep:
                self._refuse("refused_clock", f"{op}: only a lockstep run's clock can be held")
                return
            n = msg.get("n", 1)
            if op == "step" and (type(n) is not int or not 1 <= n <= 10**9):
                self._refuse("refused_clock", f"step expects a whole number of ticks >= 1, got {n!r}")
                return
            self.paused = op == "pause"
            self.hold_at = done + n if op == "step" else None
        elif op == "window":
            self._ask_window(msg.get("columns"), msg.get("ticks"))
        elif op == "set" and self.role == "controller":
            self._set(msg.get("name"), msg.get("value"), done)
        else:
            self._refuse("refused_op", f"the {self.role} takes no {op!r} request")

    def _ask_window(self, columns: object, ticks: object) -> None:
        names = self.meta.get("columns", [])
        if (not isinstance(columns, list) or not 1 <= len(columns) <= WINDOW_MAX_COLUMNS
                or any(type(c) is not int or not 0 <= c < len(names) for c in columns)):
            self._refuse("refused_window", f"window expects 1 to {WINDOW_MAX_COLUMNS} column indices "
                         f"of this record (0 to {len(names) - 1}), got {columns!r}")
            return
        if type(ticks) is not int or not 1 <= ticks <= WINDOW_MAX_VALUES // (len(columns) + 1):
            self._refuse("refused_window", f"window expects 1 to {WINDOW_MAX_VALUES // (len(columns) + 1)} "
                         f"ticks of {len(columns)} columns, got {ticks!r}")
            return
        if self._window is None:  # (one at a time: another asked meanwhile is the same one)
            self._window = (list(columns), ticks, array("d"))

    def _set(self, name: object, value: object, done: int) -> None:
        tunable = self.tunable(name)
        problem = (f"{name!r} is not a parameter of this law" if tunable is None
                   else tunable.problem(value))
        if problem is not None:
            self._refuse("refused_set", problem, name=str(name))
            return
        assert self.tunes is not None and tunable is not None and isinstance(value, (int, float))
        self.tunes.set_tunable(tunable.name, value)
        # Applied before the step of tick ``done``: hil sim --replay applies it there too.
        self.events.emit("param", tick=done, name=tunable.name, value=value, old=tunable.value)
        self.publish("applied", tick=done, name=tunable.name, value=value, old=tunable.value)
        self.publish_meta()

    def tunable(self, name: object) -> Tunable | None:
        if self.tunes is None or not isinstance(name, str):
            return None
        return next((t for t in self.tunes.tunables() if t.name == name), None)

    def close(self, state: str, reason: str, done: int) -> None:
        """The node's last word (its last rows, its end and why), then the sockets closed."""
        if self._batch:
            self.publish("rows", tick=done, rows=self._batch)
        self.publish_stats(done)
        self.set_state(state, reason=reason, tick=done)
        self.out.setsockopt(zmq.LINGER, 200)  # a reader that is there gets the end
        self.out.close()
        self.inp.close()
        self.ctx.term()


def recorded_changes(events: Sequence[Mapping[str, Any]]) -> dict[int, list[tuple[str, float]]]:
    """The parameter changes a run's controller applied: tick -> [(name, value)], in order."""
    out: dict[int, list[tuple[str, float]]] = {}
    for e in events:
        if e.get("source") == "controller" and e.get("event") == "param":
            out.setdefault(int(e["tick"]), []).append((str(e["name"]), e["value"]))
    return out
