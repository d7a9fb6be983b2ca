"""Tracking, effort and timing metrics computed from records.

Step metrics (rise time, settling time, overshoot) are defined only for an axis whose reference
makes exactly one jump; for a moving reference they are ``None`` rather than a misleading number.
"""

from __future__ import annotations

from typing import Any

import numpy as np

SETTLING_BAND = 0.02
"""2 % settling band, as a fraction of the step size."""


def _step_metrics(t: np.ndarray, ref: np.ndarray, y: np.ndarray) -> dict[str, float | None]:
    none: dict[str, float | None] = {"rise_time_s": None, "settling_time_s": None, "overshoot_pct": None}
    jumps = np.flatnonzero(np.diff(ref) != 0.0)
    if jumps.size != 1:
        return none
    j = int(jumps[0]) + 1
    r0, r1 = float(ref[j - 1]), float(ref[j])
    size = r1 - r0
    if size == 0.0:
        return none
    tt, frac = t[j:] - t[j], (y[j:] - r0) / size  # 0 before, 1 at the target
    out = dict(none)
    i10, i90 = np.flatnonzero(frac >= 0.1), np.flatnonzero(frac >= 0.9)
    if i10.size and i90.size:
        out["rise_time_s"] = float(tt[i90[0]] - tt[i10[0]])
    outside = np.flatnonzero(np.abs(frac - 1.0) > SETTLING_BAND)
    if outside.size == 0:
        out["settling_time_s"] = 0.0
    elif outside[-1] + 1 < tt.size:
        out["settling_time_s"] = float(tt[outside[-1] + 1])
    out["overshoot_pct"] = float(max(0.0, frac.max() - 1.0) * 100.0)
    return out


def tracking(t: np.ndarray, ref: np.ndarray, y: np.ndarray) -> dict[str, float | None]:
    """Metrics of ``e = ref - y`` sampled at ``t`` (uniform spacing)."""
    e = ref - y
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0
    tail = e[int(0.9 * e.size):] if e.size else e
    out: dict[str, float | None] = {
        "max_abs_error": float(np.abs(e).max()) if e.size else 0.0,
        "rms_error": float(np.sqrt(np.mean(e * e))) if e.size else 0.0,
        "steady_state_error": float(np.mean(np.abs(tail))) if tail.size else 0.0,
        "iae": float(np.sum(np.abs(e)) * dt),
        "ise": float(np.sum(e * e) * dt),
        "itae": float(np.sum(t * np.abs(e)) * dt),
    }
    out.update(_step_metrics(t, ref, y))
    return out


def effort(t: np.ndarray, u: np.ndarray) -> dict[str, float]:
    """Control effort (integral of u^2) and chattering index of one command.

    The chattering index is the total variation of the command per second, ``sum |du| / T``: a
    smooth command that tracks a slow reference scores low; a switching one scores high.
    """
    duration = float(t[-1] - t[0]) if t.size > 1 else 0.0
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0
    tv = float(np.sum(np.abs(np.diff(u))))
    return {"effort": float(np.sum(u * u) * dt), "chattering": tv / duration if duration > 0 else 0.0}


def percentiles_us(values_ns: np.ndarray) -> dict[str, float | None]:
    """p50 / p99 / max (in microseconds) of the valid (>= 0) samples."""
    v = values_ns[values_ns >= 0] / 1000.0
    if v.size == 0:
        return {"p50_us": None, "p99_us": None, "max_us": None, "n": 0}
    p50, p99 = np.percentile(v, [50, 99])
    return {"p50_us": float(p50), "p99_us": float(p99), "max_us": float(v.max()), "n": int(v.size)}


def as_jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: as_jsonable(v) for k, v in x.items()}
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x
