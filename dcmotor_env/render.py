"""``rgb_array`` rendering: speed and set-point, voltage, and gains over the episode so far.

The plotting helpers here (gain step series, the spike-robust voltage range, gain axes with units) are
shared with the figures of ``experiments.figures``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

#: Axis labels of the gains. The PID law is ``V = Kp e + Ki int(e) dt + Kd de/dt`` with the error e in
#: rad/s and V in volts (``dcmotor_env.kernel``), hence these units.
GAIN_LABELS = ("Kp [V/(rad/s)]", "Ki [V/rad]", "Kd [V/(rad/s²)]")

#: Width (samples) of the running median that defines the voltage range: features narrower than half of it
#: (a derivative kick lasts one substep) are spikes and are clipped; edges and monotonic runs are kept.
DESPIKE_WIDTH = 5


#: gain rows a figure draws of a long run at most (``gain_steps(..., max_rows=)``): 8 per pixel of a
#: figure 1,000 pixels wide, where a 3,600 s run applies 360,000 (each step drawn is ~100 bytes of
#: matplotlib's paths, 110 MB per controller)
OVERVIEW_ROWS = 8_000


def gain_steps(
    t_applied_s: Sequence[float] | np.ndarray,
    gains: Sequence[Sequence[float]] | np.ndarray,
    t_end_s: float,
    max_rows: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The (t, gains) series that draws each gain from the time it is applied (``step(where="post")``).

    Gains row k applies over [t_applied_s[k], t_applied_s[k + 1]) and the last row until ``t_end_s``;
    the series is t = (t_0, ..., t_{n-1}, t_end), gains = (g_0, ..., g_{n-1}, g_{n-1}): (n + 1,) and
    (n + 1, 3). No gains give empty arrays.

    ``max_rows``: more rows than this are drawn as an overview. Rows equal to the one before are dropped
    (the steps drawn are the same); if still too many, of ``max_rows // 8`` equal stretches of rows only
    the first and, per gain, the lowest and the highest are kept, each in force until the next kept one.
    """
    t = np.asarray(t_applied_s, dtype=float).reshape(-1)
    g = np.asarray(gains, dtype=float).reshape(-1, 3)
    if t.shape[0] != g.shape[0]:
        raise ValueError(f"{t.shape[0]} application times for {g.shape[0]} gain rows")
    if t.shape[0] == 0:
        return np.zeros(0), np.zeros((0, 3))
    if np.any(np.diff(t) <= 0) or not t_end_s >= t[-1]:
        raise ValueError("application times must increase and end no later than t_end_s")
    if max_rows is not None and t.shape[0] > max_rows:
        keep = _step_overview(g, max_rows)
        t, g = t[keep], g[keep]
    return np.append(t, float(t_end_s)), np.vstack([g, g[-1:]])


def _step_overview(g: np.ndarray, max_rows: int) -> np.ndarray:
    """Indices of the rows of ``g`` (n, 3) that ``gain_steps`` keeps for ``max_rows``."""
    keep = np.flatnonzero(np.concatenate([[True], np.any(g[1:] != g[:-1], axis=1)]))
    if keep.size <= max_rows:
        return keep
    n = g.shape[0]
    width = -(-n // max(max_rows // 8, 1))
    full = n // width * width
    picks = [np.arange(0, n, width)]
    for j in range(3):
        col = g[:, j]
        if full:
            blocks = col[:full].reshape(-1, width)
            base = np.arange(0, full, width)
            picks += [base + np.argmin(blocks, axis=1), base + np.argmax(blocks, axis=1)]
        if full < n:
            picks += [full + np.array([np.argmin(col[full:]), np.argmax(col[full:])])]
    return np.unique(np.concatenate(picks))


def despike(x: Sequence[float] | np.ndarray, width: int = DESPIKE_WIDTH) -> np.ndarray:
    """Running median of odd ``width`` (reflected at the ends): removes spikes up to width // 2 samples."""
    a = np.asarray(x, dtype=float).reshape(-1)
    h = width // 2
    if a.size <= h or h == 0:
        return a.copy()
    win = np.lib.stride_tricks.sliding_window_view(np.pad(a, h, mode="reflect"), 2 * h + 1)
    return np.median(win, axis=-1)


def robust_range(
    traces: Sequence[Sequence[float] | np.ndarray],
    q: float = 0.0,
    pad: float = 0.08,
    min_span: float = 1.0,
) -> tuple[float, float]:
    """Axis limits that spikes do not flatten: the [q, 100 - q] percentiles of each trace's running
    median (``despike``), their union over the traces, padded by ``pad`` of the span (at least
    ``min_span``). Non-finite samples are ignored; no data gives (-1, 1)."""
    los, his = [], []
    for tr in traces:
        a = np.asarray(tr, dtype=float).reshape(-1)
        a = a[np.isfinite(a)]
        if a.size == 0:
            continue
        m = despike(a)
        lo, hi = np.percentile(m, [q, 100.0 - q])
        los.append(float(lo))
        his.append(float(hi))
    if not los:
        return -1.0, 1.0
    lo, hi = min(los), max(his)
    span = max(hi - lo, min_span)
    mid = 0.5 * (lo + hi)
    lo, hi = min(lo, mid - 0.5 * span), max(hi, mid + 0.5 * span)
    return lo - pad * span, hi + pad * span


def operating_range(
    levels: Sequence[float] | np.ndarray,
    traces: Sequence[Sequence[float] | np.ndarray],
    reach: float = 1.0,
    pad: float = 0.08,
    min_span: float = 100.0,
) -> tuple[float, float]:
    """Speed limits that a diverging run does not flatten: the range of ``levels`` (set-points and
    initial speed) widened to the traces as far as ``reach`` times that range beyond it, then padded."""
    lv = np.asarray(levels, dtype=float).reshape(-1)
    lv = lv[np.isfinite(lv)]
    lo_l, hi_l = (float(lv.min()), float(lv.max())) if lv.size else (0.0, 0.0)
    span = max(hi_l - lo_l, min_span)
    lo, hi = lo_l, hi_l
    for tr in traces:
        a = np.asarray(tr, dtype=float).reshape(-1)
        a = a[np.isfinite(a)]
        if a.size:
            lo = min(lo, max(float(a.min()), lo_l - reach * span))
            hi = max(hi, min(float(a.max()), hi_l + reach * span))
    if hi - lo < min_span:
        mid = 0.5 * (lo + hi)
        lo, hi = mid - 0.5 * min_span, mid + 0.5 * min_span
    return lo - pad * (hi - lo), hi + pad * (hi - lo)


def fmt_si(x: float, unit: str) -> str:
    """``x`` signed, to 3 significant digits, volts with an SI prefix: +4.83 kV, -1.15 MV, +215 V,
    -1.87e+04 rpm."""
    if unit != "V" or not np.isfinite(x) or abs(x) < 1e3:
        return f"{x:+.3g} {unit}"
    e = min(int(np.floor(np.log10(abs(x)) / 3)), 4)
    return f"{x / 10.0 ** (3 * e):+.3g} {'kMGT'[e - 1]}{unit}"


def clip_note(
    traces: Sequence[tuple[np.ndarray, np.ndarray]],
    lo: float,
    hi: float,
    unit: str = "V",
    what: str = "spikes clipped",
    tol: float = 0.1,
) -> str | None:
    """A note for a panel limited to [lo, hi] whose (t, y) traces go beyond it by more than ``tol`` of
    the span: the highest and lowest peaks and their times; None when nothing is clipped."""
    parts = []
    margin = tol * (hi - lo)
    for sign in (1.0, -1.0):
        best: tuple[float, float] | None = None
        for t, y in traces:
            t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
            ok = np.isfinite(y)
            if not ok.any():
                continue
            k = int(np.argmax(np.where(ok, sign * y, -np.inf)))
            if best is None or sign * y[k] > sign * best[1]:
                best = (float(t[k]), float(y[k]))
        if best is not None and (best[1] > hi + margin if sign > 0 else best[1] < lo - margin):
            parts.append(f"{'peak' if sign > 0 else 'min'} {fmt_si(best[1], unit)} at t = {best[0]:.4g} s")
    return None if not parts else f"{what}: " + ", ".join(parts)


def note(ax: Any, text: str | None, fontsize: float = 7.0) -> None:
    """Write ``text`` above the right end of ``ax`` (clear of the data)."""
    if text:
        ax.set_title(text, loc="right", fontsize=fontsize, color="0.3")


def voltage_range(
    traces: Sequence[tuple[np.ndarray, np.ndarray]],
    q: float = 0.0,
    limit_v: float | None = None,
) -> tuple[float, float]:
    """``robust_range`` of the traces' voltages; with a supply limit, a side the voltage reaches (it
    saturates: no spike can pass it) is widened to show the limit."""
    lo, hi = robust_range([v for _, v in traces], q=q)
    if limit_v is not None:
        v = np.concatenate([np.asarray(y, dtype=float).reshape(-1) for _, y in traces] or [np.zeros(0)])
        v = v[np.isfinite(v)]
        if v.size and v.max() >= 0.999 * limit_v:
            hi = max(hi, 1.06 * limit_v)
        if v.size and v.min() <= -0.999 * limit_v:
            lo = min(lo, -1.06 * limit_v)
    return lo, hi


def voltage_axis(
    ax: Any,
    traces: Sequence[tuple[np.ndarray, np.ndarray]],
    q: float = 0.0,
    fontsize: float = 7.0,
    limit_v: float | None = None,
    what: str = "spikes clipped",
) -> tuple[float, float]:
    """Limit ``ax`` to ``voltage_range`` of the (t, V) traces, mark a supply limit, and note above the
    axes the peaks that are clipped (``what``: the note's lead)."""
    lo, hi = voltage_range(traces, q, limit_v)
    ax.set_ylim(lo, hi)
    if limit_v is not None:
        for y in (-limit_v, limit_v):
            if lo <= y <= hi:
                ax.axhline(y, color="0.5", ls=":", lw=0.9, zorder=0)
    note(ax, clip_note(traces, lo, hi, what=what), fontsize)
    return lo, hi


def nice_ceil(x: float) -> float:
    """The smallest of 1, 2, 5 x 10^k at or above ``x`` > 0."""
    e = 10.0 ** np.floor(np.log10(x))
    return float(next(m * e for m in (1.0, 2.0, 5.0, 10.0) if m * e >= x * (1 - 1e-12)))


def symlog_voltage_axis(ax: Any, linthresh_v: float, lo: float, hi: float) -> float:
    """A symmetric-log voltage axis over [lo, hi] (widened to +-the threshold), linear within +-(the
    threshold rounded up to 1, 2 or 5 x 10^k) and logarithmic beyond: kicks of kilovolts and the operating
    voltage are both readable. Ticks: a few linear ones, then the decades. Returns the threshold used."""
    from matplotlib.ticker import FixedLocator, FuncFormatter, MaxNLocator, NullFormatter

    lt = nice_ceil(max(linthresh_v, 1e-6))
    ax.set_yscale("symlog", linthresh=lt, linscale=2.5)
    top = hi * 1.6 if hi > lt else lt * 1.05
    bot = lo * 1.6 if lo < -lt else -lt * 1.05
    ax.set_ylim(bot, top)
    ticks = [float(x) for x in MaxNLocator(4, steps=(1, 2, 5, 10)).tick_values(-lt, lt) if abs(x) <= lt]
    k = 10.0 ** np.floor(np.log10(lt) + 1.0)
    while k <= max(top, -bot):
        ticks += [k, -k]
        k *= 10.0
    ax.yaxis.set_major_locator(FixedLocator(sorted(ticks)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda x, _pos: f"{x:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())
    return lt


def gain_scale(ax: Any, values: Sequence[np.ndarray] | np.ndarray, min_ratio: float = 10.0) -> str:
    """Log y axis when the nonzero gains span max / min >= ``min_ratio`` (10: a decade; 1: always) and
    none is negative, symlog (linear below the smallest nonzero |gain|) when some are zero or negative,
    else linear; returns the scale. Ticks are labelled as plain numbers (2, 5, 0.01)."""
    from matplotlib.ticker import FixedLocator, FuncFormatter, LogLocator, MaxNLocator, NullFormatter

    parts = [np.asarray(v, dtype=float).reshape(-1) for v in values]
    a = np.concatenate(parts) if parts else np.zeros(0)
    a = a[np.isfinite(a)]
    nz = np.abs(a[a != 0])
    if not (nz.size and nz.max() / nz.min() >= min_ratio):
        return "linear"
    lo, hi = float(nz.min()), float(nz.max())
    fmt = FuncFormatter(lambda x, _pos: f"{x:g}")
    if nz.size < a.size or a.min() < 0:
        ax.set_yscale("symlog", linthresh=lo, linscale=0.6)
        decades = 10.0 ** np.arange(np.ceil(np.log10(lo)), np.floor(np.log10(hi)) + 1)
        ticks = [0.0, *decades] if a.min() >= 0 else [*(-decades[::-1]), 0.0, *decades]
        ax.yaxis.set_major_locator(FixedLocator(ticks))
        ax.yaxis.set_major_formatter(fmt)
        ax.yaxis.set_minor_formatter(NullFormatter())
        return "symlog"
    ax.set_yscale("log")
    if hi / lo < 1.5:  # a (nearly) constant gain: a half-decade window around it
        lo, hi = lo / 1.8, hi * 1.8
    ax.set_ylim(lo / 1.25, hi * 1.25)
    if hi / lo < 3.0:  # under half a decade: a few plain ticks
        ticks = [x for x in MaxNLocator(2, steps=(1, 2, 2.5, 5, 10)).tick_values(lo, hi) if x > 0]
        ax.yaxis.set_major_locator(FixedLocator(ticks))
    else:
        subs = (1.0, 2.0, 5.0) if hi / lo < 30.0 else (1.0,)
        ax.yaxis.set_major_locator(LogLocator(base=10.0, subs=subs))
    ax.yaxis.set_major_formatter(fmt)
    ax.yaxis.set_minor_formatter(NullFormatter())
    return "log"


def render_history(
    t_s: Sequence[float] | np.ndarray,
    omega_rpm: Sequence[float] | np.ndarray,
    setpoint_rpm: Sequence[float] | np.ndarray,
    voltage_v: Sequence[float] | np.ndarray,
    gains: Sequence[Sequence[float]] | np.ndarray,
    gains_t_s: Sequence[float] | np.ndarray,
    size_px: tuple[int, int] = (640, 480),
    voltage_limit_v: float | None = None,
) -> np.ndarray:
    """An (H, W, 3) uint8 image of the traces (matplotlib's Agg backend, imported lazily).

    ``t_s``, ``omega_rpm``, ``setpoint_rpm`` (in force from that time on) and ``voltage_v`` are samples.
    ``gains_t_s``, ``gains`` are a step series (``gain_steps``): row k is in force from ``gains_t_s[k]``
    to ``gains_t_s[k + 1]``, drawn with ``step(where="post")``. ``voltage_limit_v``: the supply limit,
    if any (marked, and kept in view when the voltage reaches it).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = size_px
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(voltage_v, dtype=float)
    fig = Figure(figsize=(w / 100, h / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    axes = fig.subplots(5, 1, sharex=True, gridspec_kw={"height_ratios": (2.2, 1.5, 1, 1, 1)})
    ax1, ax2 = axes[0], axes[1]
    ax1.plot(t, omega_rpm, label="speed", lw=1)
    ax1.step(t, setpoint_rpm, where="post", ls="--", color="k", lw=0.8, label="set-point")
    ax1.set_ylabel("speed (rpm)", fontsize=7)
    ax1.legend(loc="lower right", fontsize=6)
    sp = np.asarray(setpoint_rpm, dtype=float)
    w_rpm = np.asarray(omega_rpm, dtype=float)
    if t.size:
        lo, hi = operating_range(np.append(sp, w_rpm[:1]), [w_rpm])
        ax1.set_ylim(lo, hi)
        note(ax1, clip_note([(t, w_rpm)], lo, hi, unit="rpm", what="speed leaves the axis", tol=0.0), 6)
    ax2.plot(t, v, color="tab:red", lw=1)
    ax2.set_ylabel("voltage (V)", fontsize=7)
    if t.size:
        voltage_axis(ax2, [(t, v)], fontsize=6, limit_v=voltage_limit_v)
    tg = np.asarray(gains_t_s, dtype=float).reshape(-1)
    g = np.asarray(gains, dtype=float).reshape(-1, 3)
    for k, (name, color) in enumerate(zip(GAIN_LABELS, ("tab:blue", "tab:orange", "tab:green"), strict=True)):
        ax = axes[2 + k]
        if tg.size:
            ax.step(tg, g[:, k], where="post", color=color, lw=1)
            gain_scale(ax, g[:, k], min_ratio=1.0)
        ax.set_ylabel(name, fontsize=6)
    for ax in axes:
        ax.tick_params(which="both", labelsize=6)
    axes[-1].set_xlabel("time (s)", fontsize=7)
    fig.tight_layout(h_pad=0.3)
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return img
