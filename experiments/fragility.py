"""Fragile references: the conditions on which the GA oracle's J is a cliff of eq. 21, and how controllers
fare with and without them (docs/metrics.md, "Fragile references").

    python -m experiments.fragility --scenarios heldout:300:2027 --controllers lstm,gain-table,ann
                                    [--load-change 0.01] [--factor 3] [--preset paper] [--out DIR]

For every scenario the benchmark's ``ga-oracle`` (``agents.ga.GAOracleController``: its config and its
seed, so J_oracle is the bench's) tunes constant gains. Those gains are then run again three ways:
with the load torque scaled by ``1 - c`` and by ``1 + c`` (``--load-change c``), and scored one decision
(0.01 s) before the end. A scenario is *fragile* when the worst of the three costs more than
``--factor`` times J_oracle. The oracle then stands on a cliff, and a controller's ratio there measures
on which side of it the controller happens to land, not how good it is. Prints, per controller, the
ratio summaries (``experiments.summary``) over all scenarios, the robust ones and the fragile ones, and
writes DIR/fragility.json. J_ref is always J_oracle: a scenario file's ``reference_objective`` is not used."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import dcmotor_env
from agents.ga import GAOracleController, tune_many
from agents.registry import parse_specs
from dcmotor_env._io import atomic_write_text
from dcmotor_env.actions import ActionMap
from dcmotor_env.params import CONTROL_DT_S, get_preset
from dcmotor_env.scenario import Scenario
from experiments import summary as sm
from experiments.bench import parse_scenarios
from experiments.cli import _user_errors
from experiments.harness import by_controller, evaluate
from experiments.procs import output_folder

LOAD_CHANGE = 0.01
FACTOR = 3.0


def scaled_load(sc: Scenario, factor: float) -> Scenario:
    """``sc`` with its load torque (constant or profile) multiplied by ``factor``."""
    d = sc.to_dict()
    tl = d["load_torque_nm"]
    d["load_torque_nm"] = [[t, v * factor] for t, v in tl] if isinstance(tl, list) else tl * factor
    return Scenario.from_dict(d)


def check(load_change: float, factor: float) -> None:
    if not 1e-6 <= load_change < 1.0:
        raise ValueError(f"load_change = {load_change!r}: must be in [1e-6, 1)")
    if not 1.0 < factor < math.inf:
        raise ValueError(f"factor = {factor!r}: must be a finite number > 1")


def shortened(sc: Scenario, by_s: float = CONTROL_DT_S) -> Scenario | None:
    """``sc`` scored ``by_s`` earlier (None when that leaves no horizon or cuts off a profile's change)."""
    d = sc.to_dict()
    d["duration_s"] = round(sc.duration_s - by_s, 9)
    try:
        return Scenario.from_dict(d) if d["duration_s"] > 0 else None
    except ValueError:
        return None


def _duration_groups(scs: Sequence[Scenario]) -> list[list[int]]:
    """Indices of ``scs`` grouped by duration (the kernel and the batched GA take one duration at a time)."""
    return [[i for i, s in enumerate(scs) if s.duration_s == d] for d in sorted({s.duration_s for s in scs})]


def _objectives(scs: Sequence[Scenario], gains: np.ndarray, preset: str) -> np.ndarray:
    """eq. 21 of constant ``gains[i]`` on ``scs[i]``."""
    out = np.empty(len(scs))
    for idx in _duration_groups(scs):
        roll = dcmotor_env.simulate(
            [scs[i] for i in idx], gains[idx], preset=preset, batch=True, record="none", stats="objective"
        )
        out[idx] = roll.objective
    return out


def oracle_fragility(
    scenarios: Sequence[Scenario],
    preset: str = "paper",
    *,
    load_change: float = LOAD_CHANGE,
    factor: float = FACTOR,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Per scenario: the oracle's gains and J; the worst J of those gains with the load x (1 -/+
    load_change) and scored one decision (0.01 s) earlier (``perturbed``); and whether that is more than
    ``factor`` times J (``fragile``)."""
    check(load_change, factor)
    scs = list(scenarios)
    # the bench's ga-oracle, batched: its config and its seed for an episode reset with ``seed``
    oracle = GAOracleController()
    gains = np.empty((len(scs), 3))
    for idx in _duration_groups(scs):  # a condition's result does not depend on its group
        seeds = [oracle.seed_sequence(seed) for _ in idx]
        res = tune_many([scs[i] for i in idx], seeds, preset, config=oracle.config)
        gains[idx] = [r.gains for r in res]
    # J of the gains it acts with: through the env's float32 action (GAOracleController.act)
    amap = ActionMap()
    gains = amap.to_gains(amap.to_action(gains))
    j = _objectives(scs, gains, preset)
    worse = np.zeros_like(j)
    for f in (1.0 - load_change, 1.0 + load_change):
        worse = np.maximum(worse, _objectives([scaled_load(s, f) for s in scs], gains, preset))
    short = [shortened(s) for s in scs]
    keep = [i for i, s in enumerate(short) if s is not None]
    if keep:
        moved = [s for s in short if s is not None]
        worse[keep] = np.maximum(worse[keep], _objectives(moved, gains[keep], preset))
    horizon = np.zeros(len(scs), dtype=bool)
    horizon[keep] = True
    return {
        "gains": gains,
        "objective": j,
        "perturbed": worse,
        "fragile": worse > factor * j,
        "horizon_tested": horizon,
    }


def run(
    controllers: Sequence[str],
    scenarios: str,
    preset: str = "paper",
    *,
    load_change: float = LOAD_CHANGE,
    factor: float = FACTOR,
    workers: int | None = None,
    out: str | Path | None = None,
) -> dict[str, Any]:
    check(load_change, factor)
    sset = parse_scenarios(scenarios)
    scs = sset.scenarios
    plant = get_preset(preset)
    specs = parse_specs(list(controllers))
    for s in specs:
        s.build(plant)  # fail fast on a bad name or artifact, before the oracle's work
    folder = output_folder(out) if out is not None else None
    t0 = time.perf_counter()
    frag = oracle_fragility(scs, preset, load_change=load_change, factor=factor)
    t_oracle = time.perf_counter() - t0
    runs = evaluate(specs, scs, plant, workers=workers)
    fragile = frag["fragile"]
    names = [sm.describe(s.to_dict(), i) for i, s in enumerate(scs)]
    ref = frag["objective"]
    result: dict[str, Any] = {
        "scenarios": sset.source,
        "preset": preset,
        "load_change": load_change,
        "factor": factor,
        "n": len(scs),
        "n_fragile": int(fragile.sum()),
        "fragile": [names[i] for i in np.flatnonzero(fragile)],
        # a profile that changes in its last 0.01 s (or a 0.01 s scenario) is not scored earlier
        "horizon_untested": [names[i] for i in np.flatnonzero(~frag["horizon_tested"])],
        "oracle_seconds": t_oracle,
        "controllers": {},
        "per_scenario": [
            {"scenario": n, "oracle_objective": float(a), "perturbed_objective": float(b), "fragile": bool(f)}
            for n, a, b, f in zip(names, ref, frag["perturbed"], fragile, strict=True)
        ],
    }
    for label, rs in by_controller(runs).items():
        j = np.array([r.objective for r in rs])
        parts: dict[str, Any] = {}
        for part, m in (("all", np.ones_like(fragile)), ("robust", ~fragile), ("fragile", fragile)):
            if m.any():
                parts[part] = sm.ratio_stats(j[m], ref[m], [n for n, k in zip(names, m, strict=True) if k])
        result["controllers"][label] = parts
    if folder is not None:
        atomic_write_text(folder / "fragility.json", json.dumps(result, indent=1, allow_nan=False) + "\n")
    return result


def report(result: dict[str, Any]) -> str:
    lines = [
        f"{result['scenarios']}: {result['n_fragile']} of {result['n']} fragile (the oracle's gains cost more"
        f" than {result['factor']:g}x its J with the load {100 * result['load_change']:g} % off"
        " or 0.01 s less)",
        f"{'controller':<14} {'part':<8} {'n':>4} {'gmean J/J_oracle':>16} {'<=1.1x':>7} {'worst':>9}"
        "  worst scenario",
    ]
    for label, parts in result["controllers"].items():
        for part, st in parts.items():
            lines.append(
                f"{label:<14} {part:<8} {st['n']:>4} {st['geomean_ratio']:>16.3g} {st['within_1.1']:>7.0%}"
                f" {st['worst_ratio']:>9.3g}  {st['worst_scenario']}"
            )
    lines += [f"  fragile: {n}" for n in result["fragile"][:50]]
    lines += [
        f"  not scored 0.01 s earlier (a change in its last 0.01 s): {n}" for n in result["horizon_untested"]
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", required=True, help="trials | heldout:N:SEED[:LO-HI] | FILE.json")
    ap.add_argument("--controllers", required=True, help="comma-separated, as for dcmotor bench")
    ap.add_argument("--preset", default="paper", choices=["paper", "realistic"])
    ap.add_argument(
        "--load-change", type=float, default=LOAD_CHANGE, help="relative load change (0.01: 1 %%)"
    )
    ap.add_argument("--factor", type=float, default=FACTOR, help="J increase that makes a reference fragile")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", default=None, help="folder for fragility.json")
    a = ap.parse_args(argv)
    try:
        res = run(
            a.controllers.split(","),
            a.scenarios,
            a.preset,
            load_change=a.load_change,
            factor=a.factor,
            workers=a.workers,
            out=a.out,
        )
    except _user_errors() as e:
        print(f"experiments.fragility: {e}", file=sys.stderr)
        return 2
    print(report(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
