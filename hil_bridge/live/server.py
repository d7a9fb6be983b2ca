"""The live view's server: one page on 127.0.0.1, fed over a websocket.

Live (``hil run --live``, ``hil watch PREFIX``) it connects to both nodes' taps
(:mod:`hil_bridge.live.tap`), keeps the recent rows, and forwards what the nodes publish to every
open page in batches of :data:`BATCH_S`. A page's request is checked here against what the nodes
said of themselves (their tunables and limits, the run's mode and state); a request that fails is
answered on the page with the reason and nothing goes to the node.

A finished run (``hil view RUN``) is read from its folder: the records, thinned to
:data:`VIEW_POINTS` rows, its parameter changes and how each node ended.

Stack: Starlette (the ASGI app) under uvicorn with the websockets library; the page's charts are
uPlot, vendored into ``static/vendor`` from npm by ``make setup`` (no CDN: the page works offline).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import threading
import time
from collections import deque
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zmq
import zmq.asyncio
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from hil_bridge.analysis import power
from hil_bridge.core.panels import PanelSpec, checked_panels, default_panels, page_panels
from hil_bridge.core.protocols import Tunable
from hil_bridge.core.records import load_record, read_events, records_in
from hil_bridge.live.tap import TAP_HWM, tap_endpoints

STATIC = Path(__file__).parent / "static"
ROLES = ("plant", "controller")
KEEP_ROWS = 3000
"""Rows of each node the server keeps for a page that opens mid-run (30 s of virtual time)."""
BATCH_S = 0.05
"""How often the pages get what came in (s)."""
VIEW_POINTS = 4000
"""Rows of a finished run sent to the page (the record thinned evenly)."""
MAX_PAGE_BYTES = 4096
"""A page's request is small; a larger one is refused."""
PAGE_ROWS_PER_S = 200
"""Rows of each node a page gets per second of wall time at most: a lockstep run going 20 times
faster than real time sends 2000 a second; the server passes every 2nd, 4th, ... row of the
same ticks for both nodes (the stride a power of two, set once a second)."""
THD_EVERY_S = 0.5
"""How often (wall time) the server asks a node for a THD window while a page is open: the
window's rows cost the node an append a tick while it gathers them, so not back to back."""
THD_TIMEOUT_S = 10.0
"""A window asked for and not received (dropped by a full tap, a node paused) is asked again."""
THD_KEEP = 600
"""THD values kept for a page that opens mid-run."""


def thd_entry(panel: int, spec: PanelSpec, ticks: np.ndarray, values: dict[str, np.ndarray],
              rate_hz: float) -> dict[str, Any]:
    """The THD (%) of each signal over one window of whole cycles (``ticks``: its record ticks,
    consecutive), by the summary's own code (:func:`hil_bridge.analysis.power.harmonics`)."""
    return {"t": "thd", "panel": panel, "from_tick": int(ticks[0]), "tick": int(ticks[-1]),
            "t_s": (float(ticks[-1]) + 1.0) / rate_hz,
            "values": {name: power.thd_pct(power.harmonics(x, rate_hz, spec.fundamental_hz, spec.cycles))
                       for name, x in values.items()}}


def _finite_tree(value: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = _finite(value)
    return out


def _finite(value: Any) -> Any:
    """JSON has no NaN or infinity: they go to the page as null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list):
        return [_finite(v) for v in value]
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    return value


class Hub:
    """What the pages share: each node's meta, state, counters and recent rows; the open pages."""

    def __init__(self, prefix: str | None = None, panels: list[PanelSpec] | None = None) -> None:
        self.prefix = prefix
        self.panels = panels
        """The config's panels (``hil run --live``, ``hil watch --config``); None: the plant's
        defaults, once a node has said which plant it is."""
        self.thd: deque[dict[str, Any]] = deque(maxlen=THD_KEEP)
        self._thd_asked: dict[int, float] = {}
        """THD panel -> when its window was asked for (monotonic s), while it is awaited."""
        self._thd_next = 0.0
        self._thd_turn = 0
        self.meta: dict[str, dict[str, Any]] = {}
        self.state: dict[str, dict[str, Any]] = {}
        self.stats: dict[str, dict[str, Any]] = {}
        self.rows: dict[str, deque[list[Any]]] = {r: deque(maxlen=KEEP_ROWS) for r in ROLES}
        self.applied: list[dict[str, Any]] = []
        self.pages: set[WebSocket] = set()
        self.pending: list[dict[str, Any]] = []
        self.counters = {"from_nodes": 0, "malformed": 0, "refused_requests": 0, "sent_requests": 0,
                         "thd_windows": 0}
        self.ctx = zmq.asyncio.Context()
        self.inbound: dict[str, zmq.asyncio.Socket] = {}
        self.outbound: dict[str, zmq.asyncio.Socket] = {}
        self.view: dict[str, Any] | None = None
        self.stride = 1
        """Rows passed to the pages: one tap row in ``stride`` (:data:`PAGE_ROWS_PER_S`)."""
        self._arrived = 0
        self._since = 0.0

    # -- the nodes' side ------------------------------------------------------------------
    def connect(self) -> None:
        assert self.prefix is not None
        for role in ROLES:
            out_ep, in_ep = tap_endpoints(self.prefix, role)
            sub = self.ctx.socket(zmq.PULL)
            sub.setsockopt(zmq.RCVHWM, TAP_HWM)
            sub.setsockopt(zmq.MAXMSGSIZE, 1 << 20)
            sub.setsockopt(zmq.LINGER, 0)
            sub.connect(out_ep)
            req = self.ctx.socket(zmq.PUSH)
            req.setsockopt(zmq.SNDHWM, TAP_HWM)
            req.setsockopt(zmq.LINGER, 0)
            req.setsockopt(zmq.IMMEDIATE, 1)  # no queue for a node not there yet: Again, retried
            req.connect(in_ep)
            self.inbound[role], self.outbound[role] = sub, req

    async def listen(self, role: str) -> None:
        sock = self.inbound[role]
        while True:
            raw = await sock.recv()
            try:
                msg = msgpack.unpackb(raw, raw=False)
                if not isinstance(msg, dict) or msg.get("role") != role:
                    raise ValueError("not a tap message")
            except Exception:
                self.counters["malformed"] += 1
                continue
            self.counters["from_nodes"] += 1
            self.take(role, msg)

    def take(self, role: str, msg: dict[str, Any]) -> None:
        kind = msg.get("t")
        if kind == "meta":
            self.meta[role] = msg
        elif kind == "state":
            self.state[role] = msg
        elif kind == "stats":
            self.stats[role] = msg
        elif kind == "rows":
            rows = msg.get("rows")
            if not isinstance(rows, list):
                self.counters["malformed"] += 1
                return
            msg["rows"] = [r for r in rows if isinstance(r, list) and r and self._passes(role, r[0])]
            self.rows[role].extend([r[0], r] for r in msg["rows"])
        elif kind == "applied":
            self.applied.append(msg)
        elif kind == "window":
            self.window(role, msg)
            return
        self.pending.append(msg)

    # -- the live THD ---------------------------------------------------------------------
    def page_panels(self) -> list[dict[str, Any]]:
        if self.view is not None:
            return list(self.view["panels"])
        return page_panels(self._panels())

    def _panels(self) -> list[PanelSpec]:
        if self.panels is not None:
            return self.panels
        m = next(iter(self.meta.values()), {})
        return default_panels(str(m.get("plant", "")), {"plant": {"model": m.get("plant", "")}},
                              float(m.get("rate_hz") or 1))

    def _thd_role(self, spec: PanelSpec) -> str:
        return spec.signals[0].split(".")[0]

    def thd_request(self, now: float) -> tuple[str, dict[str, Any]] | None:
        """(node, request) for the next THD window to ask for now, or None: one panel at a time,
        every :data:`THD_EVERY_S` while a page is open and the node runs."""
        thd = [(i, p) for i, p in enumerate(self._panels()) if p.kind == "thd"]
        if not thd or not self.pages or now < self._thd_next:
            return None
        self._thd_asked = {i: at for i, at in self._thd_asked.items() if now - at < THD_TIMEOUT_S}
        if self._thd_asked:
            return None
        i, spec = thd[self._thd_turn % len(thd)]
        self._thd_turn += 1
        role = self._thd_role(spec)
        meta = self.meta.get(role)
        if meta is None or self.state.get(role, {}).get("state") not in ("running", "paused"):
            return None
        names = [s.split(".", 1)[1] for s in spec.signals if s.startswith(f"{role}.")]
        columns = meta.get("columns", [])
        if any(n not in columns for n in names):
            return None
        ticks, _ = power.window_samples(float(meta.get("rate_hz") or 1), spec.fundamental_hz, spec.cycles)
        self._thd_asked[i], self._thd_next = now, now + THD_EVERY_S
        return role, {"op": "window", "columns": [columns.index(n) for n in names], "ticks": ticks}

    async def ask_thd(self) -> None:
        while True:
            await asyncio.sleep(0.1)
            ask = self.thd_request(time.monotonic())
            if ask is not None:
                with contextlib.suppress(zmq.Again):
                    await self.outbound[ask[0]].send(msgpack.packb(ask[1]), zmq.NOBLOCK)

    def window(self, role: str, msg: dict[str, Any]) -> None:
        """A node's window of consecutive rows: the THD of the panel that asked for it, to the
        pages. A window that is not what was asked for, or not consecutive, is counted and dropped."""
        meta = self.meta.get(role, {})
        names, ticks, raw = msg.get("columns"), msg.get("ticks"), msg.get("values")
        match = [i for i in self._thd_asked
                 if self._thd_role(p := self._panels()[i]) == role
                 and names == [s.split(".", 1)[1] for s in p.signals]]
        if (not match or not isinstance(raw, bytes) or type(ticks) is not int or not isinstance(names, list)
                or len(raw) != 8 * ticks * (len(names) + 1)):
            self.counters["malformed"] += 1
            return
        rows = np.frombuffer(raw, dtype=np.float64).reshape(ticks, len(names) + 1)
        rate = float(meta.get("rate_hz") or 1)
        i = match[0]
        spec = self._panels()[i]
        if (power.window_samples(rate, spec.fundamental_hz, spec.cycles)[0] != ticks
                or not np.all(np.diff(rows[:, 0]) == 1.0) or not np.all(np.isfinite(rows))):
            self.counters["malformed"] += 1
            return
        del self._thd_asked[i]
        entry = thd_entry(i, spec, rows[:, 0], {f"{role}.{n}": rows[:, j + 1] for j, n in enumerate(names)},
                          rate)
        self.counters["thd_windows"] += 1
        self.thd.append(entry)
        self.pending.append(entry)

    def _passes(self, role: str, tick: object) -> bool:
        """Whether a row (of ``tick``) goes to the pages (the same ticks of both nodes pass)."""
        every = self.meta.get(role, {}).get("every")
        if not isinstance(tick, (int, float)) or not isinstance(every, int) or every < 1:
            return True
        tick = int(tick) + 1
        if role == "plant":
            self._arrived += 1
            now = time.monotonic()
            if now - self._since >= 1.0:
                rate = self._arrived / (now - self._since) if self._since else 0.0
                self._arrived, self._since = 0, now
                while rate / self.stride > PAGE_ROWS_PER_S:
                    self.stride *= 2
                while self.stride > 1 and rate / (self.stride // 2) <= PAGE_ROWS_PER_S:
                    self.stride //= 2
        return (tick // every) % self.stride == 0

    async def ask_meta(self) -> None:
        """Ask each node for its meta until it has answered (a node may start after the view)."""
        while True:
            for role in ROLES:
                if role not in self.meta or self.state.get(role, {}).get("state") == "handshake":
                    with contextlib.suppress(zmq.Again):
                        await self.outbound[role].send(msgpack.packb({"op": "meta"}), zmq.NOBLOCK)
            await asyncio.sleep(0.5)

    async def flush(self) -> None:
        while True:
            await asyncio.sleep(BATCH_S)
            if not self.pending:
                continue
            batch, self.pending = self.pending, []
            text = json.dumps({"t": "batch", "messages": _finite(batch)})
            for page in list(self.pages):
                try:
                    await asyncio.wait_for(page.send_text(text), 2.0)
                except Exception:  # a page that left or stalls: dropped, the run goes on
                    self.pages.discard(page)

    # -- the pages' side ------------------------------------------------------------------
    def hello(self) -> dict[str, Any]:
        if self.view is not None:
            return {"t": "hello", "mode": "view", **self.view}
        return _finite_tree({"t": "hello", "mode": "live", "meta": self.meta, "state": self.state,
                        "stats": self.stats, "rows": {r: list(v) for r, v in self.rows.items()},
                        "applied": self.applied, "thd": list(self.thd)})

    def problem(self, req: Any) -> tuple[str | None, str | None]:
        """(the node to send ``req`` to, None) or (None, why it is refused)."""
        if self.view is not None:
            return None, "this is a finished run: nothing can change"
        if not isinstance(req, dict) or not isinstance(req.get("op"), str):
            return None, "expected a request with an op"
        op = req["op"]
        if op == "set":
            meta = self.meta.get("controller")
            if meta is None:
                return None, "the controller has not shown its parameters yet"
            if self._ended("controller"):
                return None, "the controller has ended: nothing can change"
            tunables = {t["name"]: Tunable(**t) for t in meta.get("tunables", [])}
            name = req.get("name")
            if name not in tunables:
                known = ", ".join(tunables) or "none"
                return None, f"unknown parameter {name!r} (this law's: {known})"
            why = tunables[name].problem(req.get("value"))
            return (None, why) if why else ("controller", None)
        if op in ("pause", "step", "resume"):
            meta = self.meta.get("plant")
            if meta is None:
                return None, "the plant has not started yet"
            if meta.get("mode") != "lockstep":
                return None, f"{op}: only a lockstep run's clock can be held (this run is {meta.get('mode')})"
            if self._ended("plant"):
                return None, "the plant has ended: nothing can change"
            n = req.get("n", 1)
            if op == "step" and (type(n) is not int or not 1 <= n <= 10**9):
                return None, f"step expects a whole number of ticks >= 1, got {n!r}"
            return "plant", None
        return None, f"unknown request {op!r} (expected set, pause, step or resume)"

    def _ended(self, role: str) -> bool:
        return self.state.get(role, {}).get("state") == "ended"

    async def request(self, page: WebSocket, text: str) -> None:
        try:
            req = json.loads(text) if len(text) <= MAX_PAGE_BYTES else None
        except json.JSONDecodeError:
            req = None
        role, why = self.problem(req)
        if role is None:
            self.counters["refused_requests"] += 1
            await page.send_text(json.dumps({"t": "refused", "reason": why or "refused",
                                             "request": req if isinstance(req, dict) else None}))
            return
        assert isinstance(req, dict)
        body = {k: req[k] for k in ("op", "name", "value", "n") if k in req}
        try:
            await self.outbound[role].send(msgpack.packb(body), zmq.NOBLOCK)
            self.counters["sent_requests"] += 1
            await page.send_text(json.dumps({"t": "sent", "request": body}))
        except zmq.Again:
            await page.send_text(json.dumps({"t": "refused", "reason": f"the {role} is not reachable",
                                             "request": body}))


def load_view(run: Path) -> dict[str, Any]:
    """A finished run for the page: each record thinned to :data:`VIEW_POINTS` rows, its meta
    as the nodes would have sent it, the parameter changes, and how each node ended."""
    meta: dict[str, Any] = {}
    rows: dict[str, list[Any]] = {}
    state: dict[str, Any] = {}
    names = records_in(run)
    for role in names:
        rec = load_record(run / role)
        step = max(1, math.ceil(len(rec) / VIEW_POINTS))
        data = np.asarray(rec.data[::step])
        meta[role] = {"columns": list(rec.columns), "units": list(rec.units), "tunables": [],
                      "groups": {k: list(v) for k, v in rec.groups.items()}}
        rows[role] = [[int(r[0]), r.tolist()] for r in data]
    events = read_events(run)
    for e in events:
        if e.get("event") == "started" and e.get("source") in ROLES:
            meta.get(e["source"], {}).update(mode=e.get("mode"))
    config = run / "config.toml"
    resolved: dict[str, Any] = {}
    if config.exists():
        import tomllib
        resolved = tomllib.loads(config.read_text())
        for m in meta.values():
            m.update(name=resolved.get("run", {}).get("name", run.name),
                     plant=str(resolved.get("plant", {}).get("model", "")),
                     rate_hz=resolved.get("run", {}).get("control_rate_hz"))
    rate = float(resolved.get("run", {}).get("control_rate_hz") or 1)
    panels = checked_panels(resolved.get("live"), {r: m["columns"] for r, m in meta.items()},
                            {r: m["groups"] for r, m in meta.items()}, resolved, rate, str(config))
    thd = []
    for i, spec in enumerate(panels):  # the summary's own windows: consecutive, from the run's start
        if spec.kind != "thd":
            continue
        role = spec.signals[0].split(".")[0]
        rec = load_record(run / role)
        n, _ = power.window_samples(rate, spec.fundamental_hz, spec.cycles)
        for k in range(len(rec) // n):
            window = slice(k * n, (k + 1) * n)
            thd.append(thd_entry(i, spec, rec.data[window, 0],
                                 {s: rec[s.split(".", 1)[1]][window] for s in spec.signals}, rate))
    for role in (*names, "offline"):
        path = run / f"{role}.node.json"
        if path.exists():
            body = json.loads(path.read_text())
            state[role if role in ROLES else "plant"] = {"state": "ended", "reason": body.get("reason"),
                                                         "tick": body.get("ticks")}
    applied = [{"t": "applied", "tick": e["tick"], "name": e["name"], "value": e["value"],
                "old": e.get("old")} for e in events if e.get("event") == "param"]
    return _finite_tree({"meta": meta, "rows": rows, "state": state, "applied": applied, "run": str(run),
                         "panels": page_panels(panels), "thd": thd})


def _exit_with(pid: int) -> None:
    while True:
        time.sleep(1.0)
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            os.kill(os.getpid(), signal.SIGINT)  # uvicorn's own orderly stop
            return
        except PermissionError:
            continue


def app(hub: Hub) -> Starlette:
    """The page, its files and its websocket, around ``hub``."""

    async def index(request: Request) -> Response:
        return FileResponse(STATIC / "index.html")

    async def panels(request: Request) -> Response:
        return JSONResponse(hub.page_panels())

    async def socket(ws: WebSocket) -> None:
        await ws.accept()
        hub.pages.add(ws)
        try:
            await ws.send_text(json.dumps(hub.hello()))
            while True:
                await hub.request(ws, await ws.receive_text())
        except (WebSocketDisconnect, RuntimeError):
            pass  # the page left: nothing else changes
        finally:
            hub.pages.discard(ws)

    @contextlib.asynccontextmanager
    async def lifespan(_: Starlette) -> AsyncIterator[None]:
        tasks = [asyncio.create_task(hub.flush())]
        if hub.prefix is not None:
            hub.connect()
            tasks += [asyncio.create_task(hub.listen(r)) for r in ROLES]
            tasks += [asyncio.create_task(hub.ask_meta()), asyncio.create_task(hub.ask_thd())]
        try:
            yield
        finally:
            for t in tasks:
                t.cancel()
            for sock in [*hub.inbound.values(), *hub.outbound.values()]:
                sock.close(0)

    return Starlette(routes=[Route("/", index), Route("/panels", panels), WebSocketRoute("/ws", socket),
                             Mount("/static", StaticFiles(directory=STATIC))], lifespan=lifespan)


def serve(hub: Hub, listener: socket.socket, quiet: bool = False, exit_with: int | None = None) -> None:
    """Serve the page on ``listener`` (a socket listening on 127.0.0.1) until interrupted (SIGINT,
    SIGTERM), or until the process ``exit_with`` (``hil run``'s launcher) is gone, however it
    ended. The socket is bound before its port is printed: the printed port is this server's."""
    import uvicorn
    if exit_with is not None:
        threading.Thread(target=_exit_with, args=(exit_with,), daemon=True).start()
    config = uvicorn.Config(app(hub), log_level="warning", ws="websockets-sansio", lifespan="on")
    server = uvicorn.Server(config)
    if not quiet:
        print(f"live view: http://127.0.0.1:{listener.getsockname()[1]}/", flush=True)
    server.run(sockets=[listener])

