"""``--scheduler``: runs of ``hil sweep``, ``hil margin`` and ``hil tune`` on a Dask cluster.

``tcp://HOST:PORT`` connects to a running ``dask scheduler`` (its workers started anywhere with
``dask worker tcp://HOST:PORT``, the project installed); ``local:N`` starts a
``dask.distributed.LocalCluster`` of N worker processes on loopback for the command's lifetime.
The default, without ``--scheduler``, stays the local process pool (:class:`hil_bridge.tools.sweep.Runner`).

Each task is one whole run, the same function the pool calls (a :class:`~hil_bridge.tools.sweep.Task`
-> its row, or a tuning job -> its cost), so the rows are the same bit for bit whatever runs them.
A worker reads the config files by the paths given on the command line (run it from a checkout of
the same commit, or where the same paths hold the same files) and writes each run's folder on its
own machine; the row comes back. Dask is an optional extra: ``pip install 'hil-bench[dask]'``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any

from hil_bridge.core.errors import ConfigError

CONNECT_TIMEOUT_S = 10.0
"""How long connecting to a scheduler may take before the command gives up (exit 2)."""
MAX_LOCAL_WORKERS = 256


def parse_scheduler(text: str) -> tuple[str, Any]:
    """``tcp://HOST:PORT`` -> ("tcp", the address); ``local:N`` -> ("local", N). ConfigError naming
    ``--scheduler`` otherwise."""
    from hil_bridge.link.endpoints import tcp_parts
    if text.startswith("local:"):
        n_text = text[len("local:"):]
        if not n_text.isdigit() or not 1 <= int(n_text) <= MAX_LOCAL_WORKERS:
            raise ConfigError("command line", "--scheduler", f"expected local:N with N worker processes, "
                              f"1 to {MAX_LOCAL_WORKERS}; got {text!r}")
        return "local", int(n_text)
    parts = tcp_parts(text)
    if parts is not None:
        host, port = parts
        if host and port.isdigit() and 0 < int(port) < 65536:
            return "tcp", text
    raise ConfigError("command line", "--scheduler", f"expected tcp://HOST:PORT (a Dask scheduler) or "
                      f"local:N (a LocalCluster of N worker processes), got {text!r}")


class DaskRunner:
    """Runs tasks on a Dask cluster: :meth:`run` as :class:`hil_bridge.tools.sweep.Runner`'s (rows
    in the order they finish), :meth:`map` in order (a tuning swarm's costs)."""

    def __init__(self, text: str) -> None:
        kind, where = parse_scheduler(text)
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise ConfigError("command line", "--scheduler", "expected Dask installed: pip install "
                              "'hil-bench[dask]' (dask and distributed)") from None
        self.address = text
        self.cluster: Any = None
        self.client: Any = None
        try:
            if kind == "local":
                # one single-threaded process per worker (a run is CPU-bound Python), loopback only,
                # no dashboard (nothing to serve, no port to find)
                self.cluster = LocalCluster(n_workers=where, threads_per_worker=1, processes=True,
                                            host="127.0.0.1", dashboard_address=None,
                                            silence_logs=logging.ERROR)
                self.client = Client(self.cluster, timeout=CONNECT_TIMEOUT_S)
            else:
                self.client = Client(where, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            self.close()
            reason = str(exc) or type(exc).__name__
            raise ConfigError("command line", "--scheduler", f"expected a reachable Dask scheduler at "
                              f"{text}: {reason}") from None

    def __enter__(self) -> DaskRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close(terminate=exc[0] is not None)

    @property
    def workers(self) -> int:
        """Worker processes the scheduler has now."""
        return len(self.client.scheduler_info().get("workers", {})) if self.client is not None else 0

    def run(self, tasks: Sequence[Any], on_row: Callable[[dict[str, Any]], None]) -> None:
        """Call ``on_row`` with each task's row as it finishes (:func:`hil_bridge.tools.sweep.run_or_report`
        on a worker). KeyboardInterrupt cancels the tasks not yet finished and propagates."""
        from distributed import as_completed

        from hil_bridge.tools.sweep import run_or_report
        if not tasks:
            return
        futures = self.client.map(run_or_report, list(tasks), pure=False)
        try:
            for future in as_completed(futures):
                on_row(future.result())
        except BaseException:
            self.client.cancel(futures)
            raise

    def map(self, fn: Callable[[Any], Any], jobs: Sequence[Any]) -> list[Any]:
        """``[fn(j) for j in jobs]``, each call a task on a worker."""
        futures = self.client.map(fn, list(jobs), pure=False)
        try:
            return list(self.client.gather(futures))
        except BaseException:
            self.client.cancel(futures)
            raise

    def close(self, terminate: bool = False) -> None:
        """Disconnect; a LocalCluster is shut down with its worker processes."""
        if self.client is not None:
            self.client.close()
            self.client = None
        if self.cluster is not None:
            self.cluster.close()
            self.cluster = None
