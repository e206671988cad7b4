"""The selection set: how a training run is chosen, on conditions that no test table uses.

    python -m studies.selection --controllers lstm,lstm-b=lstm=runs/lstm-b [--workers 2]

Three parts, none of them a training or test condition of any shipped artifact: the 120 steps of
``heldout:120:31`` scored against the GA oracle (J / J_oracle), 60 uniform profiles
(``training_profiles(60, 5151)``: every set-point drawn over the paper's range) and 60 operating profiles
(``training_profiles(60, 5152, segments=5, segment_s=1.0, change_rpm=600)``: five set-points held 1 s
each, moving by at most 600 rpm, the shape of Trial 3), both scored
against the documented fixed gains (J / J_fixed: a per-profile oracle costs a GA run per profile). Prints
per controller the geometric means of those ratios (steps, upward, downward, uniform profiles, operating
profiles, all 240), the worst step ratio and the downward steps' median J. The selection table of
docs/results/lstm-selection.md is this output.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import numpy as np

from agents.closed_loop import training_profiles
from agents.fixed import FixedController
from agents.registry import ControllerSpec, parse_specs
from dcmotor_env.evaluation import evaluate, scenario_kind
from dcmotor_env.scenario import Scenario
from experiments.summary import geomean, ratios

COLUMNS = (
    "steps",
    "up",
    "down",
    "worst step",
    "down median J",
    "uniform profiles",
    "operating profiles",
    "all",
)


def selection_set() -> dict[str, list[Scenario]]:
    return {
        "steps": Scenario.heldout(120, 31),
        "uniform": training_profiles(60, 5151),
        "operating": training_profiles(60, 5152, segments=5, segment_s=1.0, change_rpm=600.0),
    }


def run(specs: Sequence[ControllerSpec], workers: int = 1) -> dict[str, dict[str, float]]:
    """``{label: {column: value}}`` for the controllers ``specs`` (``COLUMNS``)."""
    parts = selection_set()
    steps = parts["steps"]
    profiles = parts["uniform"] + parts["operating"]
    ref_steps = np.array([r.objective for r in evaluate(parse_specs("ga-oracle"), steps, workers=workers)])
    ref_prof = np.array([r.objective for r in evaluate([("fixed", FixedController())], profiles)])
    runs = evaluate(list(specs), steps + profiles, workers=workers)
    kinds = np.array([scenario_kind(s) for s in steps])
    n_u = len(parts["uniform"])
    out: dict[str, dict[str, float]] = {}
    for spec in specs:
        j = np.array([r.objective for r in runs if r.controller == spec.label])
        rs = ratios(j[: len(steps)], ref_steps)
        rp = ratios(j[len(steps) :], ref_prof)
        out[spec.label] = {
            "steps": geomean(rs),
            "up": geomean(rs[kinds == "up"]),
            "down": geomean(rs[kinds == "down"]),
            "worst step": float(rs.max()),
            "down median J": float(np.median(j[: len(steps)][kinds == "down"])),
            "uniform profiles": geomean(rp[:n_u]),
            "operating profiles": geomean(rp[n_u:]),
            "all": geomean(np.concatenate([rs, rp])),
        }
    return out


def table(res: dict[str, dict[str, Any]]) -> str:
    rows = ["| controller | " + " | ".join(COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    rows += [f"| {k} | " + " | ".join(f"{v[c]:.3g}" for c in COLUMNS) + " |" for k, v in res.items()]
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m studies.selection", description=(__doc__ or "").split("\n")[0]
    )
    p.add_argument("--controllers", default="lstm", help="controller specs, comma-separated")
    p.add_argument("--workers", type=int, default=1, help="processes (the figures do not depend on it)")
    a = p.parse_args(argv)
    try:
        specs = parse_specs(a.controllers)
        if a.workers < 1:
            raise ValueError(f"--workers {a.workers}: must be >= 1")
        res = run(specs, a.workers)
    except ValueError as e:
        p.exit(2, f"error: {e}\n")
    print(table(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
