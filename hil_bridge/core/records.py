"""Records: what each node saw and sent, one row per tick, streamed to disk as the run goes.

A record is two files: ``NAME.f64`` (rows of little-endian float64, appended and flushed at least
twice a second, so a killed run keeps what it had) and ``NAME.json`` (column names, units, and
which columns hold wall-clock timing and so differ between runs). Load one with::

    from hil_bridge.core.records import load_record; rec = load_record("runs/…/plant")

and in MATLAB after ``hil export RUN --format mat``: ``r = load('plant.mat')``.
"""

from __future__ import annotations

import json
import os
import time
from array import array
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from hil_bridge.core.protocols import law_extras
from hil_bridge.core.signals import SignalTable

FLUSH_INTERVAL_S = 0.5

REALTIME_FLUSH_BYTES = 16 * 1024
"""A real-time node writes its record in pieces of this size (bytes) instead of half a second at
once: at 10 kHz half a second of a node's rows is about 1.2 MB, and a 1.3 MB write took 0.54 ms
(median) on the shared 2-vCPU VM, five ticks in one; 16 KiB took 9 us there."""

PLANT_CLOCK = SignalTable.of(("tick", "1"), ("t_s", "s"), ("lateness_ns", "ns"), ("rtt_ns", "ns"),
                             ("missed", "1"))
"""The first columns of a plant record: the tick, its time, and the node's wall-clock timing."""
CONTROLLER_CLOCK = SignalTable.of(("tick", "1"), ("t_s", "s"), ("compute_ns", "ns"))
"""The first columns of a controller record: the tick, its time, the law's compute time."""
PLANT_TIMING = ("lateness_ns", "rtt_ns", "missed")
"""The plant record's columns that hold wall-clock timing (so differ between runs)."""
CONTROLLER_TIMING = ("compute_ns",)


@dataclass(frozen=True)
class RecordLayout:
    """The columns of one node's record: its clock, then named groups of signals, in order.

    The one definition of where a value sits in a row: the cores build their rows in this order,
    the compiled loops write their rows by :meth:`span`, the tuner reads its cost from them, and
    the record header names the groups (``groups`` in ``NAME.json``)."""

    clock: SignalTable
    timing: tuple[str, ...]
    groups: tuple[tuple[str, SignalTable], ...]
    """(group name, its signals), in the order of the row."""

    @property
    def columns(self) -> SignalTable:
        out = self.clock
        for _, table in self.groups:
            out = out + table
        return out

    def group(self, name: str) -> SignalTable:
        return dict(self.groups)[name]

    def span(self, name: str) -> slice:
        """The columns of group ``name`` (or ``"clock"``) in a row."""
        if name == "clock":
            return slice(0, len(self.clock))
        start = len(self.clock)
        for group, table in self.groups:
            if group == name:
                return slice(start, start + len(table))
            start += len(table)
        raise KeyError(f"no group {name!r} in this record (groups: {', '.join(g for g, _ in self.groups)})")

    def index(self, name: str) -> int:
        """The column of signal ``name``."""
        return self.columns.index(name)

    @property
    def meta(self) -> dict[str, Any]:
        """The record header's ``groups`` entry."""
        return {"groups": {group: table.names for group, table in self.groups}}


def plant_layout(model: Any) -> RecordLayout:
    """A plant record: clock and timing, then the model's ``state``, ``inputs`` and ``extras``
    (the state at the start of the tick and the input held from its first sub-step)."""
    return RecordLayout(PLANT_CLOCK, PLANT_TIMING, (("state", model.state), ("inputs", model.inputs),
                                                   ("extras", model.extras)))


def controller_layout(law: Any) -> RecordLayout:
    """A controller record: clock and compute time, then the law's ``inputs`` (as its ADCs
    delivered them), ``references``, ``outputs`` and ``extras``."""
    return RecordLayout(CONTROLLER_CLOCK, CONTROLLER_TIMING,
                        (("inputs", law.inputs), ("references", law.references), ("outputs", law.outputs),
                         ("extras", law_extras(law))))


class Recorder:
    """Rows buffered in memory and written to ``NAME.f64`` at least every
    :data:`FLUSH_INTERVAL_S`; with ``flush_bytes`` also whenever that many bytes are waiting, so
    that no single row's write takes long (a real-time node: see :data:`REALTIME_FLUSH_BYTES`).

    With ``in_memory`` the header is written but the rows stay here (:meth:`data`) and no
    ``NAME.f64`` is made: for a run whose records would be removed once summarised (a sweep's).
    Its blocks are kept as given, not copied: a caller that writes one must not change it."""

    def __init__(self, base: Path, columns: SignalTable, timing: Sequence[str] = (),
                 meta: dict[str, Any] | None = None, flush_bytes: int = 0, in_memory: bool = False) -> None:
        self.base, self.columns, self.n = base, columns, len(columns)
        self.flush_bytes = flush_bytes
        """Flush once this many bytes are buffered (bytes; 0: only every FLUSH_INTERVAL_S)."""
        self._flush_values = flush_bytes // 8 if flush_bytes > 0 and not in_memory else 1 << 62
        base.parent.mkdir(parents=True, exist_ok=True)
        header = {"columns": list(columns.names), "units": list(columns.units),
                  "timing": list(timing), "dtype": "<f8", **(meta or {})}
        base.with_suffix(".json").write_text(json.dumps(header, indent=1) + "\n")
        self._file: BinaryIO | None = None if in_memory else open(base.with_suffix(".f64"), "wb")
        self._blocks: list[np.ndarray] = []
        """In memory: the rows so far, block by block."""
        self._rows = array("d")
        self.rows = 0
        self._next_flush = time.monotonic() + FLUSH_INTERVAL_S

    def write(self, row: Sequence[float]) -> None:
        """Append one row (exactly one value per column)."""
        if len(row) != self.n:
            raise ValueError(f"{self.base.name}: row of {len(row)} values, expected {self.n}")
        if type(row) is list:
            self._rows.fromlist(row)  # a third of extend's cost, which appends value by value
        else:
            self._rows.extend(row)
        self.rows += 1
        if self._file is not None and (len(self._rows) >= self._flush_values
                                       or time.monotonic() >= self._next_flush):
            self.flush()

    def write_block(self, rows: np.ndarray) -> None:
        """Append rows at once (a 2-D array, one column per record column)."""
        if rows.ndim != 2 or rows.shape[1] != self.n:
            raise ValueError(f"{self.base.name}: block of shape {rows.shape}, expected (rows, {self.n})")
        if self._file is None:
            self.flush()  # rows written one by one before this block
            self._blocks.append(np.asarray(rows, dtype="<f8"))
            self.rows += len(rows)
            return
        self._rows.frombytes(np.ascontiguousarray(rows, dtype="<f8").tobytes())
        self.rows += len(rows)
        if time.monotonic() >= self._next_flush:
            self.flush()

    def flush(self) -> None:
        if self._file is None:
            if self._rows:
                self._blocks.append(np.frombuffer(self._rows, dtype="<f8").reshape(-1, self.n))
                self._rows = array("d")
            return
        self._rows.tofile(self._file)
        self._file.flush()
        self._rows = array("d")
        self._next_flush = time.monotonic() + FLUSH_INTERVAL_S

    def data(self) -> np.ndarray:
        """In memory: every row so far, (rows, columns), as ``NAME.f64`` would hold them."""
        self.flush()
        if not self._blocks:
            return np.zeros((0, self.n))
        if len(self._blocks) > 1:
            self._blocks = [np.concatenate(self._blocks)]
        return self._blocks[0]

    def close(self) -> None:
        if self._file is not None and not self._file.closed:
            self.flush()
            os.fsync(self._file.fileno())
            self._file.close()


@dataclass(frozen=True)
class Record:
    """A loaded record: ``data`` has one row per tick; ``rec["x"]`` is one column."""

    name: str
    columns: tuple[str, ...]
    units: tuple[str, ...]
    timing: tuple[str, ...]
    data: np.ndarray
    groups: dict[str, tuple[str, ...]] = field(default_factory=dict)
    """Named column groups (e.g. a law's ``inputs``, ``references``, ``outputs``)."""

    def __getitem__(self, column: str) -> np.ndarray:
        return self.data[:, self.columns.index(column)]

    def __contains__(self, column: object) -> bool:
        return column in self.columns

    def __len__(self) -> int:
        return int(self.data.shape[0])

    def unit(self, column: str) -> str:
        return self.units[self.columns.index(column)]

    def value_columns(self) -> Iterator[str]:
        """Columns that carry values rather than wall-clock timing."""
        return (c for c in self.columns if c not in self.timing)


def record_rows(base: Path) -> int:
    """How many whole rows ``base.f64`` holds (0 if there is no record), without reading it."""
    header, data = base.with_suffix(".json"), base.with_suffix(".f64")
    if not (header.exists() and data.exists()):
        return 0
    return data.stat().st_size // (8 * len(json.loads(header.read_text())["columns"]))


class RecordError(ValueError):
    """A record that cannot be read: ``PATH: expected ...`` (a missing file, a corrupt header)."""


def _strings(header: dict[str, Any], key: str, path: Path) -> tuple[str, ...]:
    value = header.get(key, [])
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise RecordError(f"{path}: {key}: expected a list of strings, got {value!r}"[:200])
    return tuple(value)


def load_record(base: str | Path, mmap: bool = False) -> Record:
    """Load ``base.f64`` with its ``base.json``; a partly written last row is left out.

    ``mmap``: map the file read-only instead of reading it (no copy on the heap; the pages a
    caller touches are the page cache's). RecordError names the file when either cannot be read
    or the header is not a record's."""
    base = Path(base)
    if base.suffix in (".f64", ".json"):
        base = base.with_suffix("")
    path = base.with_suffix(".json")
    try:
        header = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordError(f"{path}: expected a record header (JSON): {exc}") from None
    if not isinstance(header, dict):
        raise RecordError(f"{path}: expected a record header (a JSON object), got {type(header).__name__}")
    columns, units = _strings(header, "columns", path), _strings(header, "units", path)
    if not columns or len(units) != len(columns) or header.get("dtype", "<f8") != "<f8":
        raise RecordError(f"{path}: expected columns, one unit per column and dtype <f8; got "
                          f"{len(columns)} columns, {len(units)} units, dtype {header.get('dtype')!r}")
    data: np.ndarray
    try:
        if mmap and (rows := record_rows(base)):
            data = np.memmap(base.with_suffix(".f64"), dtype="<f8", mode="r", shape=(rows, len(columns)))
        else:
            flat = np.fromfile(base.with_suffix(".f64"), dtype="<f8")
            rows = flat.size // len(columns)
            data = flat[: rows * len(columns)].reshape(rows, len(columns))
    except OSError as exc:
        raise RecordError(f"{base.with_suffix('.f64')}: expected the record's rows: {exc.strerror}") from None
    groups = header.get("groups", {})
    if not isinstance(groups, dict):
        raise RecordError(f"{path}: groups: expected a table of column lists, got {groups!r}"[:200])
    return Record(base.name, columns, units, _strings(header, "timing", path), data,
                  {k: _strings(groups, k, path) for k in groups})


RECORDS = ("plant", "controller")
"""The records a run folder may hold, each as ``NAME.json`` and ``NAME.f64``."""


def records_in(run: Path) -> tuple[str, ...]:
    """The names of the records (of :data:`RECORDS`) that the folder ``run`` holds."""
    return tuple(name for name in RECORDS if (run / f"{name}.json").is_file())


def _base(base: str | Path) -> Path:
    base = Path(base)
    return base.with_suffix("") if base.suffix in (".f64", ".json") else base


def read_blocks(base: str | Path, columns: int, start: int, stop: int,
                block_rows: int = 1 << 13) -> Iterator[np.ndarray]:
    """Rows ``start`` to ``stop`` of ``base.f64`` as arrays of at most ``block_rows`` rows each,
    read one after the other (the heap holds one block at a time: 2 MB for 32 columns)."""
    with open(_base(base).with_suffix(".f64"), "rb") as f:
        for a in range(start, stop, block_rows):
            b = min(a + block_rows, stop)
            skip = a * columns * 8 if a == start else 0  # from where the last block ended
            flat = np.fromfile(f, dtype="<f8", count=(b - a) * columns, offset=skip)
            if flat.size < (b - a) * columns:
                raise ValueError(f"{f.name}: ends at row {a + flat.size // columns}, expected {stop} rows")
            yield flat.reshape(b - a, columns)


class EventLog:
    """``events.jsonl``: one JSON object per line, appended by every process of the run."""

    def __init__(self, path: Path, source: str) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.source = path, source

    def emit(self, event: str, **fields: Any) -> None:
        line = json.dumps({"wall_time": time.time(), "source": self.source, "pid": os.getpid(),
                           "event": event, **fields})
        # One write per line with O_APPEND keeps lines from several processes whole.
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            os.write(fd, (line + "\n").encode())
        finally:
            os.close(fd)


def read_events(run_dir: Path) -> list[dict[str, Any]]:
    path = run_dir / "events.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
