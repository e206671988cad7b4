"""Figures for controllers compared on a scenario, and Dolan & Moré performance profiles.

``scenario_figure`` re-simulates each controller from the gains it applied every 0.01 s (the same kernel,
so the same trajectory, now seen every 1e-4 s) and draws what a controls reader checks: the speed against
the set-point over the whole run, a zoom on the transient after every set-point change, the voltage (its
axis robust to derivative kicks), the load torque, and the three gains as the steps they were. A note under
the title says what the legend's J (eq. 21) rewards (``objective_note``): the lowest J need not be the
response that looks best (on Trial 3 the GA oracle's has the slowest rise).

Figures are drawn on matplotlib's Agg canvas (no pyplot, no global backend change) and written
atomically (``dcmotor_env.files.atomic_write``).

``performance_profile`` (Dolan & Moré, *Benchmarking optimization software with performance profiles*,
Math. Program. 91, 2002) summarises many scenarios at once: rho_c(tau) is the share of scenarios on
which controller c's objective is within a factor tau of the best controller's.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from dcmotor_env import render as rd
from dcmotor_env.files import atomic_write
from dcmotor_env.metrics import (
    DIVERGENCE_PENALTY,
    RISE_BAND,
    SETTLE_BAND,
    UNDEFINED_TERM_PENALTY,
    check_weights,
)
from dcmotor_env.params import PlantConfig, get_preset
from dcmotor_env.scenario import Scenario
from dcmotor_env.simulate import SimResult, simulate_overview

#: Length of each transient zoom after a set-point change.
ZOOM_S = 0.06
#: Minimum number of points of the performance-profile grid.
PROFILE_POINTS = 200

_PathLike = str | os.PathLike[str]


# -- scenario figure ----------------------------------------------------------------------------------
@dataclass
class _Run:
    label: str
    color: str
    sim: SimResult
    applied: np.ndarray  # (n_applied, 3) gains the controller applied
    diverged: bool
    t_div_s: float | None  # time of the last finite state of a diverged run
    omega_rpm: np.ndarray  # NaN after divergence
    voltage_v: np.ndarray  # NaN after divergence

    @property
    def name(self) -> str:
        if self.diverged:
            return f"{self.label} (diverged at t = {self.t_div_s:.4g} s)"
        n_steps = self.sim.gains.shape[0]
        end = ""
        if self.applied.shape[0] < n_steps:
            end = f", gains held from t = {self.applied.shape[0] * 0.01:.4g} s"
        return f"{self.label} (J = {self.sim.objective:.3g}{end})"


def _check_schedule(label: str, g: Any, n_steps: int) -> np.ndarray:
    a = np.asarray(g, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or not 1 <= a.shape[0] <= n_steps:
        raise ValueError(
            f"schedule {label!r} has shape {a.shape}: must be (n_applied, 3) with 1 <= n_applied <= {n_steps}"
        )
    if not np.isfinite(a).all():
        raise ValueError(f"schedule {label!r}: gains must be finite")
    return a


def _frozen_from(r: SimResult) -> int:
    """Index of the last real sample of a diverged run (the kernel freezes the motor at its last finite
    state, so every later sample repeats it)."""
    w, v, i = r.omega_rpm, r.voltage_v, r.current_a
    same = (w[1:] == w[:-1]) & (v[1:] == v[:-1]) & (i[1:] == i[:-1])
    moving = np.flatnonzero(~same)
    return int(moving[-1] + 1) if moving.size else 0


def _runs(scenario: Scenario, plant: PlantConfig, schedules: Mapping[str, np.ndarray]) -> list[_Run]:
    if len(schedules) == 0:
        raise ValueError("schedules is empty: give at least one controller's gains")
    n = scenario.grid(plant)[0]
    runs = []
    for k, (label, g) in enumerate(schedules.items()):
        applied = _check_schedule(label, g, n)
        full = np.concatenate([applied, np.repeat(applied[-1:], n - applied.shape[0], axis=0)])
        # a long run's trace as the figure draws it (its extremes and the zooms), not 36 million samples
        sim = simulate_overview(scenario, full, plant, [(a, b) for a, b, _, _ in _segments(scenario)])
        w, v = sim.omega_rpm.copy(), sim.voltage_v.copy()
        t_div = None
        if sim.diverged:
            k0 = _frozen_from(sim)
            t_div = float(sim.t_s[k0])
            w[k0 + 1 :] = np.nan
            v[k0 + 1 :] = np.nan
        runs.append(_Run(str(label), f"C{k % 10}", sim, applied, bool(sim.diverged), t_div, w, v))
    return runs


def _fmt_list(values: Sequence[float], fmt: str) -> str:
    return ", ".join(format(x, fmt) for x in values)


def _plant_desc(plant: PlantConfig) -> str:
    extra = []
    if plant.voltage_limit_v is not None:
        extra.append(f"±{plant.voltage_limit_v:g} V supply")
    if plant.anti_windup:
        extra.append("anti-windup")
    if plant.derivative_filter_tau_s > 0:
        extra.append(f"D filter τ = {plant.derivative_filter_tau_s:g} s")
    if plant.speed_noise_std_rpm > 0:
        extra.append(f"speed noise σ = {plant.speed_noise_std_rpm:g} rpm")
    return f"{plant.name} preset" + (f" ({', '.join(extra)})" if extra else "")


def condition_text(scenario: Scenario, plant: PlantConfig) -> str:
    """The condition in words: initial speed -> set-point(s), load(s), duration, preset."""
    sp, tl = scenario.setpoint_profile, scenario.load_profile
    if len(sp) == 1:
        s_sp = f"ω0 = {scenario.omega0_rpm:g} rpm → {sp[0][1]:g} rpm"
    else:
        s_sp = (
            f"ω0 = {scenario.omega0_rpm:g} rpm → {_fmt_list([v for _, v in sp], 'g')} rpm "
            f"(at t = {_fmt_list([t for t, _ in sp], 'g')} s)"
        )
    if len(tl) == 1:
        s_tl = f"load {tl[0][1]:.3g} N m"
    else:
        at = _fmt_list([t for t, _ in tl], "g")
        s_tl = f"loads {_fmt_list([v for _, v in tl], '.3g')} N m (at t = {at} s)"
    tail = f"{scenario.duration_s:g} s; {_plant_desc(plant)}"
    if len(s_sp) + len(s_tl) + len(tail) < 110:
        return f"{s_sp}; {s_tl}; {tail}"
    return f"{s_sp}\n{s_tl}; {tail}"


def objective_note(
    plant: PlantConfig, n_segments: int = 1, weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0)
) -> str:
    """What J (eq. 21, ``metrics.objective``) rewards, in words a figure can carry: its terms and units as
    computed for ``plant`` (the last sample's error, or the window mean when it has ``ess_window_s``) and
    with ``weights``, and what those units make it favour."""
    w = check_weights(weights)
    tau = plant.ess_window_s
    error = (
        f"|speed error| exponentially weighted to the segment's end, τ = {tau:g} s [rpm]"
        if tau > 0
        else "|speed error at the last sample| [rpm]"
    )
    names = ("rise time [s]", "settling time [s]", "|overshoot| [% of the set-point]", error)
    terms = " + ".join(("" if x == 1 else f"{x:g} x ") + n for x, n in zip(w, names, strict=True) if x)
    mean = f", the mean over the {n_segments} set-point segments" if n_segments > 1 else ""
    lines = [f"What J rewards: J (eq. 21, lower is better) = {terms or '0'}{mean}."]
    if w[0] > 0 and w[2] > 0:  # the units are what surprises: a % against seconds
        lines.append(
            f"So 1 % of overshoot costs as much as {w[2] / w[0]:g} s of rise time: J favours no overshoot and"
            " no final error over a fast rise."
        )
    lines.append(
        f"Rise: first sample within {RISE_BAND * 100:g} % of the set-point; settling: within"
        f" {SETTLE_BAND * 100:g} % from"
        " then on; an undershoot after the rise costs only settling time. Never rose or settled:"
        f" {UNDEFINED_TERM_PENALTY:g} per term; diverged: {DIVERGENCE_PENALTY:g}."
    )
    return "\n".join(lines)


def _segments(scenario: Scenario) -> list[tuple[float, float, float, float]]:
    """(start, end of the zoom, level before, level after) for every set-point segment."""
    sp = scenario.setpoint_profile
    out = []
    for k, (t0, level) in enumerate(sp):
        t_next = sp[k + 1][0] if k + 1 < len(sp) else scenario.duration_s
        before = scenario.omega0_rpm if k == 0 else sp[k - 1][1]
        out.append((t0, min(t0 + ZOOM_S, t_next), before, level))
    return out


def _window(r: _Run, a: float, b: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = r.sim.t_s
    # the sample at t = a is the state after the substep that ended at a (before the change's first
    # substep): include it so that the zoom starts from the inherited state
    m = (t >= a - 1e-9) & (t <= b + 1e-9)
    return t[m], r.omega_rpm[m], r.voltage_v[m]


def scenario_figure(
    path: _PathLike,
    scenario: Scenario,
    plant: PlantConfig | str,
    schedules: Mapping[str, np.ndarray],
    title: str | None = None,
) -> Figure:
    """Write a PNG comparing controllers on ``scenario`` under ``plant``; returns its figure.

    ``schedules`` maps a controller label to the (n_applied, 3) gains (Kp, Ki, Kd) it applied every 0.01 s
    control step; gains row k applies over [0.01 k, 0.01 (k + 1)) s. A run that diverged has
    n_applied < ``scenario.n_steps``: its last gains are held for the re-simulation, and it is marked
    "(diverged)" and drawn up to its divergence only. Panels, whole run: speed and set-point (axes limited
    to the operating range), the load torque, the voltage (limited to a spike-robust range; what is clipped
    is stated with its peak), Kp, Ki and Kd as steps (log axes when they span a decade). Then for every
    set-point segment the first ``ZOOM_S`` s after its change, every 1e-4 s: speed, and the voltage on a
    symmetric-log axis (linear over the whole-run panel's range, logarithmic beyond, so kicks are shown
    whole). The legend gives each run's eq.-21 objective J, and a note under the title what J rewards
    (``objective_note``).
    """
    pc = get_preset(plant)
    runs = _runs(scenario, pc, schedules)
    segs = _segments(scenario)
    n_seg = len(segs)
    ok = [r for r in runs if not r.diverged] or runs
    dur = scenario.duration_s

    fig = Figure(figsize=(11.0, 15.5), dpi=90)
    outer = fig.add_gridspec(2, 1, height_ratios=(9.6, 4.0), hspace=0.13)
    top_gs = outer[0].subgridspec(6, 1, height_ratios=(3.0, 0.9, 1.9, 1.3, 1.3, 1.3), hspace=0.22)
    zoom_gs = outer[1].subgridspec(2, n_seg, height_ratios=(1.15, 1.0), hspace=0.08, wspace=0.32)
    ax_w = fig.add_subplot(top_gs[0])
    ax_l = fig.add_subplot(top_gs[1], sharex=ax_w)
    ax_v = fig.add_subplot(top_gs[2], sharex=ax_w)
    ax_g = [fig.add_subplot(top_gs[3 + j], sharex=ax_w) for j in range(3)]
    full_axes = [ax_w, ax_l, ax_v, *ax_g]

    def style(r: _Run) -> dict[str, Any]:  # a diverged run is drawn lighter, under the others
        return (
            {"color": r.color, "alpha": 0.55, "zorder": 1} if r.diverged else {"color": r.color, "zorder": 2}
        )

    # speed and set-point, whole run
    for r in runs:
        ax_w.plot(r.sim.t_s, r.omega_rpm, lw=1.1, label=r.name, **style(r))
    sp_t = [t for t, _ in scenario.setpoint_profile] + [dur]
    sp_v = [v for _, v in scenario.setpoint_profile]
    ax_w.stairs(sp_v, sp_t, color="k", ls="--", lw=0.9, label="set-point", baseline=None, zorder=3)
    levels = [scenario.omega0_rpm, *sp_v]
    lo, hi = rd.operating_range(levels, [r.omega_rpm for r in ok])
    ax_w.set_ylim(lo, hi)
    for r in runs:  # where each diverged run was last finite, at the edge of the axis if beyond it
        if r.diverged and r.t_div_s is not None:
            k = int(np.searchsorted(r.sim.t_s, r.t_div_s))
            y = float(np.clip(r.omega_rpm[k], lo, hi))
            ax_w.plot([r.t_div_s], [y], "X", color=r.color, ms=8, clip_on=False, zorder=4)
    leaves = rd.clip_note(
        [(r.sim.t_s, r.omega_rpm) for r in ok], lo, hi, unit="rpm", what="speed leaves the axis", tol=0.0
    )
    rd.note(ax_w, leaves, 7.5)
    ax_w.set_ylabel("speed (rpm)")

    # load torque
    tl_t = [t for t, _ in scenario.load_profile] + [dur]
    tl_v = [v for _, v in scenario.load_profile]
    ax_l.stairs(tl_v, tl_t, color="0.3", lw=1.3, baseline=None)
    l_lo, l_hi = min(0.0, min(tl_v)), max(0.0, max(tl_v))
    l_span = max(l_hi - l_lo, 0.05)
    ax_l.set_ylim(l_lo - 0.05 * l_span, l_hi + 0.45 * l_span)
    if len(tl_v) <= 12:
        for a, b, val in zip(tl_t[:-1], tl_t[1:], tl_v, strict=True):
            ax_l.text(
                0.5 * (a + b), val, f"{val:.3g} N m", ha="center", va="bottom", fontsize=7.5, color="0.3"
            )
    ax_l.set_ylabel("load\n(N m)")

    # voltage, whole run
    for r in runs:
        ax_v.plot(r.sim.t_s, r.voltage_v, lw=0.8, **style(r))
    v_lim = pc.voltage_limit_v
    v_lo, v_hi = rd.voltage_axis(
        ax_v,
        [(r.sim.t_s, r.voltage_v) for r in ok],
        q=0.5,
        fontsize=7.5,
        limit_v=v_lim,
        what="clipped (kicks and fast transients, see the zooms)",
    )
    ax_v.set_ylabel("voltage (V)")

    # gains as the steps they were, each from the time it was applied
    for j, ax in enumerate(ax_g):
        for r in runs:
            t_app = np.arange(r.applied.shape[0]) * pc.control_dt_s
            tg, g = rd.gain_steps(t_app, r.applied, r.applied.shape[0] * pc.control_dt_s, rd.OVERVIEW_ROWS)
            ax.step(tg, g[:, j], where="post", lw=1.0, **style(r))
            if r.diverged and r.t_div_s is not None:
                k = min(int(r.t_div_s / pc.control_dt_s), r.applied.shape[0] - 1)
                ax.plot([r.t_div_s], [r.applied[k, j]], "X", color=r.color, ms=7, clip_on=False, zorder=4)
        rd.gain_scale(ax, [r.applied[:, j] for r in runs])
        ax.set_ylabel(rd.GAIN_LABELS[j].replace(" [", "\n["))
    for ax in full_axes:
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize=8, labelbottom=ax is ax_g[-1])
    ax_w.set_xlim(0.0, dur)
    ax_g[-1].set_xlabel("time (s)")

    # transient zooms, one per set-point segment
    lin_v0 = lin_v = max(abs(v_lo), abs(v_hi), 1.0)
    for c, (a, b, before, after) in enumerate(segs):
        axz = fig.add_subplot(zoom_gs[0, c])
        axv = fig.add_subplot(zoom_gs[1, c], sharex=axz)
        for r in runs:
            t, w, v = _window(r, a, b)
            axz.plot((t - a) * 1e3, w, lw=1.1, **style(r))
            axv.plot((t - a) * 1e3, v, lw=0.9, **style(r))
        axz.axhline(after, color="k", ls="--", lw=0.9, zorder=3)
        win = [_window(r, a, b) for r in ok]
        z_lo, z_hi = rd.operating_range([before, after], [w for _, w, _ in win], reach=0.6, min_span=20.0)
        axz.set_ylim(z_lo, z_hi)
        if v_lim is None:  # no supply limit: kicks of kilovolts, shown whole on a symlog axis
            vs = np.concatenate([v[np.isfinite(v)] for _, _, v in win] + [np.zeros(1)])
            lin_v = rd.symlog_voltage_axis(axv, lin_v0, float(vs.min()), float(vs.max()))
        else:  # the supply bounds the voltage: a linear axis holds all of it
            rd.voltage_axis(axv, [(t, v) for t, _, v in win], limit_v=v_lim, fontsize=6.5)
        when = "t = 0" if a == 0 else f"t = {a:g} s"
        axz.set_title(f"{when}: {before:g} → {after:g} rpm", fontsize=8.5, loc="left")
        axz.set_xlim(0.0, (b - a) * 1e3)
        axv.set_xlabel("ms after the change" if n_seg > 1 else "ms after the step", fontsize=8)
        axz.tick_params(labelbottom=False, labelsize=7.5)
        axv.tick_params(labelsize=7.5)
        for ax in (axz, axv):
            ax.grid(True, alpha=0.3)
        if c == 0:
            axz.set_ylabel("speed (rpm)\nevery 1e-4 s", fontsize=8.5)
            v_lab = "voltage (V)" if v_lim is not None else f"voltage (V)\nlog beyond ±{lin_v:.3g}"
            axv.set_ylabel(v_lab, fontsize=8.5)

    head = condition_text(scenario, pc)
    lines = head.count("\n") + 1 + (0 if title is None else 1)
    fig.suptitle(head if title is None else f"{title}\n{head}", fontsize=10.5, y=0.995)
    # under the title: the best J is not the best-looking response, and the legend gives only J
    note = objective_note(pc, n_seg, runs[0].sim.weights)
    y_note = 0.995 - 0.0125 * lines - 0.004
    fig.text(
        0.5,
        y_note,
        note,
        ha="center",
        va="top",
        fontsize=7.5,
        color="0.15",
        bbox={"boxstyle": "round,pad=0.35", "fc": "0.96", "ec": "0.65", "lw": 0.6},
    )
    handles, labels = ax_w.get_legend_handles_labels()
    y_leg = y_note - 0.0085 * (note.count("\n") + 1) - 0.009
    fig.legend(
        handles,
        labels,
        loc="upper center",
        ncol=min(3, len(labels)),
        fontsize=8,
        frameon=False,
        bbox_to_anchor=(0.5, y_leg),
    )
    rows = -(-len(labels) // 3)
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.035, top=y_leg - 0.012 * rows - 0.012)
    _save(fig, path)
    return fig


def _save(fig: Figure, path: _PathLike) -> None:
    FigureCanvasAgg(fig)  # the Agg canvas, without touching pyplot or the global backend
    atomic_write(path, lambda f: fig.savefig(f, format="png"))


# -- performance profiles -----------------------------------------------------------------------------
def performance_profile(
    objectives: Mapping[str, Sequence[float]],
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Dolan & Moré (2002) performance profile of controllers over the same scenarios.

    ``objectives[c][s]`` is controller c's objective J (lower is better) on scenario s. With
    r[c, s] = J[c, s] / min_c J[c, s], returns ``taus``, a log-spaced grid from 1 to the largest ratio
    (2 when every ratio is 1) of at least ``PROFILE_POINTS`` points that also holds every ratio (so each
    jump of rho is on the grid), and for each controller rho(tau) = share of scenarios with r <= tau
    (non-decreasing, 1 at the last tau; rho(1) is the share of scenarios it is best on, ties counting for
    all the tied controllers). Raises ``ValueError`` for no controllers, no scenarios, controllers with
    different numbers of scenarios, or a J that is not finite and > 0.
    """
    if len(objectives) == 0:
        raise ValueError("objectives is empty: give at least one controller")
    rows = []
    n: int | None = None
    first = ""
    for name, vals in objectives.items():
        a = np.asarray(vals, dtype=float)
        if a.ndim != 1 or a.size == 0:
            raise ValueError(
                f"controller {name!r}: objectives must be a non-empty 1-D sequence, got {a.shape}"
            )
        if n is None:
            n, first = a.size, name
        elif a.size != n:
            raise ValueError(f"controller {name!r} has {a.size} scenarios but {first!r} has {n}")
        bad = ~(np.isfinite(a) & (a > 0))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise ValueError(f"controller {name!r}: J[{k}] = {a[k]!r} must be finite and > 0")
        rows.append(a)
    j = np.vstack(rows)
    r = j / j.min(axis=0)
    r_max = float(r.max())
    taus = np.unique(
        np.concatenate([np.geomspace(1.0, r_max if r_max > 1.0 else 2.0, PROFILE_POINTS), r.ravel()])
    )
    rho = {name: (r[c][None, :] <= taus[:, None]).mean(axis=1) for c, name in enumerate(objectives)}
    return taus, rho


def performance_profile_figure(
    path: _PathLike, objectives: Mapping[str, Sequence[float]], title: str
) -> None:
    """Write a PNG of the performance profile: rho(tau) per controller as steps, tau on a log axis."""
    taus, rho = performance_profile(objectives)
    n_s = len(next(iter(objectives.values())))
    fig = Figure(figsize=(7.5, 4.8), dpi=100)
    ax = fig.add_subplot()
    styles = ("-", "--", "-.", ":")
    order = sorted(rho, key=lambda c: -float(np.trapezoid(rho[c], np.log(taus))))  # best area first
    for k, name in enumerate(order):
        ax.step(
            taus,
            rho[name],
            where="post",
            lw=1.6,
            ls=styles[k % len(styles)],
            color=f"C{list(rho).index(name) % 10}",
            label=f"{name} (best on {rho[name][0]:.0%})",
            clip_on=False,
        )
    ax.set_xscale("log")
    ax.set_xlim(1.0, float(taus[-1]))
    ax.set_ylim(0.0, 1.0)
    ax.set_xlabel("tau: J within tau x the best controller's J")
    ax.set_ylabel("share of scenarios")
    ax.set_title(f"{title}\n({n_s} scenarios; higher and further left is better)", fontsize=10)
    ax.grid(True, which="major", alpha=0.35)
    ax.grid(True, which="minor", alpha=0.12)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    _save(fig, path)


# -- training curves ----------------------------------------------------------------------------------
def training_curve_figure(
    path: _PathLike,
    history: Sequence[Sequence[float]],
    title: str,
    selected: int | None = None,
    references: Mapping[str, float] | None = None,
    stat: str = "median",
) -> None:
    """Write a PNG of an evaluation objective against environment steps (``history``: (step, J) pairs,
    ``stat`` the statistic over the evaluation conditions),
    the selected model's step marked and constant references (e.g. fixed gains on the same conditions)
    as horizontal lines; log objective axis."""
    h = np.asarray(history, dtype=np.float64)
    if h.ndim != 2 or h.shape[1] != 2 or h.shape[0] == 0:
        raise ValueError(f"history of shape {h.shape}: must be (n >= 1, 2) pairs of (step, objective)")
    fig = Figure(figsize=(7.5, 4.2), dpi=100)
    ax = fig.add_subplot()
    ax.plot(h[:, 0], h[:, 1], "o-", ms=3, lw=1.4, color="C0", label=f"{stat} eq.-21 objective (evaluation)")
    if selected is not None:
        ax.axvline(selected, color="C3", ls=":", lw=1.2, label=f"selected model (step {selected:,})")
    for k, (name, val) in enumerate((references or {}).items()):
        ax.axhline(val, color=f"C{k + 1}", ls="--", lw=1.0, label=f"{name}: {val:.3g}")
    ax.set_yscale("log")
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"eq. 21 ({stat} over the evaluation conditions)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


__all__ = [
    "condition_text",
    "objective_note",
    "performance_profile",
    "performance_profile_figure",
    "scenario_figure",
    "training_curve_figure",
]
