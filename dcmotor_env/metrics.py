"""Step-response metrics (the paper's eq. 14-18, generalised) and the objective (eq. 21).

One definition serves everyone: the same streaming accumulator (``acc_begin``/``acc_update``, compiled
with numba) runs inside the simulation kernel, where it needs O(1) memory per motor, and over a recorded
trace in :func:`step_metrics`. :func:`finalize` turns an accumulator row into the metrics dict and
:func:`objective` is the only objective in the package (GA fitness, env summary, benchmark score).

Conventions (docs/metrics.md, "The paper's metrics (generalised)"). For a step from ``omega0`` to
``setpoint`` with ``s = sign(setpoint - omega0)`` (+1 when equal) and ``ref = |setpoint|``
(``|setpoint - omega0|`` when the set-point is 0, 1 rpm when both are 0):

* ``rise_time_s``: first sample with ``|w - sp| <= 0.1 ref`` (for an upward step: reaches 90 % of sp);
* ``settling_time_s``: first sample of the final stretch with ``|w - sp| <= 0.02 ref`` (inf if outside
  at the end);
* ``overshoot_pct``: ``max s (w - sp) / ref * 100`` (negative when sp is never reached);
* ``peak_time_s``: time of that maximum; ``down_time_s``: first sample with ``s (w - sp) >= 0``;
* ``steady_state_error_rpm``: ``|w - sp|`` at the last sample;
* ``damping_ratio`` / ``natural_frequency_rad_s``: eq. 16-17 with ``|Mp|`` (as the paper's Table 1);
* standard ones: ``rise_time_10_90_s`` (10 % to 90 % of the step from omega0), ``settling_time_step_s``
  and ``overshoot_step_pct`` (relative to the step size), ``iae`` [rpm s], ``ise`` [rpm^2 s],
  ``itae`` [rpm s^2], ``energy_j`` (electrical input, sum of V i dt), ``peak_voltage_v``, ``peak_current_a``.

Times are sample times measured from the step's start (t0 = 0 unless given); for the times the initial
state counts as a sample at t0, so a response that starts inside a band has a time of 0 for it. The
extremes (overshoot, peak time) are over the samples after t0 (docs/metrics.md, "A step: notation").
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numba as nb
import numpy as np

# Accumulator layout: one row of NACC floats per (motor, set-point segment).
A_SP, A_REF, A_S, A_W0, A_RISE, A_SETTLE, A_DOWN, A_PEAK, A_TPEAK = range(9)
A_T10, A_T90, A_SETTLE_STEP, A_IAE, A_ISE, A_ITAE, A_ENERGY, A_VPEAK, A_IPEAK = range(9, 18)
A_ERR, A_T, A_N, A_DIV, A_T0 = range(18, 23)
# A_EWM: exponentially weighted sum of |w - sp| [rpm] and A_WSUM the sum of its weights (their ratio is the
# weighted mean); A_WIN: the weight c per sample (0: not kept, and eq. 21 takes the last sample's error,
# the paper's; ``PlantConfig.ess_window_s`` sets it)
A_EWM, A_WIN, A_WSUM = 23, 24, 25
NACC = 26

RISE_BAND = 0.1
SETTLE_BAND = 0.02
REF_FLOOR_RPM = 1.0

#: eq. 21 terms that are undefined (never rose, never settled, NaN) cost this much each (s, %, rpm).
UNDEFINED_TERM_PENALTY = 1e3
#: a diverged rollout (non-finite state or |w| past the plant's limit) costs this, whatever its metrics.
DIVERGENCE_PENALTY = 1e6
#: J below this counts as this in a ratio J / J_ref (docs/metrics.md): 1 ms, 0.001 % or 0.001 rpm is
#: below what eq. 21 tells apart on a drive, and a step that starts inside the 2 % band scores ~1e-6
#: with gains that do nothing, which made any other controller's ratio there 100-10,000x
RATIO_FLOOR = 1e-3

METRIC_KEYS = (
    "rise_time_s",
    "settling_time_s",
    "down_time_s",
    "overshoot_pct",
    "steady_state_error_rpm",
    "peak_time_s",
    "damping_ratio",
    "natural_frequency_rad_s",
    "rise_time_10_90_s",
    "settling_time_step_s",
    "overshoot_step_pct",
    "iae",
    "ise",
    "itae",
)


@nb.njit(cache=True, inline="always")
def acc_begin(acc: np.ndarray, m: int, sp: float, y0: float, t0: float) -> None:
    """Start a segment for column ``m`` of ``acc`` (shape (NACC, M)): step from ``y0`` to ``sp`` (rpm)."""
    d = sp - y0
    s = 1.0 if d >= 0.0 else -1.0
    ref = abs(sp)
    if ref == 0.0:
        ref = abs(d)
    if ref == 0.0:
        ref = REF_FLOOR_RPM
    e0 = y0 - sp
    a0 = abs(e0)
    acc[A_SP, m] = sp
    acc[A_REF, m] = ref
    acc[A_S, m] = s
    acc[A_W0, m] = y0
    acc[A_RISE, m] = 0.0 if a0 <= RISE_BAND * ref else -1.0
    acc[A_SETTLE, m] = 0.0 if a0 <= SETTLE_BAND * ref else -1.0
    acc[A_DOWN, m] = 0.0 if s * e0 >= 0.0 else -1.0
    acc[A_PEAK, m] = -np.inf
    acc[A_TPEAK, m] = 0.0
    acc[A_T10, m] = 0.0 if d == 0.0 else -1.0
    acc[A_T90, m] = 0.0 if d == 0.0 else -1.0
    acc[A_SETTLE_STEP, m] = 0.0 if d == 0.0 else -1.0
    acc[A_IAE, m] = 0.0
    acc[A_ISE, m] = 0.0
    acc[A_ITAE, m] = 0.0
    acc[A_ENERGY, m] = 0.0
    acc[A_VPEAK, m] = 0.0
    acc[A_IPEAK, m] = 0.0
    acc[A_ERR, m] = e0
    acc[A_T, m] = 0.0
    acc[A_N, m] = 0.0
    acc[A_DIV, m] = 0.0
    acc[A_T0, m] = t0
    acc[A_EWM, m] = 0.0
    acc[A_WSUM, m] = 0.0


# The update is split in groups: the kernel runs each in its own loop over motors, because LLVM vectorises
# each small loop but not one loop with all of them, and the GA needs only the eq.-21 groups (rise and
# settling, extreme and final error). ``acc_update`` is all of them in order. ``live`` is 1.0, or 0.0 for
# a frozen (diverged) motor, whose row then stays unchanged; the bodies use selects only, no branches.
@nb.njit(cache=True, inline="always")
def acc_rise_settle(acc: np.ndarray, m: int, t: float, y: float, live: float) -> None:
    """Rise: first sample inside the 10 % band. Settling: first sample of the final stretch in the 2 %."""
    sp = acc[A_SP, m]
    ref = acc[A_REF, m]
    a = abs(y - sp)
    on = live > 0.0
    rise = acc[A_RISE, m]
    acc[A_RISE, m] = t if (on & (rise < 0.0) & (a <= RISE_BAND * ref)) else rise
    settle = acc[A_SETTLE, m]
    new_settle = -1.0 if a > SETTLE_BAND * ref else (t if settle < 0.0 else settle)
    acc[A_SETTLE, m] = new_settle if on else settle


@nb.njit(cache=True, inline="always")
def acc_peak(acc: np.ndarray, m: int, t: float, y: float, live: float) -> None:
    """Extreme of s (w - sp) and its time; the last error and time; the sample count."""
    e = y - acc[A_SP, m]
    se = acc[A_S, m] * e
    on = live > 0.0
    peak = acc[A_PEAK, m]
    higher = on & (se > peak)
    acc[A_PEAK, m] = se if higher else peak
    tpeak = acc[A_TPEAK, m]
    acc[A_TPEAK, m] = t if higher else tpeak
    err = acc[A_ERR, m]
    acc[A_ERR, m] = e if on else err
    tl = acc[A_T, m]
    acc[A_T, m] = t if on else tl
    acc[A_N, m] += live


@nb.njit(cache=True, inline="always")
def acc_peak_error(acc: np.ndarray, m: int, y: float, live: float) -> None:
    """The eq.-21 part of :func:`acc_peak`: extreme of s (w - sp) and the last error (no times)."""
    e = y - acc[A_SP, m]
    se = acc[A_S, m] * e
    on = live > 0.0
    peak = acc[A_PEAK, m]
    acc[A_PEAK, m] = se if (on & (se > peak)) else peak
    err = acc[A_ERR, m]
    acc[A_ERR, m] = e if on else err


@nb.njit(cache=True, inline="always")
def acc_objective(acc: np.ndarray, m: int, t: float, y: float, live: float) -> None:
    """Everything eq. 21 needs, in one pass over the motors: rise, settling, extreme, last error."""
    acc_rise_settle(acc, m, t, y, live)
    acc_peak_error(acc, m, y, live)


@nb.njit(cache=True, inline="always")
def acc_events(acc: np.ndarray, m: int, t: float, y: float, live: float) -> None:
    """Down time (set-point crossing), 10 % / 90 % of the step, settling in 2 % of the step."""
    sp = acc[A_SP, m]
    s = acc[A_S, m]
    d = sp - acc[A_W0, m]
    e = y - sp
    se = s * e
    on = live > 0.0
    down = acc[A_DOWN, m]
    acc[A_DOWN, m] = t if (on & (down < 0.0) & (se >= 0.0)) else down
    t10 = acc[A_T10, m]
    acc[A_T10, m] = t if (on & (t10 < 0.0) & (se + 0.9 * s * d >= 0.0)) else t10
    t90 = acc[A_T90, m]
    acc[A_T90, m] = t if (on & (t90 < 0.0) & (se + 0.1 * s * d >= 0.0)) else t90
    ad = abs(d)
    step_band = SETTLE_BAND * (ad if ad != 0.0 else acc[A_REF, m])
    ss = acc[A_SETTLE_STEP, m]
    new_ss = -1.0 if abs(e) > step_band else (t if ss < 0.0 else ss)
    acc[A_SETTLE_STEP, m] = new_ss if on else ss


@nb.njit(cache=True, inline="always")
def acc_sums(
    acc: np.ndarray, m: int, t: float, h: float, y: float, volt: float, cur: float, live: float
) -> None:
    """IAE, ISE, ITAE, electrical energy (rectangle rule over the sample spacing h), peak |V| and |i|."""
    e = y - acc[A_SP, m]
    a = abs(e)
    hl = h * live
    on = live > 0.0
    acc[A_IAE, m] += a * hl
    acc[A_ISE, m] += e * e * hl
    acc[A_ITAE, m] += t * a * hl
    acc[A_ENERGY, m] += volt * cur * hl
    vp = acc[A_VPEAK, m]
    av = abs(volt)
    acc[A_VPEAK, m] = av if (on & (av > vp)) else vp
    ip = acc[A_IPEAK, m]
    ac = abs(cur)
    acc[A_IPEAK, m] = ac if (on & (ac > ip)) else ip


@nb.njit(cache=True, inline="always")
def acc_window(acc: np.ndarray, m: int, y: float, live: float) -> None:
    """The windowed steady-state error: S <- S + c (|w - sp| - S) and W <- W + c (1 - W), c = ``acc[A_WIN]``
    (= h / tau); S / W is the mean of |w - sp| with weights (1 - c)^(n-1-k), normalised even for a segment
    of a few samples."""
    ew = acc[A_EWM, m]
    ws = acc[A_WSUM, m]
    a = abs(y - acc[A_SP, m])
    c = acc[A_WIN, m]
    on = live > 0.0
    acc[A_EWM, m] = ew + c * (a - ew) if on else ew
    acc[A_WSUM, m] = ws + c * (1.0 - ws) if on else ws


@nb.njit(cache=True, inline="always")
def window_error(row: np.ndarray) -> float:
    """The windowed error of a finished accumulator row (0 before its first sample)."""
    return row[A_EWM] / row[A_WSUM] if row[A_WSUM] > 0.0 else 0.0


@nb.njit(cache=True, inline="always")
def acc_update(
    acc: np.ndarray, m: int, t: float, h: float, y: float, volt: float, cur: float, live: float
) -> None:
    """Feed one sample: time ``t`` since the segment start, spacing ``h``, speed ``y`` [rpm], V, i."""
    acc_rise_settle(acc, m, t, y, live)
    acc_peak(acc, m, t, y, live)
    acc_events(acc, m, t, y, live)
    acc_sums(acc, m, t, h, y, volt, cur, live)


@nb.njit(cache=True)
def _acc_trace(acc: np.ndarray, t: np.ndarray, y: np.ndarray, volt: np.ndarray, cur: np.ndarray) -> None:
    tp = 0.0
    for j in range(t.shape[0]):
        if not (math.isfinite(y[j]) and math.isfinite(volt[j]) and math.isfinite(cur[j])):
            acc[A_DIV, 0] = 1.0
            return
        acc_update(acc, 0, t[j], t[j] - tp, y[j], volt[j], cur[j], 1.0)
        if acc[A_WIN, 0] > 0.0:
            acc_window(acc, 0, y[j], 1.0)
        tp = t[j]


def _time(x: float) -> float:
    return float(x) if x >= 0.0 else math.inf


def damping_ratio(overshoot_pct: float) -> float:
    """Eq. 16 with |Mp| (the paper's Table 1): zeta = -ln(|Mp|/100) / sqrt(pi^2 + ln^2(|Mp|/100))."""
    x = abs(float(overshoot_pct)) / 100.0
    if not math.isfinite(x):
        return 0.0
    if x == 0.0:
        return 1.0
    lx = math.log(x)
    return -lx / math.sqrt(math.pi**2 + lx * lx)


def natural_frequency(damping: float, peak_time_s: float) -> float:
    """Eq. 17: wn = pi / (tp sqrt(1 - zeta^2)) [rad/s]; inf where undefined (tp = 0 or zeta >= 1)."""
    q = 1.0 - float(damping) ** 2
    if not (peak_time_s > 0.0) or not (q > 0.0) or not math.isfinite(peak_time_s):
        return math.inf
    return math.pi / (peak_time_s * math.sqrt(q))


def finalize(row: np.ndarray) -> dict[str, Any]:
    """Metrics dict from one accumulator row (length NACC)."""
    ref = float(row[A_REF])
    sp = float(row[A_SP])
    w0 = float(row[A_W0])
    d = sp - w0
    step_ref = abs(d) if d != 0.0 else ref
    peak = float(row[A_PEAK])
    if not row[A_PEAK] > -np.inf:  # no sample yet: only the initial state is known
        peak = float(row[A_S]) * (w0 - sp)
    mp = peak / ref * 100.0
    zeta = damping_ratio(mp)
    tp = float(row[A_TPEAK])
    t10, t90 = row[A_T10], row[A_T90]
    return {
        "rise_time_s": _time(row[A_RISE]),
        "settling_time_s": _time(row[A_SETTLE]),
        "down_time_s": _time(row[A_DOWN]),
        "overshoot_pct": mp,
        "steady_state_error_rpm": abs(float(row[A_ERR])),
        "peak_time_s": tp,
        "damping_ratio": zeta,
        "natural_frequency_rad_s": natural_frequency(zeta, tp),
        "rise_time_10_90_s": float(t90 - t10) if (t10 >= 0.0 and t90 >= 0.0) else math.inf,
        "settling_time_step_s": _time(row[A_SETTLE_STEP]),
        "overshoot_step_pct": max(0.0, peak) / step_ref * 100.0,
        "iae": float(row[A_IAE]),
        "ise": float(row[A_ISE]),
        "itae": float(row[A_ITAE]),
        "energy_j": float(row[A_ENERGY]),
        "peak_voltage_v": float(row[A_VPEAK]),
        "peak_current_a": float(row[A_IPEAK]),
        "setpoint_rpm": sp,
        "omega0_rpm": w0,
        "final_speed_rpm": sp + float(row[A_ERR]),
        "start_time_s": float(row[A_T0]),
        "duration_s": float(row[A_T]),
        "diverged": bool(row[A_DIV] != 0.0),
        # only for a plant that scores it (``PlantConfig.ess_window_s``): eq. 21 then uses it
        **({"steady_state_error_window_rpm": float(window_error(row))} if row[A_WIN] > 0.0 else {}),
    }


def step_metrics(
    t_s: Sequence[float] | np.ndarray,
    omega_rpm: Sequence[float] | np.ndarray,
    setpoint_rpm: float,
    omega0_rpm: float,
    *,
    voltage_v: Sequence[float] | np.ndarray | None = None,
    current_a: Sequence[float] | np.ndarray | None = None,
    t0_s: float = 0.0,
    ess_window_s: float = 0.0,
    sample_dt_s: float | None = None,
) -> dict[str, Any]:
    """Metrics of one step response sampled at ``t_s`` (from ``omega0_rpm`` at ``t0_s`` to ``setpoint_rpm``).

    A non-finite sample marks the run as diverged; the metrics then cover the samples before it.
    ``energy_j``, ``peak_voltage_v`` and ``peak_current_a`` are 0 unless voltage and current are given.
    ``ess_window_s`` > 0 adds ``steady_state_error_window_rpm`` (``PlantConfig.ess_window_s``), which eq.
    21 then uses; its weight per sample is ``sample_dt_s / ess_window_s`` (default spacing: that of
    ``t_s``, uniform sampling assumed; give it for a trace of one sample).
    """
    t = np.asarray(t_s, dtype=np.float64).ravel() - float(t0_s)
    y = np.asarray(omega_rpm, dtype=np.float64).ravel()
    if t.shape != y.shape:
        raise ValueError(f"t_s and omega_rpm must have the same length, got {t.shape[0]} and {y.shape[0]}")
    if t.size and (not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0) or t[0] < 0):
        raise ValueError("t_s must be finite, strictly increasing and not before t0_s")
    sp = float(setpoint_rpm)
    w0 = float(omega0_rpm)
    if not (math.isfinite(sp) and math.isfinite(w0)):
        raise ValueError(f"setpoint_rpm = {setpoint_rpm!r}, omega0_rpm = {omega0_rpm!r}: must be finite")
    zeros = np.zeros_like(y)
    volt = zeros if voltage_v is None else np.asarray(voltage_v, dtype=np.float64).ravel()
    cur = zeros if current_a is None else np.asarray(current_a, dtype=np.float64).ravel()
    if volt.shape != y.shape or cur.shape != y.shape:
        raise ValueError("voltage_v and current_a must have the same length as omega_rpm")
    acc = np.zeros((NACC, 1))
    acc_begin(acc, 0, sp, w0, float(t0_s))
    if ess_window_s > 0.0:
        h = sample_dt_s if sample_dt_s is not None else (t[1] - t[0] if t.size > 1 else None)
        if h is None or not h > 0.0:
            raise ValueError("ess_window_s needs sample_dt_s > 0 for a trace of fewer than two samples")
        acc[A_WIN, 0] = h / ess_window_s
    _acc_trace(acc, t, y, volt, cur)
    return finalize(acc[:, 0])


def segment_metrics(
    t_s: np.ndarray,
    omega_rpm: np.ndarray,
    setpoint_profile: Sequence[tuple[float, float]],
    omega0_rpm: float,
    ess_window_s: float = 0.0,
    **traces: np.ndarray,
) -> list[dict[str, Any]]:
    """Per-segment metrics of a piecewise-constant set-point profile ``[(t_start, sp), ...]``.

    Each segment starts from the speed it inherits (the last sample before its start, or omega0) and its
    times are measured from the segment's start.
    """
    t = np.asarray(t_s, dtype=np.float64)
    y = np.asarray(omega_rpm, dtype=np.float64)
    h = float(t[1] - t[0]) if t.size > 1 else None  # the trace's spacing, also for one-sample segments
    out = []
    starts = [float(a) for a, _ in setpoint_profile]
    eps = 1e-9
    for k, (t_start, sp) in enumerate(setpoint_profile):
        t_end = starts[k + 1] if k + 1 < len(starts) else math.inf
        sel = (t > t_start + eps) & (t <= t_end + eps)
        before = np.nonzero(t <= t_start + eps)[0]
        y0 = float(y[before[-1]]) if before.size else float(omega0_rpm)
        seg_traces = {name: np.asarray(a)[sel] for name, a in traces.items()}
        out.append(
            step_metrics(
                t[sel],
                y[sel],
                float(sp),
                y0,
                t0_s=float(t_start),
                ess_window_s=ess_window_s,
                sample_dt_s=h,
                **seg_traces,
            )
        )
    return out


@nb.njit(cache=True)
def eq21(rise: float, settle: float, over: float, sse: float, w: np.ndarray, diverged: bool) -> float:
    """The one implementation of eq. 21 (scalar; ``w`` = 4 weights). Undefined terms cost the penalty."""
    if diverged:
        return DIVERGENCE_PENALTY
    terms = (rise, settle, abs(over), abs(sse))
    j = 0.0
    for k in range(4):
        t = terms[k]
        j += w[k] * (t if math.isfinite(t) else UNDEFINED_TERM_PENALTY)
    return j


def check_weights(weights: Sequence[float]) -> tuple[float, float, float, float]:
    try:  # numbers only: float("1") would let weights="1111" through
        w = tuple(float(x) for x in weights if not isinstance(x, (str, bytes)))
    except (TypeError, ValueError):
        w = ()
    if len(w) != 4 or not all(math.isfinite(x) and x >= 0 for x in w):
        raise ValueError(
            f"weights = {weights!r}: must be 4 finite numbers >= 0 (rise, settling, overshoot, sse)"
        )
    return w


def objective(metrics: Mapping[str, Any], weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0)) -> float:
    """Eq. 21: ``J = w1 rise_time + w2 settling_time + w3 |overshoot| + w4 |steady_state_error|``.

    The steady-state error is ``steady_state_error_window_rpm`` where the plant scores one (the window
    mean, ``PlantConfig.ess_window_s``), else the last sample's ``steady_state_error_rpm`` (the paper).

    Units s, s, %, rpm. Lower is better. Always finite: an undefined term (never rose, never settled)
    costs ``UNDEFINED_TERM_PENALTY``; a diverged run costs ``DIVERGENCE_PENALTY``.
    """
    w = np.asarray(check_weights(weights))
    return float(
        eq21(
            float(metrics["rise_time_s"]),
            float(metrics["settling_time_s"]),
            float(metrics["overshoot_pct"]),
            float(metrics.get("steady_state_error_window_rpm", metrics["steady_state_error_rpm"])),
            w,
            bool(metrics.get("diverged", False)),
        )
    )


def aggregate(segments: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One metrics dict for a multi-segment profile: the mean of each metric over the segments
    (inf if any segment's is inf), ``diverged`` if any segment diverged, and the segments themselves."""
    if len(segments) == 1:
        return dict(segments[0])
    out: dict[str, Any] = {}
    for key, val in segments[0].items():
        if isinstance(val, bool):
            out[key] = any(bool(s[key]) for s in segments)
        elif isinstance(val, (int, float)):
            out[key] = float(np.mean([float(s[key]) for s in segments]))
    out["start_time_s"] = float(segments[0]["start_time_s"])
    out["duration_s"] = float(sum(float(s["duration_s"]) for s in segments))
    out["segments"] = [dict(s) for s in segments]
    return out


def episode_objective(
    segments: Sequence[Mapping[str, Any]], weights: Sequence[float] = (1, 1, 1, 1)
) -> float:
    """Objective of a whole (possibly multi-segment) run: the mean of eq. 21 over its set-point segments."""
    return float(np.mean([objective(s, weights) for s in segments]))


@nb.njit(cache=True)
def objective_rows(acc: np.ndarray, n_seg: np.ndarray, w: np.ndarray, partial: bool) -> np.ndarray:
    """Eq.-21 objective per motor straight from kernel accumulators ``acc`` (B, P, NACC): the mean over the
    first ``n_seg[b]`` set-point segments (the rest is padding or not reached yet), ``w`` = 4 validated
    weights. ``partial=True`` scores a run still under way: a rise or settling time that is still pending
    counts as the time elapsed so far instead of the penalty."""
    out = np.zeros(acc.shape[0])
    for b in range(acc.shape[0]):
        n = max(n_seg[b], 1)
        for p in range(n):
            r = acc[b, p]
            pending = r[A_T] if partial else np.inf
            rise = r[A_RISE] if r[A_RISE] >= 0.0 else pending
            settle = r[A_SETTLE] if r[A_SETTLE] >= 0.0 else pending
            peak = r[A_PEAK] if r[A_PEAK] > -np.inf else r[A_S] * (r[A_W0] - r[A_SP])
            err = window_error(r) if r[A_WIN] > 0.0 else r[A_ERR]
            out[b] += eq21(rise, settle, peak / r[A_REF] * 100.0, err, w, r[A_DIV] != 0.0)
        out[b] /= n
    return out


#: samples of the window-mean steady-state error: the last 0.1 s at the 0.01 s control period
WINDOW_SAMPLES = 10


def window_error_rpm(omega_rpm: Any, setpoint_rpm: Any, n: int = WINDOW_SAMPLES) -> float:
    """Window-mean steady-state error: mean |w - sp| over the last ``n`` samples of a trace [rpm].

    Eq. 21 takes its steady-state error from the last sample alone, so one sample of noise-driven ripple
    decides it; this averages the ripple out (the robustness suite reports both)."""
    w = np.asarray(omega_rpm, dtype=np.float64).ravel()
    sp = np.asarray(setpoint_rpm, dtype=np.float64).ravel()
    if w.shape != sp.shape or w.size == 0:
        raise ValueError(
            f"omega_rpm and setpoint_rpm must be equal-length non-empty traces, got {w.shape}, {sp.shape}"
        )
    if n < 1:
        raise ValueError(f"n = {n!r}: must be >= 1")
    return float(np.mean(np.abs(w[-n:] - sp[-n:])))
