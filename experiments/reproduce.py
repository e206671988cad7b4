"""``dcmotor reproduce``: the paper's three trials, our Table 1 beside the paper's, figures, a report.

Controllers: the documented fixed gains, the GA oracle (tuned on each trial), and the shipped LSTM and ANN
checkpoints; the RL baselines and the full benchmark harness join as their issues land.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dcmotor_env import Scenario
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


CONTROLLERS = ("fixed", "ga-oracle", "lstm", "ann", "ppo", "sac")


def rise_time_bound(scenario: Scenario, preset: str) -> float | None:
    """Rise time with the full supply voltage from t = 0 (no controller respecting the supply rises
    faster); None without a voltage limit. A proportional gain of 10 per rad/s saturates the supply until
    the speed is within 2.4 rad/s of the set-point, so the rise happens at full voltage."""
    from dcmotor_env import get_preset, simulate

    plant = get_preset(preset)
    if plant.voltage_limit_v is None or not scenario.is_step:
        return None
    r = simulate(scenario, (10.0, 0.0, 0.0), preset=plant)
    k = round(r.metrics["rise_time_s"] / plant.dt_s) - 1
    assert np.all(np.abs(r.voltage_v[: k + 1]) >= plant.voltage_limit_v - 1e-9), "not saturated"
    return float(r.metrics["rise_time_s"])


def make_controller(name: str, preset: str) -> Any:
    from agents.registry import make_controller as make

    return make(name, preset)


def figure(path: Path, title: str, scenario: Scenario, preset: str, runs: dict[str, dict[str, Any]]) -> None:
    """Speed and set-point, voltage and gains for every controller (the paper's Figs 5-10).

    Each run is re-simulated from the gains it applied every 0.01 s (the same kernel, so the same
    trajectory) to show the 1e-4 s detail of the transient; axes are clipped to the operating range so
    that a diverging controller does not flatten the others.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dcmotor_env import simulate

    def schedule(r: dict[str, Any]) -> np.ndarray:
        g = np.asarray(r["trace"]["gains"])  # a run that diverged ended early: hold its last gains
        return np.concatenate([g, np.repeat(g[-1:], scenario.n_steps - len(g), axis=0)])

    sims = {name: simulate(scenario, schedule(r), preset=preset) for name, r in runs.items()}
    levels = [scenario.omega0_rpm, *(v for _, v in scenario.setpoint_profile)]
    span = max(max(levels) - min(levels), 1.0)
    ylim = (min(levels) - 0.15 * span, max(levels) + 0.15 * span)
    zoom = 0.06 if scenario.is_step else scenario.duration_s
    volts = np.concatenate(
        [r.voltage_v[r.t_s <= zoom] for r in sims.values() if not r.diverged] or [np.zeros(1)]
    )
    pad = 0.05 * (volts.max() - volts.min() + 1.0)
    vlim = (volts.min() - pad, volts.max() + pad)
    fig, axes = plt.subplots(6, 1, figsize=(9, 13))
    for name, r in sims.items():
        lab = name + (" (diverged)" if r.diverged else "")
        axes[0].plot(r.t_s, r.omega_rpm, label=lab, lw=1.1)
        axes[1].plot(r.t_s, r.omega_rpm, label=lab, lw=1.1)
        axes[2].plot(r.t_s, r.voltage_v, label=lab, lw=0.8)
        t_dec = np.arange(r.gains.shape[0]) * 0.01
        for j in range(3):
            axes[3 + j].step(t_dec, r.gains[:, j], where="post", label=lab, lw=1)
    r0 = next(iter(sims.values()))
    for ax in axes[:2]:
        ax.plot(r0.t_s, r0.setpoint_rpm, "k--", lw=0.8, label="set-point")
        ax.set_ylim(*ylim)
        ax.set_ylabel("speed (rpm)")
    axes[0].legend(loc="lower right", fontsize=8)
    axes[1].set_xlim(0, zoom)
    axes[1].set_title(f"first {zoom:g} s, every 1e-4 s", fontsize=9)
    axes[2].set_xlim(0, zoom)
    axes[2].set_ylim(*vlim)
    axes[2].set_ylabel("voltage (V)")
    for j, lab in enumerate(("Kp", "Ki", "Kd")):
        axes[3 + j].set_ylabel(lab)
    axes[5].set_yscale("log")
    axes[5].set_xlabel("time (s)")
    axes[0].set_title(title)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, dpi=80, format="png"))
    plt.close(fig)


def run(
    out: str | Path = "results", preset: str = "paper", controllers: Sequence[str] = CONTROLLERS
) -> list[dict]:
    """The three trials for ``controllers`` (registry specs; ``NAME=PATH`` for other artifacts)."""
    from agents.registry import display_name
    from experiments.evaluate import run_episode

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    from agents.checkpoint import CheckpointError
    from agents.sb3 import SB3LoadError

    recs: list[dict] = []
    specs, names, skipped = [], [], []
    for spec in controllers:  # the shipped checkpoints are for the paper preset
        try:
            make_controller(spec, preset)
            specs.append(spec)
            names.append(display_name(spec))
        except (CheckpointError, SB3LoadError) as e:
            skipped.append(f"`{spec}` ({e})")
    summary: dict[str, dict[str, dict[str, Any]]] = {c: {} for c in names}
    for k in (1, 2, 3):
        sc = Scenario.trial(k)
        runs = {}
        for spec, name in zip(specs, names, strict=True):
            info = run_episode(make_controller(spec, preset), sc, preset)
            recs.append(record(name, sc.to_dict(), info["metrics"], info["objective"]))
            summary[name][f"trial{k}"] = info["metrics"]
            runs[name] = info
        figure(out / f"trial{k}.png", f"Trial {k} ({preset} preset)", sc, preset, runs)
    write_records(out / "results.json", recs)
    md = [
        "# dcmotor-pid: the paper's three trials",
        "",
        f"Preset `{preset}`. Controllers: `fixed` = constant gains {FIXED_GAINS};",
        "`ga-oracle` = the GA tuned on each trial itself (constant gains);",
        "`lstm` / `ann` / `ppo` / `sac` = the shipped checkpoints (agents/checkpoints/)"
        + (
            ""
            if all("=" not in c for c in specs)
            else "; artifacts: " + ", ".join(c for c in specs if "=" in c)
        )
        + ".",
        "Metrics: the paper's definitions (paper-summary.md); Trial 3 is the mean over its five set-point",
        "segments. Objective: eq. 21 with unit weights (lower is better).",
        *([f"Skipped (no checkpoint for this preset): {'; '.join(skipped)}."] if skipped else []),
        "",
        "## Objective (eq. 21)",
        "",
        "| controller | Trial 1 | Trial 2 | Trial 3 |",
        "|---|---|---|---|",
    ]
    for name in names:
        objs = [r["objective"] for r in recs if r["controller"] == name]
        md.append(f"| {name} | " + " | ".join(f"{j:.4g}" for j in objs) + " |")
    bounds = {k: rise_time_bound(Scenario.trial(k), preset) for k in (1, 2)}
    if all(b is not None for b in bounds.values()):
        md += [
            "",
            "Reference: the physical rise-time bound, full supply voltage from t = 0: "
            + ", ".join(f"Trial {k} {1e3 * b:.1f} ms" for k, b in bounds.items() if b is not None)
            + " (rise times of the controllers: "
            + "; ".join(
                f"{n} " + ", ".join(f"{1e3 * summary[n][f'trial{k}']['rise_time_s']:.1f}" for k in (1, 2))
                for n in names
            )
            + " ms).",
        ]
    for name in names:
        md += ["", f"## Table 1 layout: `{name}` beside the paper's LSTM", "", table1(summary[name], name)]
    from experiments.robustness import table as robustness_table

    md += [
        "",
        "## Robustness (the same controllers, motor constants off nominal, sensor noise, a load step)",
        "",
        robustness_table(specs, preset),
    ]
    md += ["", *[f"![Trial {k}](trial{k}.png)" for k in (1, 2, 3)], ""]
    atomic_write_text(out / "report.md", "\n".join(md))
    print("\n".join(md[: md.index("## Table 1 layout: `" + names[0] + "` beside the paper's LSTM")]))
    print(
        f"\nwrote {out / 'results.json'}, {out / 'report.md'} and figures in {time.perf_counter() - t0:.1f} s"
    )
    return recs


def full(
    work: str | Path = "runs/full", preset: str = "paper", scale: dict[str, int] | None = None
) -> list[dict]:
    """Everything from scratch, as the shipped artifacts were made (agents/checkpoints/README.md): label
    1,000 conditions, train the LSTM and the ANN, train PPO and SAC, then the trials on those artifacts.
    Each step is skipped when its output exists (labelling resumes by itself). ``scale`` shrinks the
    steps (tests)."""
    from agents.ga import GAConfig
    from experiments import label
    from experiments.train import TrainConfig, train
    from experiments.train_sb3 import train_sb3

    sc = {
        "n": 1000,
        "population": 50,
        "generations": 50,
        "epochs": 200,
        "ppo": 2_400_000,
        "sac": 50_000,
        **(scale or {}),
    }
    work = Path(work)
    data = work / "data"
    t0 = time.perf_counter()
    ga = GAConfig(population=sc["population"], generations=sc["generations"])
    label.run(data, label.LabelConfig(n=sc["n"], seed=0, preset=preset, ga=ga), progress=True)
    print(f"[full] labels: {time.perf_counter() - t0:.0f} s")
    for kind in ("lstm", "ann"):
        if not (work / kind / "results.json").exists():
            train(data, work / kind, TrainConfig(kind=kind, recipe="extended", epochs=sc["epochs"]))
        print(f"[full] {kind}: {time.perf_counter() - t0:.0f} s")
    for algo in ("ppo", "sac"):
        if not (work / algo / "model.json").exists():
            train_sb3(algo, sc[algo], work / algo, preset=preset)
        print(f"[full] {algo}: {time.perf_counter() - t0:.0f} s")
    ctrls = ["fixed", "ga-oracle", *(f"{k}={work / k}" for k in ("lstm", "ann", "ppo", "sac"))]
    recs = run(work / "results", preset, ctrls)
    print(f"[full] done in {time.perf_counter() - t0:.0f} s")
    return recs
