"""Robustness suite: the same controllers with motor constants off nominal and with a mid-run load step.

    python -m experiments.robustness --controllers fixed,lstm,ppo [--preset paper] [--out DIR]

Each case runs Trials 1 and 2 (a load step case: Trial 1 with the load stepping from 0.2 to 0.5 N m at
0.75 s) and reports the eq.-21 objective and how much it degrades against the nominal motor
(ratio to nominal), and with Gaussian speed-sensor noise (10 rpm per 1e-4 s sample). The controllers are
not told about the change.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from agents.registry import display_name, make_controller
from dcmotor_env import Scenario, get_preset
from dcmotor_env._io import atomic_write_text
from experiments.evaluate import run_episode

CASES: dict[str, dict[str, float]] = {
    "nominal": {},
    "J +20%": {"j": 1.2},
    "J -20%": {"j": 0.8},
    "Ra +20%": {"ra": 1.2},
    "Ra -20%": {"ra": 0.8},
    "La +20%": {"la": 1.2},
    "La -20%": {"la": 0.8},
    "b +20%": {"b": 1.2},
    "b -20%": {"b": 0.8},
    "sensor noise 10 rpm": {"noise_rpm": 10.0},
}


def scenarios() -> dict[str, list[Scenario]]:
    step = Scenario(500.0, 1500.0, [[0.0, 0.2], [0.75, 0.5]], 1.5, name="trial1+load-step")
    return {"trials 1-2": [Scenario.trial(1), Scenario.trial(2)], "load step": [step]}


def table(specs: list[str], preset: str = "paper") -> str:
    """The robustness table (Markdown) for controller specs."""
    base = get_preset(preset)
    rows = []
    nominal: dict[str, float] = {}
    cases = [*CASES.items(), ("load step", {})]
    for case, raw in cases:
        factors = dict(raw)
        noise = factors.pop("noise_rpm", 0.0)
        plant = base.replace(
            name=f"{base.name}:{case}", motor=base.motor.scaled(**factors), speed_noise_std_rpm=noise
        )
        scs = scenarios()["load step" if case == "load step" else "trials 1-2"]
        cells = []
        for spec in specs:
            j = float(
                np.mean([run_episode(make_controller(spec, preset), s, plant)["objective"] for s in scs])
            )
            if case == "nominal":
                nominal[spec] = j
            ref = nominal.get(spec) if case not in ("nominal", "load step") else None
            cells.append(f"{j:.4g}" + (f" ({j / ref:.2f}x)" if ref else ""))
        rows.append(f"| {case} | " + " | ".join(cells) + " |")
    head = (
        "| case (mean eq. 21 over Trials 1-2; ratio to nominal) | "
        + " | ".join(map(display_name, specs))
        + " |"
    )
    return "\n".join([head, "|---|" + "---|" * len(specs), *rows])


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controllers", default="fixed,ga-oracle,lstm")
    ap.add_argument("--preset", default="paper", choices=["paper", "realistic"])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    t = table(args.controllers.split(","), args.preset)
    print(t)
    if args.out:
        atomic_write_text(Path(args.out) / "robustness.md", "# Robustness\n\n" + t + "\n")
    return t


if __name__ == "__main__":
    main()
