"""``simulate``: the functional entry point (one scenario; constant, scheduled or batched gains).

``simulate_overview``: one run's 1e-4 s trace for a figure, with bounded memory: the whole trace of a short
run, else only what a figure draws of it (the extremes of every stretch, and chosen windows in full).
"""

from __future__ import annotations

import itertools
import mmap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal

import numpy as np

from dcmotor_env import metrics as mt
from dcmotor_env.batch import STATS_LEVELS, MotorBatch
from dcmotor_env.params import MotorParams, PlantConfig, get_preset
from dcmotor_env.scenario import Scenario, as_scenario

Record = Literal["substep", "control", "none"]


@dataclass(eq=False)
class SimResult:
    """Traces and summary of a simulation. Trace arrays are (n,) or, batched, (B, n).

    ``t_s[0]`` is the time of the state after the first recorded interval (1e-4 s for ``record="substep"``,
    0.01 s for ``"control"``); the initial state (steady state at omega0) is not in the traces.
    ``features`` (..., n_steps, 3) are the paper's PID features (e [rad/s], integral of e [rad],
    de/dt [rad/s^2]) seen at each 0.01 s decision; ``gains`` (..., n_steps, 3) are the gains applied (a
    read-only broadcast view when they were constant).
    """

    scenario: Scenario | list[Scenario]
    plant: PlantConfig
    t_s: np.ndarray
    omega_rpm: np.ndarray
    current_a: np.ndarray
    voltage_v: np.ndarray
    setpoint_rpm: np.ndarray
    load_torque_nm: np.ndarray
    gains: np.ndarray
    features: np.ndarray | None
    objective: float | np.ndarray
    diverged: bool | np.ndarray
    weights: tuple[float, float, float, float] = field(default=(1.0, 1.0, 1.0, 1.0))
    batch: bool = False
    _batch: MotorBatch | None = field(default=None, repr=False)

    @cached_property
    def segments(self) -> list[dict[str, Any]] | list[list[dict[str, Any]]]:
        """Per set-point segment metrics (a list per motor when batched); built on first access."""
        mb = self._batch
        if mb is None or mb.level != STATS_LEVELS["full"]:
            raise RuntimeError('metrics need simulate(..., stats="full")')
        segs = [mb.segment_metrics(b) for b in range(mb.n)]
        return segs if self.batch else segs[0]

    @cached_property
    def metrics(self) -> dict[str, Any] | list[dict[str, Any]]:
        """``metrics.aggregate`` of the segments (one dict, or a list when batched)."""
        segs = self.segments if self.batch else [self.segments]
        mets = [mt.aggregate(s) for s in segs]  # type: ignore[arg-type]
        return mets if self.batch else mets[0]


def _gain_schedule(gains: Any, n_b: int, n_steps: int, batch: bool) -> tuple[np.ndarray, bool]:
    """(B, n_steps, 3) schedule (a broadcast view for constant gains) and whether it is constant."""
    try:
        g = np.asarray(gains, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"gains = {gains!r}: must be numbers (Kp, Ki, Kd), as an array") from None
    constant = g.shape in ((3,),) or (batch and g.ndim == 2)
    ok_shapes = "(B, 3) or (B, n_steps, 3)" if batch else f"(3,) or (n_steps={n_steps}, 3)"
    if batch:
        if g.ndim == 2 and g.shape[1] == 3:
            g = np.broadcast_to(g[:, None, :], (g.shape[0], n_steps, 3))
        elif not (g.ndim == 3 and g.shape[1:] == (n_steps, 3)):
            raise ValueError(f"gains of shape {g.shape}: with batch=True must be {ok_shapes}")
        if n_b not in (1, g.shape[0]):
            raise ValueError(f"gains has {g.shape[0]} rows but {n_b} scenarios were given")
    else:
        if g.shape == (3,):
            g = np.broadcast_to(g, (n_steps, 3))
        elif g.shape != (n_steps, 3):
            raise ValueError(f"gains of shape {g.shape}: must be {ok_shapes}")
        g = g[None]
    if not np.all(np.isfinite(g)):
        raise ValueError("gains must be finite (no NaN or inf)")
    return g, constant


def _profile_trace(p: Sequence[tuple[float, float]], substeps: np.ndarray, dt: float) -> np.ndarray:
    """The profile's value in force at each of ``substeps`` (0-based substep indices)."""
    starts = np.array([round(t / dt) for t, _ in p])
    vals = np.array([x for _, x in p])
    return vals[np.searchsorted(starts, substeps, side="right") - 1]


def _profile_fill(out: np.ndarray, p: Sequence[tuple[float, float]], rec_every: int, dt: float) -> None:
    """``out[j]`` = the value in force at substep ``(j + 1) * rec_every - 1`` (``_profile_trace`` of those
    substeps), written segment by segment: no index arrays as long as the trace (4 of them, 1.2 GB for a
    3,600 s trace of every substep)."""
    # first sample whose substep is at or after each change (profiles start at t = 0)
    first = [0] + [-(-(round(t / dt) + 1) // rec_every) - 1 for t, _ in p[1:]]
    for (_, x), j0, j1 in zip(p, first, [*first[1:], out.shape[0]], strict=True):
        out[j0:j1] = x


def _noise_keys(mb: MotorBatch, noise_seed: int) -> np.ndarray | None:
    """Motor b's sensor-noise key: from (noise_seed, b) only; None for a noise-free plant."""
    if not mb.noisy:
        return None
    return np.array(
        [
            np.random.SeedSequence(noise_seed, spawn_key=(b,)).generate_state(1, np.uint64)[0]
            for b in range(mb.n)
        ]
    )


def simulate(
    scenario: Scenario | Mapping[str, Any] | str | Sequence[Scenario | Mapping[str, Any]],
    gains: Any,
    preset: str | PlantConfig = "paper",
    batch: bool = False,
    record: Record = "substep",
    *,
    weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
    motor_params: Sequence[MotorParams] | None = None,
    features: bool = True,
    stats: str = "full",
    noise_seed: int = 0,
) -> SimResult:
    """Simulate the PID-controlled motor on ``scenario`` with ``gains`` (Kp, Ki, Kd).

    ``gains``: (3,) constant, (n_steps, 3) one row per 0.01 s, or with ``batch=True`` (B, 3) or
    (B, n_steps, 3), for one scenario or a list of B scenarios of equal duration. ``record``:
    ``"substep"`` samples every 1e-4 s, ``"control"`` only at the 0.01 s boundaries, ``"none"`` keeps no
    trace (metrics are streamed in the kernel either way). ``features=False`` with constant gains runs the
    whole horizon in one kernel call. ``motor_params``: per-motor constants (batch only).
    ``stats="objective"`` streams only the eq.-21 terms (faster; ``metrics`` is then unavailable).
    ``noise_seed`` seeds the speed-sensor noise of a plant that has some (motor b's stream depends only
    on (noise_seed, b)).

    Memory: ``record="substep"`` keeps speed, current, voltage, set-point and load per motor and the time,
    in float64: 48 bytes a sample for one motor, 1.7 GB for a 3,600 s run; ``"control"`` a hundredth of
    that. ``simulate_overview`` draws a long run in a few MB.
    """
    plant = get_preset(preset)
    w = mt.check_weights(weights)
    if batch and not isinstance(scenario, (Scenario, Mapping, str)):
        scens = [as_scenario(s) for s in scenario]
        if not scens:
            raise ValueError("scenario list is empty")
    else:
        scens = [as_scenario(scenario)]  # type: ignore[arg-type]
    grids = {s.grid(plant) for s in scens}
    if len(grids) != 1:
        raise ValueError("batched scenarios must share one duration_s")
    sc0 = scens[0]
    (n_steps, n_sub), per = grids.pop(), plant.substeps_per_control
    sched, constant = _gain_schedule(gains, len(scens), n_steps, batch)
    n_b = sched.shape[0] if batch else 1
    if len(scens) == 1 and n_b > 1:
        scens = scens * n_b
    if motor_params is not None and len(motor_params) != n_b:
        raise ValueError(f"motor_params has {len(motor_params)} entries for {n_b} motors")
    if motor_params is not None:
        bad = [i for i, m in enumerate(motor_params) if not isinstance(m, MotorParams)]
        if bad:
            raise ValueError(
                f"motor_params[{bad[0]}] = {motor_params[bad[0]]!r}: must be a dcmotor_env.MotorParams"
            )
    if record not in ("substep", "control", "none"):
        raise ValueError(f"record = {record!r}: must be 'substep', 'control' or 'none'")

    if stats not in ("full", "objective"):
        raise ValueError(f"stats = {stats!r}: must be 'full' or 'objective'")
    mb = MotorBatch(plant, n_b, stats=stats)
    mb.reset(scens, motor_params=motor_params, noise_keys=_noise_keys(mb, noise_seed))
    rec_every = 1 if record == "substep" else per
    n_rec = 0 if record == "none" else n_sub // rec_every
    rec = np.zeros((3, n_b, n_rec)) if n_rec else None
    feats = np.empty((n_b, n_steps, 3)) if features else None
    if constant and not features:
        mb.advance(np.ascontiguousarray(sched[:, 0, :]), n_sub, rec, rec_every)
    else:
        for c in range(n_steps):
            if feats is not None:
                feats[:, c] = mb.features()
            mb.advance(np.ascontiguousarray(sched[:, c, :]), per, rec, rec_every)

    dt = plant.dt_s
    steps = np.arange(1, n_rec + 1)
    steps *= rec_every
    t = steps * dt
    del steps
    # the set-point and load in force while each recorded sample's last substep ran
    sp = np.empty((n_b, n_rec))
    tl = np.empty((n_b, n_rec))
    for b, s in enumerate(scens):
        _profile_fill(sp[b], s.setpoint_profile, rec_every, dt)
        _profile_fill(tl[b], s.load_profile, rec_every, dt)
    obj = mb.objective(w)
    div = mb.diverged.copy()
    rec_arr = rec if rec is not None else np.zeros((3, n_b, 0))

    def pick(a: np.ndarray) -> np.ndarray:
        return a if batch else a[0]

    return SimResult(
        scenario=scens if batch else sc0,
        plant=plant,
        t_s=t,
        omega_rpm=pick(rec_arr[0]),
        current_a=pick(rec_arr[1]),
        voltage_v=pick(rec_arr[2]),
        setpoint_rpm=pick(sp),
        load_torque_nm=pick(tl),
        gains=pick(sched),
        features=None if feats is None else pick(feats),
        objective=obj if batch else float(obj[0]),
        diverged=div if batch else bool(div[0]),
        weights=w,
        batch=batch,
        _batch=mb,
    )


#: a run of more samples than this gets an overview from ``simulate_overview`` (20 s at 1e-4 s)
OVERVIEW_MAX_SAMPLES = 200_000
#: stretches of an overview: about 4 per pixel of a figure 1,000 pixels wide
OVERVIEW_BINS = 4_000
#: samples recorded between two folds into the overview (6 MB of speed, current and voltage)
_FOLD_SAMPLES = 1 << 18


class _Overview:
    """Folds a run's 1e-4 s records into an overview as they are written, one block at a time.

    The kernel writes sample k at index k of its record array, so the array spans the whole run; it is an
    anonymous memory map whose pages are handed back to the OS once folded (``MADV_DONTNEED``): the
    resident part stays about one block (without ``madvise``, e.g. on Windows, it is the whole run's
    24 bytes a sample, as ``simulate``'s)."""

    def __init__(self, n: int, bins: int, windows: Sequence[tuple[float, float]], dt: float) -> None:
        self.n = n
        self.width = -(-n // max(int(bins), 1))  # samples per stretch
        self._map = mmap.mmap(-1, 3 * n * 8)
        self.rec = np.frombuffer(self._map, dtype=np.float64).reshape(3, 1, n)
        # samples in the windows (sample j is the state at (j + 1) dt), one more each side
        idx = [
            np.arange(max(round(a / dt) - 2, 0), min(round(b / dt), n - 1) + 1) for a, b in windows if a <= b
        ]
        self.windows = np.unique(np.concatenate(idx)) if idx else np.zeros(0, dtype=np.int64)
        self.done = 0  # samples folded
        self.prev: np.ndarray | None = None  # the last folded sample (w, i, V)
        self.idx: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []
        self.freed = [-(-c * n * 8 // mmap.PAGESIZE) * mmap.PAGESIZE for c in range(3)]

    def fold(self, upto: int) -> None:
        """Fold the whole stretches among samples [done, upto) (all of them when ``upto`` is the end)."""
        lo = self.done
        hi = upto if upto >= self.n else lo + (upto - lo) // self.width * self.width
        if hi <= lo:
            return
        seg = self.rec[:, 0, lo:hi]
        starts = np.arange(0, hi - lo, self.width)
        picks = [starts, np.minimum(starts + self.width, hi - lo) - 1]
        full = (hi - lo) // self.width * self.width
        for x in seg:  # the extremes of speed, current and voltage in every stretch
            if full:
                xs = x[:full].reshape(-1, self.width)
                base = starts[: xs.shape[0]]
                picks += [base + np.argmin(xs, axis=1), base + np.argmax(xs, axis=1)]
            if full < hi - lo:
                picks += [full + np.array([np.argmin(x[full:]), np.argmax(x[full:])])]
        # the last change: a diverged motor is frozen at its last finite state, and a figure marks it
        ext = seg if self.prev is None else np.concatenate([self.prev[:, None], seg], axis=1)
        moved = np.flatnonzero(np.any(ext[:, 1:] != ext[:, :-1], axis=0))
        if moved.size:
            p = int(moved[-1]) - (0 if self.prev is None else 1)  # sample p differs from p + 1
            picks.append(np.array([q for q in (p, p + 1) if q >= 0]))
        w = self.windows
        picks.append(w[np.searchsorted(w, lo) : np.searchsorted(w, hi)] - lo)
        keep = np.unique(np.concatenate(picks))
        self.idx.append(keep + lo)
        self.vals.append(seg[:, keep])  # a copy (fancy indexing): the pages may go below
        self.prev = seg[:, -1].copy()
        self.done = hi
        if hi < self.n:
            self._release(hi)

    def _release(self, hi: int) -> None:
        """Hand back the pages of each channel below sample ``hi`` (never a page another channel shares)."""
        if not hasattr(self._map, "madvise") or not hasattr(mmap, "MADV_DONTNEED"):
            return
        for c in range(3):
            end = (c * self.n + hi) * 8 // mmap.PAGESIZE * mmap.PAGESIZE
            if end > self.freed[c]:
                self._map.madvise(mmap.MADV_DONTNEED, self.freed[c], end - self.freed[c])
                self.freed[c] = end

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """Kept sample indices (sorted, distinct) and their (3, k) values (w [rpm], i [A], V [V])."""
        idx = np.concatenate(self.idx)
        vals = np.concatenate(self.vals, axis=1)
        idx, first = np.unique(idx, return_index=True)  # a block's first change may repeat the last one
        return idx, vals[:, first]


def simulate_overview(
    scenario: Scenario | Mapping[str, Any] | str,
    gains: Any,
    preset: str | PlantConfig = "paper",
    windows: Sequence[tuple[float, float]] = (),
    *,
    weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
    noise_seed: int = 0,
    max_samples: int = OVERVIEW_MAX_SAMPLES,
    bins: int = OVERVIEW_BINS,
) -> SimResult:
    """``simulate(scenario, gains, preset, features=False)`` for a figure, in memory that does not grow with
    the run: a run of at most ``max_samples`` 1e-4 s samples is exactly that; a longer one keeps only the
    samples a figure draws of it. Those are, in time order (``t_s`` is then not evenly spaced): of each of
    ``bins`` equal stretches, its first and last sample and the extremes of speed, current and voltage
    (so every peak of the whole run is there, at its time); every sample within ``windows`` ((a, b) in s,
    e.g. the transient after each set-point change); and the first sample of the final stretch where
    nothing changes (where a diverged motor froze). The metrics and objective are the whole run's, exactly
    (the kernel streams them), and every kept sample is the one ``simulate`` records.

    ``simulate`` of a 3,600 s run records 36 million samples: 48 bytes each with the set-point, load and
    time traces (1.7 GB), more than a figure can show; this keeps ~6 MB at a time.
    """
    sc = as_scenario(scenario)
    plant = get_preset(preset)
    n_steps, n_sub = sc.grid(plant)
    if n_sub <= max_samples:
        return simulate(sc, gains, plant, weights=weights, features=False, noise_seed=noise_seed)
    w = mt.check_weights(weights)
    sched = _gain_schedule(gains, 1, n_steps, False)[0][0]
    mb = MotorBatch(plant, 1)
    mb.reset([sc], noise_keys=_noise_keys(mb, noise_seed))
    ov = _Overview(n_sub, bins, windows, plant.dt_s)
    per = plant.substeps_per_control
    block = max(_FOLD_SAMPLES // per, 1)
    for c0 in range(0, n_steps, block):
        c1 = min(c0 + block, n_steps)
        # equal gains in one kernel call: a run's samples and metrics do not depend on how it is split
        change = np.flatnonzero(np.any(sched[c0 + 1 : c1] != sched[c0 : c1 - 1], axis=1)) + c0 + 1
        for a, b in itertools.pairwise([c0, *change.tolist(), c1]):
            mb.advance(np.ascontiguousarray(sched[a : a + 1]), (b - a) * per, ov.rec, 1)
        ov.fold(c1 * per)
    idx, vals = ov.result()
    del ov
    dt = plant.dt_s
    return SimResult(
        scenario=sc,
        plant=plant,
        t_s=(idx + 1) * dt,
        omega_rpm=vals[0],
        current_a=vals[1],
        voltage_v=vals[2],
        setpoint_rpm=_profile_trace(sc.setpoint_profile, idx, dt),
        load_torque_nm=_profile_trace(sc.load_profile, idx, dt),
        gains=sched,
        features=None,
        objective=float(mb.objective(w)[0]),
        diverged=bool(mb.diverged[0]),
        weights=w,
        batch=False,
        _batch=mb,
    )
