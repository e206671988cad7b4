"""``dcmotor reproduce``: the paper's three trials, our Table 1 beside the paper's, figures, a report.

For now (core simulator only) the controller is one documented fixed gain set; the GA oracle, the LSTM, the
ANN and the RL baselines join as their issues land.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

from dcmotor_env import Scenario, SimResult, simulate
from dcmotor_env._io import atomic_write, atomic_write_text
from experiments.records import record, write_records

#: A short GA (pop 50 x 50 generations, eq. 21 with unit weights) on Trial 1 in the paper preset found about
#: these gains (physics-notes.md): rise 8.7 ms, settling 16.7 ms, no overshoot. Used for every trial.
FIXED_GAINS = (2.05, 10.0, 0.009)

#: The paper's Table 1 (LSTM), for side-by-side comparison.
PAPER_TABLE1: dict[str, tuple[float, float, float]] = {
    "rise_time_s": (0.0121, 0.0102, 0.0053),
    "settling_time_s": (0.0294, 0.0281, 0.0152),
    "down_time_s": (math.inf, math.inf, 0.0278),
    "overshoot_pct": (-0.7775, -0.7642, 5.8948),
    "steady_state_error_rpm": (12.243, 15.7683, 15.2244),
    "peak_time_s": (0.2461, 0.2724, 0.1493),
    "damping_ratio": (0.8397, 0.8405, 0.7063),
    "natural_frequency_rad_s": (23.5038, 21.2879, 190.6406),
}
LABELS = {
    "rise_time_s": "Rise time (s)",
    "settling_time_s": "Settling time (s)",
    "down_time_s": "Down time (s)",
    "overshoot_pct": "Overshoot (%)",
    "steady_state_error_rpm": "Steady-state error (rpm)",
    "peak_time_s": "Peak time (s)",
    "damping_ratio": "Damping ratio",
    "natural_frequency_rad_s": "Natural frequency (rad/s)",
}


def fmt(x: float) -> str:
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return f"{x:.4g}"


def table1(results: dict[str, dict[str, Any]], controller: str) -> str:
    head = (
        "| metric | " + " | ".join(f"Trial {k} ({controller}) | Trial {k} (paper)" for k in (1, 2, 3)) + " |"
    )
    sep = "|---|" + "---|---|" * 3
    rows = [head, sep]
    for key, label in LABELS.items():
        cells = []
        for k in range(3):
            cells += [fmt(results[f"trial{k + 1}"][key]), fmt(PAPER_TABLE1[key][k])]
        rows.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def figure(path: Path, name: str, r: SimResult) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    a1.plot(r.t_s, r.omega_rpm, label="speed")
    a1.plot(r.t_s, r.setpoint_rpm, "--", label="set-point")
    a1.set_ylabel("speed (rpm)")
    a1.legend(loc="lower right")
    a1.set_title(f"{name}: fixed PID {FIXED_GAINS}")
    a2.plot(r.t_s, r.voltage_v, color="tab:red")
    a2.set_ylabel("voltage (V)")
    a2.set_xlabel("time (s)")
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, dpi=90, format="png"))
    plt.close(fig)


def run(out: str | Path = "results", preset: str = "paper") -> list[dict]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    recs, summary = [], {}
    for k in (1, 2, 3):
        sc = Scenario.trial(k)
        r = simulate(sc, FIXED_GAINS, preset=preset)
        recs.append(record("fixed", sc.to_dict(), r.metrics, r.objective))
        summary[f"trial{k}"] = r.metrics
        figure(out / f"trial{k}_fixed.png", f"Trial {k}", r)
    write_records(out / "results.json", recs)
    md = [
        "# dcmotor-pid reproduction",
        "",
        f"Preset `{preset}`; controller `fixed` = constant gains (Kp, Ki, Kd) = {FIXED_GAINS}.",
        "Metrics: the paper's definitions (paper-summary.md); Trial 3 is the mean over its five set-point",
        "segments. Objective: eq. 21 with unit weights.",
        "",
        table1(summary, "fixed"),
        "",
        "| trial | objective (eq. 21) |",
        "|---|---|",
        *[f"| {rec['scenario'].get('name')} | {rec['objective']:.4g} |" for rec in recs],
        "",
        *[f"![Trial {k}](trial{k}_fixed.png)" for k in (1, 2, 3)],
        "",
    ]
    atomic_write_text(out / "report.md", "\n".join(md))
    print("\n".join(md[:-5]))
    print(
        f"\nwrote {out / 'results.json'}, {out / 'report.md'} and figures in {time.perf_counter() - t0:.1f} s"
    )
    return recs


__all__ = ["FIXED_GAINS", "PAPER_TABLE1", "run"]
