"""Robustness suite: the same controllers with motor constants off nominal, speed-sensor noise and a
mid-run load step, through the evaluation harness.

    dcmotor robustness --controllers fixed,lstm,ppo [--preset paper] [--out DIR]

Each case runs Trials 1 and 2 (the load-step case: Trial 1 with the load stepping from 0.2 to 0.5 N m at
0.75 s) and reports the mean eq.-21 objective and its ratio to the nominal motor; the noise case adds
Gaussian speed-sensor noise (10 rpm per 1e-4 s sample). The controllers are not told about the change.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np

from agents.registry import parse_specs
from dcmotor_env import Scenario, get_preset
from dcmotor_env.evaluation import evaluate, objectives
from dcmotor_env.files import atomic_write_text, folder_lock, output_folder
from dcmotor_env.metrics import window_error_rpm
from dcmotor_env.params import PlantConfig

#: each case names the motor constant it changes: a bare "J +20%" beside eq. 21's J read as the objective.
#: A case is a plant variant ``PRESET:CASE`` (``case_plant``); ``agents.artifacts.base_preset`` reads
#: the preset before the ':'.
CASES: dict[str, dict[str, float]] = {
    "nominal": {},
    "inertia J +20%": {"j": 1.2},
    "inertia J -20%": {"j": 0.8},
    "resistance Ra +20%": {"ra": 1.2},
    "resistance Ra -20%": {"ra": 0.8},
    "inductance La +20%": {"la": 1.2},
    "inductance La -20%": {"la": 0.8},
    "friction b +20%": {"b": 1.2},
    "friction b -20%": {"b": 0.8},
    "sensor noise 10 rpm": {"noise_rpm": 10.0},
}
#: the case that runs the load-step scenario on the nominal plant
LOAD_STEP = "load step"


def scenarios() -> dict[str, list[Scenario]]:
    step = Scenario(500.0, 1500.0, [[0.0, 0.2], [0.75, 0.5]], 1.5, name="trial1+load-step")
    return {"trials 1-2": [Scenario.trial(1), Scenario.trial(2)], LOAD_STEP: [step]}


def case_plant(base: PlantConfig, case: str) -> PlantConfig:
    """The plant of a case (``CASES`` or ``LOAD_STEP``): ``base`` with its factors, named ``BASE:CASE``."""
    if case not in CASES and case != LOAD_STEP:
        raise ValueError(f"case {case!r}: not one of {[*CASES, LOAD_STEP]}")
    factors = dict(CASES.get(case, {}))
    noise = factors.pop("noise_rpm", 0.0)
    return base.replace(
        name=f"{base.name}:{case}", motor=base.motor.scaled(**factors), speed_noise_std_rpm=noise
    )


def table(
    controllers: Sequence[tuple[str, Any]],
    preset: str | PlantConfig = "paper",
    progress: bool = False,
    known: dict[str, dict[str, float]] | None = None,
) -> str:
    """The robustness table (Markdown) for ``(label, controller)`` pairs (each built once). ``known``:
    case -> label -> mean objective already measured (the noise sweep's runs), not evaluated again."""
    base = get_preset(preset)
    known = known or {}
    rows = []
    nominal: dict[str, float] = {}
    for case in [*CASES, LOAD_STEP]:
        plant = case_plant(base, case)
        scs = scenarios()[LOAD_STEP if case == LOAD_STEP else "trials 1-2"]
        have = known.get(case, {})
        todo = [c for c in controllers if c[0] not in have]
        runs = evaluate(todo, scs, plant, progress=progress) if todo else []
        cells = []
        for label, _ in controllers:
            j = have[label] if label in have else float(np.mean(objectives(runs, label)))
            if case == "nominal":
                nominal[label] = j
            ref = nominal.get(label) if case not in ("nominal", LOAD_STEP) else None
            cells.append(f"{j:.4g}" + (f" ({j / ref:.2f}x)" if ref else ""))
        rows.append(f"| {case} | " + " | ".join(cells) + " |")
    head = (
        "| case (mean eq. 21 over Trials 1-2; ratio to nominal) | "
        + " | ".join(l for l, _ in controllers)
        + " |"
    )
    return "\n".join([head, "|---|" + "---|" * len(controllers), *rows])


#: speed-sensor noise levels of the noise sweep [rpm per 1e-4 s sample], on top of the preset's encoder
NOISE_LEVELS_RPM = (0.0, 1.0, 10.0)
#: the sweep's targets (issue "realistic preset"): IAE at 1 rpm and at 10 rpm within these of noise-free
IAE_RATIO_TARGETS = {1.0: 1.2, 10.0: 3.0}


def noise_sweep(
    controllers: Sequence[tuple[str, Any]], preset: str | PlantConfig = "paper", progress: bool = False
) -> tuple[str, dict[str, dict[float, dict[str, float]]]]:
    """Trials 1-2 at each ``NOISE_LEVELS_RPM``: eq. 21 (scores the last sample and the peak, so it
    scores noise-driven ripple of the true speed), IAE [rpm s] and its ratio to the noise-free run, and
    the window-mean steady-state error (mean |w - sp| over the last 0.1 s, ``metrics.window_error_rpm``);
    all means over the two trials, and whether any run diverged. Returns (Markdown, figures)."""
    base = get_preset(preset)
    figs: dict[str, dict[float, dict[str, float]]] = {label: {} for label, _ in controllers}
    for sigma in NOISE_LEVELS_RPM:
        plant = base.replace(name=f"{base.name}:noise {sigma:g} rpm", speed_noise_std_rpm=sigma)
        runs = evaluate(
            list(controllers),
            scenarios()["trials 1-2"],
            plant,
            progress=progress,
            trace_keys=("omega_rpm", "setpoint_rpm"),
        )
        for label, _ in controllers:
            mine = [r for r in runs if r.controller == label]
            figs[label][sigma] = {
                "objective": float(np.mean([r.objective for r in mine])),
                "iae": float(np.mean([r.metrics["iae"] for r in mine])),
                "window_error_rpm": float(
                    np.mean([window_error_rpm(r.trace["omega_rpm"], r.trace["setpoint_rpm"]) for r in mine])
                ),
                "diverged": float(any(r.diverged for r in mine)),
            }
    rows = []
    for label, _ in controllers:
        f = figs[label]
        for sigma in NOISE_LEVELS_RPM:
            ratio = f[sigma]["iae"] / f[0.0]["iae"]
            target = IAE_RATIO_TARGETS.get(sigma)
            ok = "" if target is None else (" ✓" if ratio <= target and not f[sigma]["diverged"] else " ✗")
            c = f[sigma]
            rows.append(
                f"| {label} | {sigma:g} | {c['objective']:.4g} | {c['iae']:.4g} | {ratio:.2f}{ok} |"
                f" {c['window_error_rpm']:.3g} | {'yes' if c['diverged'] else 'no'} |"
            )
    head = [
        f"Trials 1-2 (means), preset `{base.name}` plus Gaussian speed-sensor noise σ per 1e-4 s sample.",
        "Target: IAE within 1.2x of noise-free at 1 rpm and 3x at 10 rpm, no divergence (✓ / ✗).",
        "",
        "| controller | σ [rpm] | eq. 21 | IAE [rpm s] | IAE / noise-free | window-mean error [rpm]"
        " | diverged |",
        "|---|---|---|---|---|---|---|",
    ]
    return "\n".join([*head, *rows]), figs


def tables(
    controllers: Sequence[tuple[str, Any]], preset: str | PlantConfig = "paper", progress: bool = False
) -> tuple[str, str]:
    """The robustness table and the noise sweep (Markdown). The table's nominal and 10 rpm cases are the
    sweep's 0 and 10 rpm runs (the same plant and seeds), so they are evaluated once."""
    sweep, figs = noise_sweep(controllers, preset, progress)
    known = {
        case: {label: f[sigma]["objective"] for label, f in figs.items()}
        for case, sigma in (("nominal", 0.0), ("sensor noise 10 rpm", 10.0))
        if CASES[case] == ({"noise_rpm": sigma} if sigma else {})
    }
    return table(controllers, preset, progress, known), sweep


def run(
    controllers: Sequence[str],
    preset: str | PlantConfig = "paper",
    out: str | Path | None = None,
    progress: bool = False,
    allow_plant_mismatch: bool = False,
) -> str:
    """The robustness tables of ``controllers`` around the plant ``preset`` (a name or a ``PlantConfig``);
    a learned artifact made for another plant than ``preset`` is refused unless ``allow_plant_mismatch``
    (its variants here are the point of the suite: it is checked against the nominal plant only)."""
    from dataclasses import replace

    specs = [replace(s, allow_plant_mismatch=allow_plant_mismatch) for s in parse_specs(controllers)]
    plant = get_preset(preset)
    out_dir = output_folder(out) if out is not None else None  # before any work
    # one writer per --out, taken before the runs so that a second run fails at once (#33)
    with folder_lock(out_dir) if out_dir is not None else nullcontext():
        built = [(s.label, s.build(plant)) for s in specs]
        t, sweep = tables(built, preset, progress)
        from experiments.bench import mismatch_lines

        stated = mismatch_lines(specs, [c for _, c in built])
        t = "\n".join([*stated, *([""] if stated else []), t]) + "\n\n## Sensor noise\n\n" + sweep
        print(t)
        if out_dir is not None:
            atomic_write_text(out_dir / "robustness.md", "# Robustness\n\n" + t + "\n")
    return t


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controllers", default="fixed,ga-oracle,lstm")
    ap.add_argument("--preset", default="paper", choices=["paper", "realistic"])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    return run([args.controllers], args.preset, args.out)


if __name__ == "__main__":
    main()
