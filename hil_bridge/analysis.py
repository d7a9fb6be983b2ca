"""Comparing and exporting run records."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil_bridge.records import load_record

RECORDS = ("plant", "controller")


def compare_runs(run_a: Path, run_b: Path) -> tuple[str, bool]:
    """A table of largest and RMS differences per value column, and whether all are identical.

    Timing columns (wall clock) are left out: they differ between any two runs. Records of
    different lengths are compared over their common ticks, and the difference is reported.
    """
    lines = [f"{'signal':<28}{'max |a-b|':>12}{'rms':>12}"]
    identical = True
    for name in RECORDS:
        paths = [run / f"{name}.json" for run in (run_a, run_b)]
        if not all(p.exists() for p in paths):
            if any(p.exists() for p in paths):
                lines.append(f"{name}: only in one of the two runs")
                identical = False
            continue
        a, b = load_record(run_a / name), load_record(run_b / name)
        if len(a) != len(b):
            lines.append(f"{name}: {len(a)} rows against {len(b)}; comparing the first {min(len(a), len(b))}")
            identical = False
        n = min(len(a), len(b))
        for col in a.value_columns():
            if col not in b.columns:
                lines.append(f"{name}.{col}: missing in {run_b}")
                identical = False
                continue
            d = a[col][:n] - b[col][:n]
            same = bool(np.array_equal(a[col][:n], b[col][:n]))
            identical &= same
            rms = float(np.sqrt(np.mean(d * d))) if n else 0.0
            flag = "" if same else "  differs"
            lines.append(f"{name + '.' + col:<28}{np.abs(d).max() if n else 0.0:>12.4g}{rms:>12.4g}{flag}")
    lines.append("identical" if identical else "not identical")
    return "\n".join(lines), identical


def export_run(run: Path, fmt: str) -> list[Path]:
    """Write each record of ``run`` as CSV (with a header row) or as one MATLAB .mat per record."""
    written: list[Path] = []
    for name in RECORDS:
        if not (run / f"{name}.json").exists():
            continue
        rec = load_record(run / name)
        if fmt == "csv":
            path = run / f"{name}.csv"
            header = ",".join(f"{c} [{u}]" for c, u in zip(rec.columns, rec.units))
            np.savetxt(path, rec.data, delimiter=",", header=header, comments="", fmt="%.17g")
        else:
            from scipy.io import savemat
            path = run / f"{name}.mat"
            variables = {_matlab_name(c): rec[c].reshape(-1, 1) for c in rec.columns}
            variables["columns"] = np.array(rec.columns, dtype=object)
            variables["units"] = np.array(rec.units, dtype=object)
            savemat(path, variables, do_compression=True)
        written.append(path)
    return written


def _matlab_name(column: str) -> str:
    """A valid MATLAB variable name for a column (letters, digits, underscores; a letter first)."""
    name = "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in column)
    return name if name[:1].isalpha() else f"v_{name}"
