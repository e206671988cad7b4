"""``dcmotor reproduce``: the paper's three trials, our Table 1 beside the paper's, figures, a report.

Controllers: the documented fixed gains, the GA oracle (tuned on each trial), and the shipped LSTM, ANN,
PPO and SAC checkpoints, all through the evaluation harness (``dcmotor_env.evaluation``) with seed 0: the
records equal ``dcmotor bench --scenarios trials``'s.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agents.fixed import NOMINAL_GAINS
from dcmotor_env import Scenario
from dcmotor_env.files import atomic_write_text
from dcmotor_env.params import PlantConfig
from experiments.records import write_records
from experiments.summary import drive_table, ratios

#: the documented fixed gains (agents.fixed: a short GA's optimum on Trial 1), used for every trial
FIXED_GAINS = NOMINAL_GAINS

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
    """Three significant digits (the README quotes these tables; tests/test_readme.py checks them)."""
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return f"{x:.3g}"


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


CONTROLLERS = ("fixed", "gain-table", "ga-oracle", "lstm", "ann", "ppo", "sac")
#: the trials' controllers per preset where they differ: the phase scheduler (agents/phase.py) is
#: shipped for the realistic drive only
PRESET_CONTROLLERS: dict[str, tuple[str, ...]] = {"realistic": (*CONTROLLERS, "phase")}
#: the shipped phase scheduler's training settings per preset (``PhaseConfig`` fields; None: none shipped)
SHIPPED_PHASE: dict[str, dict[str, Any] | None] = {
    "paper": None,
    "realistic": {"hidden": 8, "generations": 1950, "minutes": 60.0, "batch": 700},
}


def controllers_for(preset: str) -> tuple[str, ...]:
    """The controllers ``dcmotor reproduce --preset PRESET`` runs the trials on."""
    return PRESET_CONTROLLERS.get(preset, CONTROLLERS)


#: closed-loop phase of the shipped LSTM and ANN per preset, and the action head's box where one was given
#: (``gain_bounds`` = (low, high); otherwise the env's); their commands are in agents/checkpoints/README.md
SHIPPED_CLOSED_LOOP: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {
        "lstm": {"generations": 1800, "minutes": 60.0, "profile_share": 0.35, "cvar": 2.0},
        "ann": {
            "generations": 1200,
            "minutes": 60.0,
            "profile_share": 0.25,
            "cvar": 1.0,
            "gain_bounds": ((0.0, 0.0, 1e-3), (10.0, 10.0, 0.05)),
        },
    },
    "realistic": {
        "lstm": {"generations": 1800, "minutes": 60.0, "profile_share": 0.35},
        "ann": {"generations": 300, "minutes": 8.0, "profile_share": 0.25},
    },
}
#: whether the shipped learned models' labels and gain tables used the labeller's library (``--no-library``
#: when not): the shipped LSTMs, ANNs and gain tables of both presets were made without it (the ga-oracle
#: uses it)
SHIPPED_LABEL_LIBRARY: dict[str, bool] = {"paper": False, "realistic": False}
#: whether they were made by the labeller that refuses unstable closed loops (``--allow-unstable`` when
#: not): all of them predate it
SHIPPED_LABEL_STABLE: dict[str, bool] = {"paper": False, "realistic": False}
#: the shipped learned models that carry integral recovery (``dcmotor guard``, agents/guard.py, defaults)
SHIPPED_GUARD: dict[str, tuple[str, ...]] = {"paper": ("lstm",), "realistic": ()}
#: environment steps of the shipped RL models per preset (None: the hyperparameter file's n_timesteps)
SHIPPED_RL_STEPS: dict[str, dict[str, int | None]] = {
    "paper": {"ppo": None, "sac": None},
    "realistic": {"ppo": None, "sac": 20_000},
}


def rise_time_bound(scenario: Scenario, preset: str | PlantConfig) -> float | None:
    """Rise time with the full supply voltage from t = 0, held back only by the current limit if the
    plant has one (no controller respecting the drive's limits rises faster); None without a voltage
    limit. A proportional gain of 10 per rad/s saturates the supply until the speed is within 2.4 rad/s
    of the set-point, so the rise happens at full voltage (or full current)."""
    from dcmotor_env import get_preset, simulate

    plant = get_preset(preset)
    if plant.voltage_limit_v is None or not scenario.is_step:
        return None
    r = simulate(scenario, (10.0, 0.0, 0.0), preset=plant)
    m = r.metrics
    assert isinstance(m, dict)
    k = round(m["rise_time_s"] / plant.dt_s) - 1
    at_v = np.abs(r.voltage_v[: k + 1]) >= plant.voltage_limit_v - 1e-9
    at_i = np.abs(r.current_a[: k + 1]) >= plant.imax * (1 - 1e-9)
    assert np.all(at_v | at_i), "not saturated"
    return float(m["rise_time_s"])


def run(
    out: str | Path = "results",
    preset: str | PlantConfig = "paper",
    controllers: Sequence[str] | None = None,
    *,
    workers: int | None = 1,
    robustness: bool = True,
    progress: bool = False,
    allow_plant_mismatch: bool = False,
) -> list[dict[str, Any]]:
    """The three trials for ``controllers`` (registry specs; default ``controllers_for`` the preset closest
    to the plant) through the evaluation harness (seed 0, so ``dcmotor bench --scenarios trials`` gives
    the same records); report, figures, results files. ``preset``: a name or a ``PlantConfig``; a learned
    artifact made for another plant is skipped (the report says why) unless ``allow_plant_mismatch``."""
    from dataclasses import replace

    from agents.artifacts import PlantMismatch, artifact_preset
    from agents.checkpoint import CheckpointError
    from agents.registry import parse_specs
    from agents.sb3 import SB3LoadError
    from dcmotor_env import get_preset
    from dcmotor_env.evaluation import by_controller, evaluate
    from dcmotor_env.files import folder_lock, output_folder
    from experiments.bench import provenance
    from experiments.figures import scenario_figure
    from experiments.records import write_csv

    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 0):
        raise ValueError(f"--workers {workers!r}: must be an int >= 0 (0: all cores)")  # before --out is made
    out = output_folder(out)
    with folder_lock(out):  # one writer per folder: a second run on --out is refused
        t0 = time.perf_counter()
        plant = get_preset(preset)
        specs, ctrls, skipped = [], [], []
        for spec in parse_specs(controllers or controllers_for(artifact_preset(plant))):  # one preset each
            spec = replace(spec, allow_plant_mismatch=allow_plant_mismatch)
            try:
                ctrls.append(spec.build(plant))
                specs.append(spec)
            except (CheckpointError, SB3LoadError, PlantMismatch) as e:
                skipped.append(f"`{spec.label}` ({e})")
        trials = [Scenario.trial(k) for k in (1, 2, 3)]
        runs = evaluate(specs, trials, plant, seed=0, workers=workers, progress=progress)
        recs = [r.record() for r in runs]
        write_records(out / "results.json", recs)
        write_csv(out / "results.csv", recs)
        groups = by_controller(runs)
        names = list(groups)
        for k, sc in enumerate(trials):
            scenario_figure(
                out / f"trial{k + 1}.png",
                sc,
                plant,
                {n: groups[n][k].gains for n in names},
                f"Trial {k + 1}",
            )
        summary = {n: {f"trial{k + 1}": groups[n][k].metrics for k in range(3)} for n in names}
        md = [
            "# dcmotor-pid: the paper's three trials",
            "",
            f"Controllers: `fixed` = constant gains {FIXED_GAINS}; `ga-oracle` = the GA tuned on each trial",
            "itself (constant gains); `lstm` / `ann` / `ppo` / `sac` (and `phase`, the phase scheduler,",
            "realistic only) = the shipped checkpoints",
            "(agents/checkpoints/). Metrics: docs/metrics.md; Trial 3 is the mean over its five set-point",
            "segments. Objective: eq. 21 with unit weights (lower is better). Records: results.json (strict",
            "JSON, undefined metrics as null) and results.csv.",
            *([f"Skipped (no artifact made for this plant): {'; '.join(skipped)}."] if skipped else []),
            "",
            *provenance(
                specs, ctrls, "the paper's Trials 1-3 (Scenario.trial(1..3), Trial 3 loads seed 0)", plant, 0
            ),
            "",
            "## Objective (eq. 21)",
            "",
        ]
        # eq. 21 per controller and trial: the report's first table and the command's summary
        objective_table = ["| controller | Trial 1 | Trial 2 | Trial 3 |", "|---|---|---|---|"]
        for name in names:
            objective_table.append(f"| {name} | " + " | ".join(fmt(r.objective) for r in groups[name]) + " |")
        md += objective_table
        if "ga-oracle" in groups:
            ref = [r.objective for r in groups["ga-oracle"]]
            md += [
                "",
                "Ratio to the GA oracle (J / J_oracle per trial):",
                "",
                "| controller | Trial 1 | Trial 2 | Trial 3 |",
            ]
            md.append("|---|---|---|---|")
            for name in names:
                md.append(
                    f"| {name} | "
                    + " | ".join(f"{x:.3g}" for x in ratios([r.objective for r in groups[name]], ref))
                    + " |"
                )
        md += ["", "## Peak voltage and current", "", drive_table(runs)]
        bounds = {k: rise_time_bound(Scenario.trial(k), preset) for k in (1, 2)}
        if all(b is not None for b in bounds.values()):
            md += [
                "",
                "Reference: the physical rise-time bound, full supply voltage from t = 0"
                + (" within the current limit: " if plant.current_limit_a is not None else ": ")
                + ", ".join(f"Trial {k} {1e3 * b:.1f} ms" for k, b in bounds.items() if b is not None)
                + " (rise times of the controllers: "
                + "; ".join(
                    f"{n} " + ", ".join(f"{1e3 * summary[n][f'trial{k}']['rise_time_s']:.1f}" for k in (1, 2))
                    for n in names
                )
                + " ms).",
            ]
        for name in names:
            md += [
                "",
                f"## Table 1 layout: `{name}` beside the paper's LSTM",
                "",
                table1(summary[name], name),
            ]
        if robustness:
            from experiments.robustness import tables

            pairs = list(zip([s.label for s in specs], ctrls, strict=True))
            rob, sweep = tables(pairs, preset, progress)
            md += [
                "",
                "## Robustness (the same controllers, motor constants off nominal, sensor noise,"
                " a load step)",
                "",
                rob,
                "",
                "## Sensor noise: eq. 21, IAE and the window-mean error",
                "",
                sweep,
            ]
        md += ["", *[f"![Trial {k}](trial{k}.png)" for k in (1, 2, 3)], ""]
        atomic_write_text(out / "report.md", "\n".join(md))
        print("\n".join(objective_table))  # the rest (provenance, ratios, bounds) is in report.md
        took = time.perf_counter() - t0
        print(f"wrote {out / 'results.json'}, {out / 'report.md'} and figures in {took:.1f} s")
        return recs


def full(
    work: str | Path = "runs/full", preset: str = "paper", scale: dict[str, int] | None = None
) -> list[dict]:
    """Everything from scratch, as the shipped artifacts were made (agents/checkpoints/README.md): label
    1,000 conditions, the gain table, the LSTM and the ANN (adaptive recipe: imitation, then CMA-ES on the
    closed loop), the phase scheduler (realistic only), PPO and SAC, then the trials on those artifacts.
    Each step is skipped when its output exists (labelling resumes by itself). ``scale`` shrinks the
    steps (tests)."""
    from dataclasses import replace

    from dcmotor_env.files import output_folder

    output_folder(work, "--work")  # named as its flag, not as the --out of the labelling it starts with

    from agents import checkpoint as ck
    from agents import dataset
    from agents.closed_loop import ClosedLoopConfig
    from agents.ga import LABELLER
    from agents.guard import IntegralGuard, attach
    from agents.training import ADAPTIVE_HIDDEN, TrainConfig
    from dcmotor_env.params import GainBounds
    from experiments import label
    from experiments.gain_table import run as gain_table
    from experiments.train import train
    from experiments.train_sb3 import SHIPPED_RECIPE, train_sb3

    sc = {
        "n": 1000,
        "population": LABELLER.population,
        "generations": LABELLER.generations,
        "epochs": 200,
        **(scale or {}),
    }
    # RL steps: the shipped models' (the hyperparameter file's n_timesteps for paper) unless scaled
    rl_steps: dict[str, int | None] = {
        a: (scale or {}).get(a, SHIPPED_RL_STEPS[preset][a]) for a in ("ppo", "sac")
    }
    work = Path(work)
    data = work / "data"
    t0 = time.perf_counter()
    ga = replace(
        LABELLER,
        parents_mating=None,
        population=sc["population"],
        generations=sc["generations"],
        seed_points=LABELLER.seed_points if SHIPPED_LABEL_LIBRARY[preset] else (),
        stable_only=SHIPPED_LABEL_STABLE[preset],
    )
    label.run(data, dataset.LabelConfig(n=sc["n"], seed=0, preset=preset, ga=ga), progress=True)
    print(f"[full] labels: {time.perf_counter() - t0:.0f} s")
    if not (work / "gain-table" / "table.json").exists():
        grid = (sc["table"],) * 3 if "table" in sc else None
        gain_table(
            work / "gain-table",
            preset,
            grid=grid,
            library=SHIPPED_LABEL_LIBRARY[preset],
            stable=SHIPPED_LABEL_STABLE[preset],
        )
    print(f"[full] gain table: {time.perf_counter() - t0:.0f} s")
    for kind in ("lstm", "ann"):
        if not (work / kind / "results.json").exists():
            shipped = SHIPPED_CLOSED_LOOP[preset][kind]
            gens = sc.get("closed_loop", shipped["generations"])
            cl = ClosedLoopConfig(
                generations=gens,
                minutes=shipped["minutes"],
                profile_share=shipped["profile_share"],
                cvar=shipped.get("cvar", 0.0),
            )
            box = shipped.get("gain_bounds")
            cfg = TrainConfig(
                kind=kind,
                recipe="adaptive",
                hidden=ADAPTIVE_HIDDEN,
                epochs=sc["epochs"],
                closed_loop=cl,
                gain_bounds=GainBounds(*box) if box else GainBounds(),
            )
            train(data, work / kind, cfg)
        # also after a run stopped between training and this
        if kind in SHIPPED_GUARD[preset] and ck.load(work / kind)[1]["target_space"].get("guard") is None:
            attach(work / kind, work / kind, IntegralGuard())
        print(f"[full] {kind}: {time.perf_counter() - t0:.0f} s")
    phase = SHIPPED_PHASE.get(preset)
    if phase is not None:
        from agents.phase import PhaseConfig, train_phase

        if not (work / "phase" / "checkpoint.json").exists():
            kw = {**phase, **({"generations": sc["phase"]} if "phase" in sc else {})}
            train_phase(data, work / "phase", PhaseConfig(**kw))
        print(f"[full] phase: {time.perf_counter() - t0:.0f} s")
    for algo in ("ppo", "sac"):
        if not (work / algo / "model.json").exists():
            recipe = dict(SHIPPED_RECIPE[preset][algo])
            if recipe.get("residual_base") == "gain-table":  # around the table remade above
                recipe["residual_base_path"] = work / "gain-table"
            train_sb3(algo, rl_steps[algo], work / algo, preset=preset, **recipe)
        print(f"[full] {algo}: {time.perf_counter() - t0:.0f} s")
    ctrls = [
        "fixed",
        "ga-oracle",
        *(f"{k}={k}={work / k}" for k in ("gain-table", "lstm", "ann", "ppo", "sac")),
        *([f"phase=phase={work / 'phase'}"] if phase is not None else []),
    ]
    recs = run(work / "results", preset, ctrls)
    print(f"[full] done in {time.perf_counter() - t0:.0f} s")
    return recs
