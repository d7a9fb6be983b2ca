"""The linear prediction: delay and jitter margins of a loop linearised about an operating point.

Nothing here is a second model. The plant's one-tick map ``x[k+1] = advance(x[k], u[k])`` (all
sub-steps of a tick, the input held), its ``measure`` and the law's ``step`` are differentiated
numerically, by central differences (Richardson-extrapolated, one step per variable scaled to its
size), about an operating point found by a trim search: Newton's method on the fixed point of the
closed loop's one-tick map at the law's constant ``operating_reference``. The loop as the bench runs
it: the measurement of tick k reaches the law at tick k and its command acts over tick k; the link's
constant delays (``link.up.delay_s``, ``link.down.delay_s``) are part of the loop.

- **Delay margin.** The largest extra constant delay on the command path with every smaller one
  stable. With ``L(z) = -K(z) P(z)`` the loop broken at the plant's inputs (one delay acts on the
  whole frame, so on every channel at once), a delay ``tau`` puts a closed-loop pole on the unit
  circle at ``e^(j w T)`` exactly when ``-e^(j w tau)`` is an eigenvalue of ``L(e^(j w T))``: at a
  crossing ``|lambda| = 1`` the delay is (phase margin) / (crossover frequency). For whole ticks
  ``e^(-j w d T) = z^-d`` is exact, and the generalised Nyquist criterion shows that every whole-tick
  delay below the first such crossing is stable as long as no locus has modulus 1 at the Nyquist
  frequency (checked). A delay between sub-steps acts, in the bench, at the next sub-step
  (:mod:`hil_bridge.board.impair`); ``j`` sub-steps into a tick the plant sees the previous command
  for ``j`` sub-steps and the new one after, the modified z-transform, here linearised from
  ``advance`` split at ``j``. Each split gets its own crossing analysis, and the first unstable delay
  (in sub-steps) is confirmed by the closed loop's eigenvalues: :attr:`LinearMargins.delay_margin_s`
  is exact at the bench's resolution.
- **Jitter margin** (Cervin, Lincoln, Eker, Arzen, Buttazzo 2004, after Kao and Lincoln 2004): on
  top of the constant delay, a delay that varies from tick to tick anywhere in ``[0, N]`` further
  ticks keeps the loop stable if ``N |e^(jw) - 1| sigma_max(T(e^(jw))) < 1`` for all w, with
  ``T = L (I + L)^-1`` the complementary sensitivity at the plant's inputs (the discrete-time form of
  the criterion: the variation in whole ticks, as the bench applies it when the plant takes one
  sub-step a tick). It is a sufficient condition: the true tolerated jitter may be larger.

Units: seconds for delays, rad/s for frequencies, radians for phases.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import control as ct
import numpy as np
from scipy.optimize import brentq

from hil_bridge.board.chains import CommandSpec, MeasureSpec
from hil_bridge.config import Config
from hil_bridge.core.protocols import OperatingRef, SmoothPart, hook

EPS = float(np.finfo(float).eps)
GRID = 4000
"""Frequencies (log-spaced, up to the Nyquist frequency) on which crossings are bracketed."""
GRID_DECADES = 7.0
"""The grid's span below the Nyquist frequency, in decades."""
MAX_CHECK_STATES = 400
"""Largest closed loop (states, its delay line included) whose eigenvalues confirm a margin; a
longer delay line is left to the crossing analysis alone (exact by the Nyquist argument above)."""
MAX_SPLITS = 64
"""Sub-steps per tick up to which every split of a tick is analysed (fractional delays exact);
above, delays are resolved to whole ticks only (said in :attr:`LinearMargins.notes`)."""


class NotLinearisable(Exception):
    """The plant or the law cannot be linearised here: ``what`` names what and why, ``source`` the
    config file."""

    def __init__(self, what: str, source: str = "") -> None:
        self.what, self.source = what, source
        super().__init__(f"{source}: {what}" if source else what)


@dataclass(frozen=True)
class OperatingPoint:
    """Where the loop was linearised: a fixed point of the closed loop's one-tick map."""

    state: tuple[float, ...]
    """Plant state, in the order of the plant's ``state`` table (its units)."""
    command: tuple[float, ...]
    """The law's command there, in the order of the plant's ``inputs``."""
    law_state: tuple[float, ...]
    reference: tuple[float, ...]
    """The constant reference, in the order of the law's ``references``."""
    residual: float
    """Largest |x[k+1] - x[k]| of the fixed point, scaled per variable (dimensionless)."""
    iterations: int
    """Newton steps of the trim search."""


@dataclass(frozen=True)
class LinearLoop:
    """The loop linearised about ``point``, per tick ``tick_s``: plant ``x+ = a x + b u``, ``y = c x``;
    law ``s+ = ac s + bc y``, ``u = cc s + dc y``. ``b_early[j]`` is the part of ``b`` due to the
    input held over the first ``j`` of the ``substeps`` sub-steps (``b_early[0] = 0``)."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    ac: np.ndarray
    bc: np.ndarray
    cc: np.ndarray
    dc: np.ndarray
    b_early: np.ndarray
    tick_s: float
    substeps: int
    point: OperatingPoint

    def plant(self, split: int = 0) -> ct.StateSpace:
        """The plant over one tick whose input changes ``split`` sub-steps in: an extra state holds
        the previous tick's command (none for ``split`` 0)."""
        if split == 0:
            return ct.ss(self.a, self.b, self.c, 0, dt=self.tick_s)
        n, m = self.b.shape
        early = self.b_early[split]
        a = np.block([[self.a, early], [np.zeros((m, n)), np.zeros((m, m))]])
        b = np.vstack([self.b - early, np.eye(m)])
        c = np.hstack([self.c, np.zeros((self.c.shape[0], m))])
        return ct.ss(a, b, c, 0, dt=self.tick_s)

    def law(self) -> ct.StateSpace:
        return ct.ss(self.ac, self.bc, self.cc, self.dc, dt=self.tick_s)

    def loop(self, split: int = 0) -> ct.StateSpace:
        """``L(z) = -K(z) P(z)``, broken at the plant's inputs (closed loop: ``det(I + L) = 0``)."""
        return -ct.series(self.plant(split), self.law())

    def stable(self, delay_substeps: int) -> bool:
        """Whether the closed loop with this constant command delay has every pole inside the unit
        circle: the eigenvalues of its state matrix (plant, delay line of whole ticks, law)."""
        ticks, split = divmod(delay_substeps, self.substeps)
        p = self.plant(split)
        ap, bp, cp = np.asarray(p.A), np.asarray(p.B), np.asarray(p.C)
        n, q, m = ap.shape[0], self.ac.shape[0], bp.shape[1]
        size = n + m * ticks + q
        a = np.zeros((size, size))
        law = slice(n + m * ticks, size)
        a[:n, :n] = ap
        a[law, :n] = self.bc @ cp
        a[law, law] = self.ac
        if ticks == 0:
            a[:n, :n] += bp @ self.dc @ cp
            a[:n, law] = bp @ self.cc
        else:
            a[:n, n + m * (ticks - 1):n + m * ticks] = bp  # the plant takes the oldest command
            a[n:n + m, :n] = self.dc @ cp  # the newest enters the line
            a[n:n + m, law] = self.cc
            for i in range(1, ticks):
                a[n + m * i:n + m * (i + 1), n + m * (i - 1):n + m * i] = np.eye(m)
        return bool(size == 0 or np.max(np.abs(np.linalg.eigvals(a))) < 1.0)


@dataclass(frozen=True)
class Crossing:
    """Where a characteristic locus of the loop crosses the unit circle."""

    crossover_rad_s: float
    phase_margin_rad: float
    """In [0, 2 pi): the extra phase lag that puts the locus on -1."""

    @property
    def delay_s(self) -> float:
        return self.phase_margin_rad / self.crossover_rad_s


@dataclass(frozen=True)
class LinearMargins:
    """The linear prediction for one config (:func:`linear_margins`)."""

    delay_margin_s: float
    """Largest extra constant delay on the command path (``link.down.delay_s``) with every
    smaller one stable, at the bench's resolution (a sub-step); ``inf`` if every delay is."""
    delay_margin_pm_s: float
    """Phase margin / crossover frequency of the limiting locus (with the config's own delays):
    the classical value, exact at whole ticks (a whole-tick delay is stable below it)."""
    phase_margin_rad: float
    crossover_rad_s: float
    jitter_margin_s: float
    """Cervin et al.'s J_m: a delay varying anywhere in [base, base + J_m] keeps the loop stable,
    in whole ticks (``link.down.jitter_s`` uniform spreads over twice its value)."""
    jitter_bound_s: float
    """The criterion's bound before rounding down to whole ticks."""
    base_delay_s: float
    """The config's own constant delay in the loop (both links), as the bench applies it."""
    tick_s: float
    substep_s: float
    point: OperatingPoint
    notes: tuple[str, ...]
    """What the linear model leaves out (a switching term, the board's chains, ...)."""


def _flat(state: Any, where: str) -> tuple[np.ndarray, Callable[[np.ndarray], Any]]:
    """A law state as floats, and the way back to the law's own type."""
    if isinstance(state, np.ndarray):
        return state.astype(float).ravel(), lambda v: v.reshape(state.shape).copy()
    if isinstance(state, (tuple, list)) and all(isinstance(v, (int, float)) for v in state):
        kind = type(state)
        return np.asarray(state, float), lambda v: kind(float(e) for e in v)
    raise NotLinearisable(f"{where}: the law's state is {type(state).__name__}; linearising needs a flat "
                          "sequence of floats (a tuple, list or array)")


def jacobian(f: Callable[[np.ndarray], np.ndarray], v: np.ndarray, what: Sequence[str],
             scale: np.ndarray | None = None) -> np.ndarray:
    """∂f/∂v by central differences, Richardson-extrapolated from steps h and h/2, with
    ``h_i = eps^(1/3) max(|v_i|, scale_i)`` (``scale`` 1 by default: one unit of the variable).

    Raises :class:`NotLinearisable` naming the variable (``what[i]``) if the two estimates disagree
    (a jump or a kink at ``v``: a switching term, a clip, a saturation at its limit)."""
    base = np.asarray(f(v), float)
    s = np.ones_like(v) if scale is None else scale
    out = np.empty((base.size, v.size))
    for i in range(v.size):
        h = EPS ** (1.0 / 3.0) * max(abs(v[i]), s[i])

        def diff(step: float, i: int = i) -> np.ndarray:
            up, down = v.copy(), v.copy()
            up[i] += step
            down[i] -= step
            slope: np.ndarray = (np.asarray(f(up), float) - np.asarray(f(down), float)) / (2.0 * step)
            return slope

        coarse, fine = diff(h), diff(h / 2.0)
        noise = 1e4 * EPS * max(float(np.max(np.abs(base), initial=0.0)), 1.0) / h
        size = float(np.max(np.abs(fine), initial=0.0))
        gap = float(np.max(np.abs(fine - coarse), initial=0.0))
        if gap > 1e-3 * size + noise:
            row = int(np.argmax(np.abs(fine - coarse)))
            raise NotLinearisable(f"output {row} is not differentiable in {what[i]} at the operating "
                                  f"point (the slope is {coarse[row]:.6g} over a step of {h:.3g}, "
                                  f"{fine[row]:.6g} over half of it)")
        out[:, i] = (4.0 * fine - coarse) / 3.0
    return out


def _rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """The plant's and the law's generators as the run layer derives them (seed -> spawn(4))."""
    seqs = np.random.SeedSequence(seed).spawn(4)
    return np.random.default_rng(seqs[0]), np.random.default_rng(seqs[1])


def _delay_substeps(delay_s: float, rate_hz: int) -> int:
    """Sub-steps a constant delay takes in the bench (:meth:`hil_bridge.board.impair.Impairment._due`)."""
    return math.ceil(delay_s * rate_hz - 1e-9) if delay_s > 0.0 else 0


def observable(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The part of ``x+ = a x + b y, u = c x + ...`` that reaches ``u``: the unobservable subspace
    (the null space of the observability matrix) is ``a``-invariant, so in an orthonormal basis of
    its complement the same transfer function has no hidden states."""
    q = a.shape[0]
    if q == 0:
        return a, b, c
    obs = np.vstack([c @ np.linalg.matrix_power(a, i) for i in range(q)])
    _, sv, vt = np.linalg.svd(obs)
    rank = int(np.sum(sv > max(obs.shape) * EPS * (sv[0] if sv.size else 0.0)))
    basis = vt[:rank].T
    return basis.T @ a @ basis, basis.T @ b, c @ basis


def linearise(cfg: Config) -> tuple[LinearLoop, list[str]]:
    """The config's plant and law built as the bench builds them, the operating point trimmed, and
    both linearised there; with notes on what the linear loop leaves out.

    Raises :class:`NotLinearisable` naming the config."""
    try:
        return _linearise(cfg)
    except NotLinearisable as exc:
        raise NotLinearisable(exc.what, cfg.source) from None


def _linearise(cfg: Config) -> tuple[LinearLoop, list[str]]:
    notes: list[str] = []
    prng, lrng = _rngs(cfg.run.seed)
    plant: Any = cfg.plant.cls(cfg.plant.parts, cfg.dt_s, cfg.substeps, prng)
    law: Any = cfg.controller.cls(cfg.controller.parts, cfg.dt_s, lrng)
    smooth = hook(law, SmoothPart)
    replaced = smooth.smooth_equivalent() if smooth is not None else None
    if replaced is not None:
        law, what = replaced
        notes.append(what)
    named = hook(law, OperatingRef)
    ref = list(named.operating_reference()) if named is not None else list(law.reference(0.0))
    if named is None:
        notes.append("the law names no operating_reference: its reference at t = 0 is held")
    if not (cfg.link.up.jitter_s == cfg.link.down.jitter_s == 0.0
            and cfg.link.up.loss == cfg.link.down.loss == "none"):
        notes.append("the config's jitter and loss are not in the linear loop (only its constant delays)")
    if any(s != MeasureSpec() for s in cfg.measure.values()) or any(
            s != CommandSpec() for s in cfg.command.values()):
        notes.append("the board's chains (sensors, converters, PWM) are taken as the identity")

    x0 = np.asarray(plant.initial_state(), float)
    s0, unflat = _flat(law.initial_state(), "controller.law")
    n, q = x0.size, s0.size
    m = len(plant.inputs)
    names = [*plant.state.names, *(f"law state {i}" for i in range(q))]

    def command(x: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y = plant.measure(x.tolist(), 0)
        s_next, u = law.step(unflat(s), y, ref, 0.0)
        return np.asarray(u, float), _flat(s_next, "law.step")[0]

    def closed(xi: np.ndarray) -> np.ndarray:
        u, s_next = command(xi[:n], xi[n:])
        return np.concatenate([plant.advance(xi[:n].tolist(), u.tolist(), 0), s_next])

    xi = np.concatenate([x0, s0])
    scale = np.maximum(np.abs(xi), 1.0)
    residual, steps = math.inf, 0
    while True:  # Newton on closed(xi) = xi, halving a step that does not help
        r = closed(xi) - xi
        residual = float(np.max(np.abs(r) / scale))
        if residual < 1e-13:
            break
        if steps == 50:
            raise NotLinearisable("no operating point: the trim search left a residual of "
                                  f"{residual:.3g} after 50 Newton steps from the plant's initial state "
                                  "(a law that switches has no fixed point to find: see SmoothPart in "
                                  "hil_bridge.core.protocols)")
        steps += 1
        jac = jacobian(closed, xi, names) - np.eye(xi.size)
        step = np.linalg.lstsq(jac, -r, rcond=None)[0]
        for _ in range(30):
            trial = xi + step
            if np.all(np.isfinite(trial)) and np.max(np.abs(closed(trial) - trial) / scale) < residual:
                break
            step = step / 2.0
        xi = trial
    xs, ss = xi[:n], xi[n:]
    us, _ = command(xs, ss)
    point = OperatingPoint(tuple(xs.tolist()), tuple(us.tolist()), tuple(ss.tolist()), tuple(ref),
                           residual, steps)

    def tick(v: np.ndarray) -> np.ndarray:
        return np.asarray(plant.advance(v[:n].tolist(), v[n:].tolist(), 0), float)

    ab = jacobian(tick, np.concatenate([xs, us]), [*plant.state.names, *plant.inputs.names])
    c = jacobian(lambda v: np.asarray(plant.measure(v.tolist(), 0), float), xs, plant.state.names)

    def law_map(v: np.ndarray) -> np.ndarray:
        s_next, u = law.step(unflat(v[:q]), v[q:].tolist(), ref, 0.0)
        return np.concatenate([_flat(s_next, "law.step")[0], np.asarray(u, float)])

    y_names = [f"measured {name}" for name in plant.outputs.names]
    kl = jacobian(law_map, np.concatenate([ss, np.asarray(plant.measure(xs.tolist(), 0), float)]),
                  [*names[n:], *y_names])
    a, b = ab[:, :n], ab[:, n:]
    ac, bc, cc = observable(kl[:q, :q], kl[:q, q:], kl[q:, :q])
    if ac.shape[0] < q:
        notes.append(f"{q - ac.shape[0]} of the law's {q} states never reach its command (e.g. the "
                     "integral of a loop with ki = 0): left out of the loop")
    splits = cfg.substeps if cfg.substeps <= MAX_SPLITS else 1
    if splits < cfg.substeps:
        notes.append(f"{cfg.substeps} sub-steps a tick: delays resolved to whole ticks only")
    b_early = np.zeros((splits, n, m))
    for j in range(1, splits):
        def early(v: np.ndarray, j: int = j) -> np.ndarray:
            mid = plant.advance(xs.tolist(), v.tolist(), 0, 0, j)
            return np.asarray(plant.advance(mid, us.tolist(), 0, j, cfg.substeps - j), float)
        b_early[j] = jacobian(early, us, plant.inputs.names)
    loop = LinearLoop(a, b, c, ac, bc, cc, kl[q:, q:], b_early, cfg.dt_s,
                      splits, point)
    return loop, notes


def crossings(loop: ct.StateSpace, tick_s: float, delay_ticks: int = 0) -> list[Crossing]:
    """Every frequency in (0, pi/T] where an eigenvalue of ``z^-d L(z)`` has modulus 1, with the
    extra phase lag that would put it on -1 there. The sorted moduli of the eigenvalues are
    continuous in w, so each of their crossings of 1 is bracketed on a grid and found by bisection."""
    nyquist = math.pi / tick_s
    grid = nyquist * np.logspace(-GRID_DECADES, 0.0, GRID)

    def eig(w: float | np.ndarray) -> np.ndarray:
        ws = np.atleast_1d(np.asarray(w, float))
        resp = np.asarray(loop(np.exp(1j * ws * tick_s), squeeze=False))
        resp = resp.reshape(loop.noutputs, loop.ninputs, ws.size)
        lam = np.linalg.eigvals(np.moveaxis(resp, -1, 0)) * np.exp(-1j * ws * tick_s * delay_ticks)[:, None]
        order = np.argsort(-np.abs(lam), axis=1)
        return np.asarray(np.take_along_axis(lam, order, axis=1))

    moduli = np.abs(eig(grid)) - 1.0
    found: list[Crossing] = []
    for k in range(moduli.shape[1]):
        for i in np.nonzero(np.sign(moduli[:-1, k]) != np.sign(moduli[1:, k]))[0]:
            w = float(brentq(lambda w, k=k: float(np.abs(eig(w)[0, k]) - 1.0), grid[i], grid[i + 1],
                             xtol=1e-14 * grid[i + 1], rtol=1e-14))
            lam = eig(w)[0, k]
            found.append(Crossing(w, float((np.angle(lam) - math.pi) % (2.0 * math.pi))))
    return found


def _first_unstable_ticks(lin: LinearLoop, split: int, base_ticks: int) -> tuple[int, float, Crossing | None]:
    """(first whole-tick count d >= ``base_ticks`` at which the loop delayed by d ticks and ``split``
    sub-steps is unstable, its crossing-based limit in seconds of extra delay, and the limiting
    crossing). The count follows from the crossings and is confirmed by eigenvalues."""
    loop = lin.loop(split)
    found = crossings(loop, lin.tick_s, base_ticks)
    limit = min(found, key=lambda c: c.delay_s) if found else None
    tau = limit.delay_s if limit is not None else math.inf
    nyq = np.asarray(loop(np.array([-1.0 + 0j]), squeeze=False)).reshape(loop.noutputs, loop.ninputs)
    if np.any(np.abs(np.abs(np.linalg.eigvals(nyq) * (-1.0) ** base_ticks) - 1.0) < 1e-9):
        d = base_ticks  # a locus on the unit circle at Nyquist: the argument fails, scan instead
    elif limit is None:
        return -1, tau, None  # no locus reaches the unit circle: every whole-tick delay is stable
    else:
        d = base_ticks + math.ceil(tau / lin.tick_s - 1e-9)  # the first whole tick at or past tau
        states = lin.a.shape[0] + lin.ac.shape[0] + lin.b.shape[1] * (d + 1)
        if states > MAX_CHECK_STATES:
            return d, tau, limit  # too long a delay line to confirm: the crossings alone
        if d > base_ticks and not lin.stable((d - 1) * lin.substeps + split):
            d = base_ticks  # the shortcut's assumption failed: scan from the base
    cap = d + 256
    while d <= cap and lin.stable(d * lin.substeps + split):
        d += 1
    return (d if d <= cap else -1), tau, limit


def jitter_bound(lin: LinearLoop, delay_ticks: int) -> float:
    """Cervin et al.'s criterion: the largest N (real) with ``N |e^(jw) - 1| sigma_max(T(e^(jw))) < 1``
    for the loop delayed by ``delay_ticks``, in ticks (0 if the loop is unstable there)."""
    if not lin.stable(delay_ticks * lin.substeps):
        return 0.0
    loop = lin.loop()
    w = math.pi * np.logspace(-GRID_DECADES, 0.0, GRID)
    z = np.exp(1j * w)
    resp = np.asarray(loop(z, squeeze=False)).reshape(loop.noutputs, loop.ninputs, w.size)
    lz = np.moveaxis(resp, -1, 0) * (z ** -delay_ticks)[:, None, None]
    eye = np.eye(lz.shape[1])
    comp = np.linalg.solve(eye + lz, lz)  # (I + L)^-1 L = L (I + L)^-1
    peak = float(np.max(np.abs(z - 1.0) * np.linalg.norm(comp, ord=2, axis=(1, 2))))
    return 1.0 / peak if peak > 0.0 else math.inf


def linear_margins(cfg: Config) -> LinearMargins:
    """The delay and jitter margins of the config's loop, linearised about its operating point.

    Raises :class:`NotLinearisable` (a sentence naming the config and the cause)."""
    lin, notes = linearise(cfg)
    rate, res = cfg.plant.rate_hz, lin.substeps  # res: the loop's steps a tick (sub-steps, or 1)
    up_ticks = math.ceil(_delay_substeps(cfg.link.up.delay_s, rate) / cfg.substeps)  # sampled at ticks
    down = math.ceil(_delay_substeps(cfg.link.down.delay_s, rate) / (cfg.substeps // res))
    base = up_ticks * res + down  # in steps of h, all on the command path
    h = cfg.dt_s / res
    base_s = up_ticks * cfg.dt_s + cfg.link.down.delay_s
    base_ticks, base_split = divmod(base, res)
    if not lin.stable(base):
        notes.append("the linearised loop is unstable at the operating point with the config's delays")
        return LinearMargins(0.0, 0.0, 0.0, math.nan, 0.0, 0.0, base_s, cfg.dt_s, h, lin.point, tuple(notes))
    first = math.inf
    pm = None
    tau_pm = math.inf
    for split in range(lin.substeps):
        lowest = base_ticks if split >= base_split else base_ticks + 1
        d, tau, crossing = _first_unstable_ticks(lin, split, lowest)
        if split == base_split:
            pm, tau_pm = crossing, tau
        if d >= 0:
            first = min(first, d * res + split)
    margin = (first - 1) * h - base_s if math.isfinite(first) else math.inf
    bound = jitter_bound(lin, math.ceil(base / res))
    if cfg.substeps > 1:
        notes.append("the jitter margin is for a delay varying in whole ticks")
    return LinearMargins(
        delay_margin_s=max(margin, 0.0),
        delay_margin_pm_s=tau_pm,
        phase_margin_rad=pm.phase_margin_rad if pm is not None else math.inf,
        crossover_rad_s=pm.crossover_rad_s if pm is not None else math.nan,
        jitter_margin_s=(math.ceil(bound - 1e-12) - 1) * cfg.dt_s if math.isfinite(bound) else math.inf,
        jitter_bound_s=bound * cfg.dt_s,
        base_delay_s=base_s, tick_s=cfg.dt_s, substep_s=h, point=lin.point, notes=tuple(notes))


def format_margins(cfg: Config, lm: LinearMargins) -> list[str]:
    """The lines ``hil linear`` prints."""
    def ms(v: float) -> str:
        return "unbounded" if math.isinf(v) else f"{v * 1e3:.6g} ms"

    p = lm.point
    lines = [
        f"{cfg.source}: linearised about the operating point ({p.iterations} trim steps, "
        f"residual {p.residual:.1e})",
        f"  reference   {', '.join(f'{v:.6g}' for v in p.reference)}",
        f"  command     {', '.join(f'{v:.6g}' for v in p.command)}",
        f"  tick {ms(lm.tick_s)}, sub-step {ms(lm.substep_s)}, the config's own delay {ms(lm.base_delay_s)}",
        f"delay margin   {ms(lm.delay_margin_s)} (largest extra constant delay, at the bench's resolution)",
        f"  phase margin {math.degrees(lm.phase_margin_rad):.4g} deg at {lm.crossover_rad_s:.6g} rad/s: "
        f"{ms(lm.delay_margin_pm_s)}",
        f"jitter margin  {ms(lm.jitter_margin_s)} (Cervin et al. 2004, whole ticks; bound "
        f"{ms(lm.jitter_bound_s)})",
    ]
    return lines + [f"note: {n}" for n in lm.notes]


PREDICTED_KEYS = ("link.up.delay_s", "link.down.delay_s", "link.up.jitter_s", "link.down.jitter_s")
"""The config keys with a linear counterpart: a link's constant delay (the delay margin) and its
uniform jitter (the jitter margin)."""


@dataclass(frozen=True)
class Prediction:
    """The linear loop's tolerated value of one config key (:func:`predict`)."""

    key: str
    value_s: float
    """The largest value of ``key`` at which the linearised loop is stable by the margin's
    criterion (``inf``: every value is); for a jitter, a sufficient bound."""
    margins: LinearMargins
    how: str
    """One sentence: which margin, how it maps onto the key."""


def _link_ticks(cfg: Config, delay_s: float) -> int:
    """Whole ticks a constant link delay takes in the bench, rounded up (a measurement is sampled
    at the tick; a command delay between ticks is counted as the next whole tick)."""
    return math.ceil(_delay_substeps(delay_s, cfg.plant.rate_hz) / cfg.substeps)


def predict(cfg: Config, key: str) -> Prediction:
    """The linear prediction of the tolerated value of ``key`` (one of :data:`PREDICTED_KEYS`).

    - ``link.down.delay_s``: the config's value plus the delay margin (exact at the bench's
      resolution, a sub-step). ``link.up.delay_s``: the same total delay, the measurement's part
      in whole ticks (the controller samples it at the tick).
    - ``link.X.jitter_s`` (``uniform``: the delay spreads over [delay - J, delay + J], clipped at
      0): the largest J for which the spread, in whole ticks, is below Cervin et al.'s bound at
      the spread's lower end (both links' constant delays in the base). A sufficient condition.

    Raises :class:`NotLinearisable` for a loop that cannot be linearised, ValueError naming what
    for a key or jitter distribution without a linear counterpart."""
    if key not in PREDICTED_KEYS:
        raise ValueError(f"one of {', '.join(PREDICTED_KEYS)} (the keys with a linear margin); "
                         f"{key} has none")
    _, direction, name = key.split(".")
    link = getattr(cfg.link, direction)
    other = cfg.link.down if direction == "up" else cfg.link.up
    if name == "jitter_s" and link.jitter_dist != "uniform":
        raise ValueError(f"link.{direction}.jitter_dist = \"uniform\" for a linear jitter margin (a delay "
                         f"bounded in an interval); {link.jitter_dist} is unbounded")
    lm = linear_margins(cfg)
    if any(n.startswith("the linearised loop is unstable") for n in lm.notes):
        return Prediction(key, 0.0, lm, "the linearised loop is unstable with the config's own delays")
    if name == "delay_s":
        if math.isinf(lm.delay_margin_s):
            return Prediction(key, math.inf, lm, "every constant delay keeps the linear loop stable")
        if direction == "down":
            return Prediction(key, link.delay_s + lm.delay_margin_s, lm,
                              "the config's delay plus the delay margin (exact to a sub-step)")
        total = lm.delay_margin_s + lm.base_delay_s  # the largest total delay on the command path
        down_s = lm.base_delay_s - _link_ticks(cfg, link.delay_s) * cfg.dt_s
        ticks = math.floor((total - down_s) / cfg.dt_s + 1e-9)
        return Prediction(key, max(ticks, 0) * cfg.dt_s, lm,
                          "the delay margin's total delay, less the command's, in whole ticks")
    lin, _ = linearise(cfg)
    base = _link_ticks(cfg, other.delay_s)
    d, dt = link.delay_s, cfg.dt_s
    # the spread in ticks changes only where delay +- J crosses a whole tick: test each interval
    edges = sorted({abs(k * dt - d) for k in range(0, 2 * _link_ticks(cfg, d) + 1024)} - {0.0})
    bounds: dict[int, float] = {}
    passed = 0.0
    for i, edge in enumerate(edges):
        for j in ((edges[i - 1] + edge) / 2.0 if i else edge / 2.0, edge):
            lo, hi = base + _link_ticks(cfg, max(d - j, 0.0)), base + _link_ticks(cfg, d + j)
            if lo not in bounds:
                bounds[lo] = jitter_bound(lin, lo)
            if not hi - lo < bounds[lo]:
                return Prediction(key, passed, lm, "the largest uniform jitter whose spread, in whole "
                                  "ticks, meets Cervin et al.'s bound (a sufficient condition)")
            passed = j
    return Prediction(key, math.inf, lm, "every spread tried meets Cervin et al.'s bound")
