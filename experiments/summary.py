"""Summaries of run records that show the distribution, not only its middle (docs/metrics.md,
"Comparing controllers").

The eq.-21 objective is bimodal on this task (upward steps J ~ 0.01, downward J ~ 1-2), so a median hides
100x failures. With a reference objective per scenario (the GA oracle, or a scenario file's
``reference_objective``) each controller gets: median and IQR of J, the geometric mean of J / J_ref, the
share of scenarios within 1.1x of J_ref, the worst ratio and its scenario, overall and per kind
(``up``, ``down``, ``profile``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from dcmotor_env.evaluation import Run, by_controller, scenario_kind
from dcmotor_env.metrics import RATIO_FLOOR

KINDS = ("up", "down", "profile")
WITHIN = 1.1
#: J below this counts as this in a ratio (``dcmotor_env.metrics.RATIO_FLOOR``, 1e-3): J = 0 is possible
#: (a response that starts and stays on its set-point), and a step that starts inside the 2 % band scores
#: ~1e-6 by doing nothing; below the floor eq. 21 no longer tells controllers apart
J_FLOOR = RATIO_FLOOR


def ratios(j: Sequence[float] | np.ndarray, j_ref: Sequence[float] | np.ndarray) -> np.ndarray:
    """``J / J_ref`` per scenario, both floored at ``J_FLOOR`` (0 / 0 is 1, not NaN or 0). Both are 1-D
    of one length (numpy would broadcast one J_ref over every J) and never NaN or negative."""
    a, b = np.asarray(j, dtype=np.float64), np.asarray(j_ref, dtype=np.float64)
    if a.ndim != 1 or a.shape != b.shape:
        raise ValueError(
            f"ratios: J of shape {a.shape} and J_ref of shape {b.shape}: must be 1-D, one per scenario"
        )
    for name, x in (("J", a), ("J_ref", b)):
        if np.any(np.isnan(x)) or np.any(x < 0):
            raise ValueError(f"ratios: {name} holds NaN or a negative objective (eq. 21 is >= 0)")
    return np.maximum(a, J_FLOOR) / np.maximum(b, J_FLOOR)


def geomean(x: Sequence[float] | np.ndarray) -> float:
    """Geometric mean of positive numbers: a 2x change of a small J weighs as much as of a large one."""
    return float(np.exp(np.mean(np.log(np.asarray(x, dtype=np.float64)))))


def quartiles(x: Sequence[float] | np.ndarray) -> tuple[float, float, float]:
    """(median, q1, q3); with infinite entries (never settled) take order statistics (no inf - inf)."""
    a = np.asarray(x, dtype=float)
    a = np.where(np.isnan(a), np.inf, a)
    q = np.array([25.0, 50.0, 75.0])
    p = np.percentile(a, q) if np.all(np.isfinite(a)) else np.percentile(a, q, method="nearest")
    q1, med, q3 = (float(v) for v in p)
    return med, q1, q3


def md_cell(text: str, code: bool = False) -> str:
    """``text`` as one Markdown table cell (``code``: inside backticks, where only ``\\|`` is read as an
    escape): a ``|`` in a scenario's name split the row into columns."""
    t = " ".join(str(text).split())
    return t.replace("|", "\\|") if code else t.replace("\\", "\\\\").replace("|", "\\|")


def describe(sc_dict: Mapping[str, Any], index: int) -> str:
    """A short name of a scenario for tables: ``#i name`` or ``#i w0->sp rpm, TL N m``."""
    if sc_dict.get("name"):
        return f"#{index} {sc_dict['name']}"
    sp = sc_dict["setpoint_rpm"]
    tl = sc_dict["load_torque_nm"]
    sp_s = f"{sp:.0f}" if isinstance(sp, (int, float)) else "profile"
    tl_s = f"{tl:.2f}" if isinstance(tl, (int, float)) else "profile"
    return f"#{index} {sc_dict['omega0_rpm']:.0f}->{sp_s} rpm, {tl_s} N m"


def ratio_stats(j: np.ndarray, j_ref: np.ndarray, names: Sequence[str]) -> dict[str, Any]:
    """Summary of one controller's objectives ``j`` against ``j_ref`` (same scenario order)."""
    med, q1, q3 = quartiles(j)
    out: dict[str, Any] = {"n": int(j.size), "median": med, "q1": q1, "q3": q3}
    if j_ref.size:
        r = ratios(j, j_ref)
        w = int(np.argmax(r))
        out |= {
            "geomean_ratio": geomean(r),
            "median_ratio": float(np.median(r)),
            "within_1.1": float(np.mean(r <= WITHIN)),
            "worst_ratio": float(r[w]),
            "worst_scenario": names[w],
        }
    return out


def summarize(
    runs: Sequence[Run], reference: Sequence[float] | np.ndarray | None
) -> dict[str, dict[str, dict[str, Any]]]:
    """``{label: {"all" | kind: stats}}``; ``reference`` is J_ref per scenario (the runs' scenario order)."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for label, rs in by_controller(runs).items():
        j = np.array([r.objective for r in rs])
        ref = np.asarray(reference, dtype=float) if reference is not None else np.zeros(0)
        if ref.size and ref.size != j.size:
            raise ValueError(f"reference has {ref.size} objectives for {j.size} scenarios of {label!r}")
        names = [describe(r.scenario.to_dict(), i) for i, r in enumerate(rs)]
        kinds = np.array([scenario_kind(r.scenario) for r in rs])
        res = {"all": ratio_stats(j, ref, names)}
        for k in KINDS:
            m = kinds == k
            if m.any():
                sub = [n for n, keep in zip(names, m, strict=True) if keep]
                res[k] = ratio_stats(j[m], ref[m] if ref.size else ref, sub)
        res["all"]["diverged"] = int(sum(r.diverged for r in rs))
        res["all"]["settled"] = float(np.mean([math.isfinite(r.metrics["settling_time_s"]) for r in rs]))
        out[label] = res
    return out


def _g(x: float) -> str:
    return "inf" if isinstance(x, float) and math.isinf(x) else f"{x:.3g}"


def terminal_table(summary: Mapping[str, Mapping[str, Mapping[str, Any]]], ref_name: str | None) -> str:
    """The summary that fits in 100 columns (the long tables are in report.md)."""
    has_ref = any("geomean_ratio" in s["all"] for s in summary.values())
    head = f"{'controller':<22} {'runs':>5} {'median J':>9} {'div':>4}"
    if has_ref:
        head += f" {'gmean J/ref':>11} {'<=1.1x':>6} {'up':>8} {'down':>8} {'prof':>8} {'worst':>8}"
    lines = [head, "-" * len(head)]
    for label, s in summary.items():
        a = s["all"]
        row = f"{label[:22]:<22} {a['n']:>5} {_g(a['median']):>9} {a['diverged']:>4}"
        if "geomean_ratio" in a:
            kinds = [_g(s[k]["geomean_ratio"]) if k in s else "-" for k in KINDS]
            row += (
                f" {_g(a['geomean_ratio']):>11} {a['within_1.1']:>6.0%} {kinds[0]:>8} {kinds[1]:>8}"
                f" {kinds[2]:>8} {_g(a['worst_ratio']):>8}"
            )
        lines.append(row)
    if has_ref:
        lines.append(f"J/ref: J / J of {ref_name}"[:100])
        lines.append("up/down/prof: geometric mean of J/ref per kind; worst: the largest J/ref")
    return "\n".join(lines)


def markdown_tables(summary: Mapping[str, Mapping[str, Mapping[str, Any]]], ref_name: str | None) -> str:
    """Per controller and kind: median [IQR], geometric mean of J/J_ref, share within 1.1x, worst."""
    has_ref = any("geomean_ratio" in s["all"] for s in summary.values())
    cols = ["controller", "kind", "runs", "J median [IQR]"]
    if has_ref:
        cols += ["geomean J/J_ref", f"within {WITHIN}x", "median J/J_ref", "worst J/J_ref (scenario)"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for label, s in summary.items():
        for kind in ("all", *KINDS):
            if kind not in s:
                continue
            st = s[kind]
            cells = [
                f"`{md_cell(label, code=True)}`",
                kind,
                str(st["n"]),
                f"{_g(st['median'])} [{_g(st['q1'])}, {_g(st['q3'])}]",
            ]
            if "geomean_ratio" in st:
                cells += [
                    _g(st["geomean_ratio"]),
                    f"{st['within_1.1']:.0%}",
                    _g(st["median_ratio"]),
                    f"{_g(st['worst_ratio'])} ({md_cell(st['worst_scenario'])})",
                ]
            elif has_ref:
                cells += ["-"] * 4
            lines.append("| " + " | ".join(cells) + " |")
    note = (
        f"J_ref: {ref_name}'s objective on the same scenario (ratios below 1 beat it)."
        if has_ref
        else "No reference in this run (add `ga-oracle`, or a scenario file with `reference_objective`)."
    )
    return note + "\n\n" + "\n".join(lines)


def run_peak(metrics: Mapping[str, Any], key: str) -> float:
    """A run's peak ``key`` (``peak_voltage_v``, ``peak_current_a``): the largest over its set-point
    segments (a profile's own metrics hold their mean)."""
    segs = metrics.get("segments")
    return max(float(x[key]) for x in segs) if segs else float(metrics[key])


def drive_table(runs: Sequence[Run]) -> str:
    """What each controller's results cost: peak |V| and |I| over each run (median and maximum over the
    runs), and the share of runs beyond the realistic drive's supply and current limit."""
    from dcmotor_env.params import get_preset

    drive = get_preset("realistic")
    vmax, imax = float(drive.voltage_limit_v or math.inf), float(drive.current_limit_a or math.inf)
    lines = [
        f"| controller | runs | peak V median | peak V max | peak A median | peak A max | beyond {vmax:g} V"
        f" | beyond {imax:g} A |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, rs in by_controller(runs).items():
        v = np.array([run_peak(r.metrics, "peak_voltage_v") for r in rs])
        i = np.array([run_peak(r.metrics, "peak_current_a") for r in rs])
        over_v = float(np.mean(v > vmax * (1 + 1e-9)))  # a drive at its limit is not beyond it
        over_i = float(np.mean(i > imax * (1 + 1e-9)))
        lines.append(
            f"| `{md_cell(label, code=True)}` | {len(rs)} | {_g(float(np.median(v)))} | {_g(float(v.max()))}"
            f" | {_g(float(np.median(i)))} | {_g(float(i.max()))} | {over_v:.0%} | {over_i:.0%} |"
        )
    note = (
        f"Peaks over each run, against the realistic drive's {vmax:g} V supply and {imax:g} A current limit"
        " (`--preset realistic`): the paper preset has neither, so a result that needs more is not one a"
        " real drive can give."
    )
    return note + "\n\n" + "\n".join(lines)


def metric_table(runs: Sequence[Run], keys: Sequence[str]) -> str:
    """Median [IQR] of each metric per controller, one row per metric (long; for report.md)."""
    groups = by_controller(runs)
    lines = [
        "| metric | " + " | ".join(f"`{md_cell(n, code=True)}`" for n in groups) + " |",
        "|---|" + "---|" * len(groups),
    ]
    for k in keys:
        cells = []
        for rs in groups.values():
            med, q1, q3 = quartiles([float(r.metrics[k]) for r in rs])
            cells.append(f"{_g(med)} [{_g(q1)}, {_g(q3)}]")
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ratio_figures(j_label: np.ndarray, j_best: np.ndarray, up: np.ndarray) -> dict[str, Any]:
    """J_label / J_best over all conditions, upward (``up``) and downward ones: count, geometric mean,
    share within ``WITHIN``, the worst ratio and its condition."""
    r = j_label / j_best
    out: dict[str, Any] = {}
    for name, m in (("all", np.ones_like(up)), ("up", up), ("down", ~up)):
        if m.any():
            w = int(np.argmax(np.where(m, r, -np.inf)))
            out[name] = {
                "n": int(m.sum()),
                "geomean_ratio": geomean(r[m]),
                "within_1.10": float(np.mean(r[m] <= WITHIN)),
                "worst_ratio": float(r[w]),
                "worst_condition": w,
            }
    return out
