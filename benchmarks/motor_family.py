"""A scheduler for a family of motors on held-out motors of the family (issue 32, item 5).

    python -m benchmarks.motor_family --family runs/family [--motors 50] [--conditions 8] [--seed 1000]

``--family``: a folder of ``agents.family.train_family``. Held out: ``--motors`` motors of the family drawn
with ``--seed`` (another seed than training's: never trained on or selected with), each on
``--conditions`` conditions (``agents.family.draw_pairs``). J_oracle per (motor, condition): the GA
oracle on that motor's plant (``agents.family.oracle_labels``). Every controller runs through the one
harness (``dcmotor_env.evaluate``, one call per held-out motor's plant):

* ``family``: the family scheduler, reading the motor's constants from the plant at reset;
* ``fixed-nominal``: the constant PID tuned for the nominal motor: among the GA labels of
  ``--nominal-conditions`` training conditions on the nominal motor, the gains with the best geometric
  mean J / J_oracle on them;
* ``fixed-family``: the best single constant PID for the family: among the training labels' gains, the
  best geometric mean J / J_oracle over the training (motor, condition) pairs;
* ``phase``: the shipped phase scheduler (trained on the nominal motor only), as it is;
* ``oracle-nominal``: the GA oracle of each held-out condition tuned on the nominal motor (it sees the
  condition, not the motor).

Prints Markdown: geometric mean of J / J_oracle over all pairs, upward and downward steps, the share
within 1.1x, the worst pair; per-motor wins; by the motor's J; peak |V| and |I|.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from agents.family import (
    FamilyPairs,
    best_constant,
    constant_objectives,
    draw_pairs,
    motor_plant,
    oracle_labels,
    read_labels,
)
from agents.fixed import FixedController
from agents.phase import PhaseScheduler
from dcmotor_env.controller import GainController, Task
from dcmotor_env.evaluation import Run, evaluate, scenario_kind
from dcmotor_env.scenario import Scenario
from experiments import summary as sm

CONTROLLERS = ("family", "fixed-nominal", "fixed-family", "phase", "oracle-nominal")


class ScenarioGains(GainController):
    """Constant gains chosen per scenario from a table (``oracle-nominal``: tuned gains per condition)."""

    action_dtype = np.float64

    def __init__(self, table: dict[Scenario, np.ndarray]) -> None:
        self.table = table
        self._g = np.zeros(3)

    def reset(self, seed: int | None = None, task: Task | None = None) -> None:
        if task is None or task.scenario is None:
            raise ValueError("ScenarioGains.reset needs task= with the scenario")
        self.action_map = task.action_map
        self._g = np.asarray(self.table[task.scenario], dtype=np.float64)

    def decide_gains(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        return self._g.copy()


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def pair_stats(r: np.ndarray, names: Sequence[str]) -> dict[str, Any]:
    w = int(np.argmax(r))
    return {
        "n": int(r.size),
        "geomean_ratio": sm.geomean(r),
        "within_1.1": float(np.mean(r <= sm.WITHIN)),
        "median_ratio": float(np.median(r)),
        "worst_ratio": float(r[w]),
        "worst": names[w],
    }


def tables(
    ratios: dict[str, np.ndarray],
    held: FamilyPairs,
    nominal_j: float,
    runs: dict[str, list[Run]],
    labels: dict[str, str],
) -> tuple[str, dict[str, Any]]:
    """The Markdown tables and their numbers."""
    owner = np.asarray(held.motor_index)
    up = np.array([scenario_kind(s) == "up" for s in held.scenarios])
    names = [
        f"motor {owner[p]} (J x{held.motors[owner[p]].j / nominal_j:.2f}), {sm.describe(s.to_dict(), p)}"
        for p, s in enumerate(held.scenarios)
    ]
    out: dict[str, Any] = {}
    lines = [
        "| controller | pairs | geomean J/J_oracle | up | down | within 1.1x | median"
        " | worst J/J_oracle (pair) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c, r in ratios.items():
        st = {"all": pair_stats(r, names)}
        for k, m in (("up", up), ("down", ~up)):
            st[k] = pair_stats(r[m], [n for n, x in zip(names, m, strict=True) if x])
        out[c] = st
        a = st["all"]
        lines.append(
            f"| `{c}` {labels[c]} | {a['n']} | {a['geomean_ratio']:.3f} | {st['up']['geomean_ratio']:.3f} |"
            f" {st['down']['geomean_ratio']:.3f} | {a['within_1.1']:.0%} | {a['median_ratio']:.3f} |"
            f" {a['worst_ratio']:.3g} ({sm.md_cell(a['worst'])}) |"
        )
    main = "\n".join(lines)
    # per motor: the geometric mean over its conditions; the family scheduler's wins
    per_motor = {
        c: np.array([sm.geomean(r[owner == m]) for m in range(len(held.motors))]) for c, r in ratios.items()
    }
    fam = per_motor["family"]
    win = [
        "| against | motors where `family` is better (per-motor geomean) | worst motor's ratio of geomeans |",
        "|---|---|---|",
    ]
    for c, pm in per_motor.items():
        if c != "family":
            q = fam / pm
            win.append(f"| `{c}` | {np.mean(q < 1):.0%} | {q.max():.3f} (motor {int(np.argmax(q))}) |")
    out["per_motor"] = {c: pm.tolist() for c, pm in per_motor.items()}
    # by the motor's inertia (the constant the gains depend on most)
    jf = np.array([m.j / nominal_j for m in held.motors])[owner]
    bins = [(0.0, 0.9), (0.9, 1.1), (1.1, math.inf)]
    head = "| J / J0 | pairs | " + " | ".join(f"`{c}`" for c in ratios) + " |"
    by_j = [head, "|---|---|" + "---|" * len(ratios)]
    for lo, hi in bins:
        m = (jf >= lo) & (jf < hi)
        cells = " | ".join(f"{sm.geomean(r[m]):.3f}" if m.any() else "-" for r in ratios.values())
        by_j.append(f"| [{lo:g}, {hi:g}) | {int(m.sum())} | {cells} |")
    drive = sm.drive_table([r for c in ratios for r in runs[c]])
    text = "\n\n".join(
        [
            main,
            "\n".join(win),
            "Geometric mean of J / J_oracle by the motor's J:\n\n" + "\n".join(by_j),
            drive,
        ]
    )
    return text, out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.motor_family", description=__doc__.split("\n")[0])
    ap.add_argument("--family", required=True, help="a folder of agents.family.train_family")
    ap.add_argument("--motors", type=int, default=50, help="held-out motors (default 50)")
    ap.add_argument("--conditions", type=int, default=8, help="held-out conditions per motor (default 8)")
    ap.add_argument("--seed", type=int, default=1000, help="the held-out draws' seed (default 1000)")
    ap.add_argument(
        "--nominal-conditions",
        type=int,
        default=256,
        help="training conditions on the nominal motor that choose fixed-nominal (default 256)",
    )
    ap.add_argument("--out", help="also write the numbers as JSON to this file")
    a = ap.parse_args(argv)
    for flag, val in (
        ("--motors", a.motors),
        ("--conditions", a.conditions),
        ("--nominal-conditions", a.nominal_conditions),
    ):
        if val < 1:
            ap.error(f"{flag} {val}: must be >= 1")
    t_start = time.perf_counter()
    cfg, train, g_train, j_train = read_labels(a.family)
    if a.seed == cfg.seed:
        ap.error(f"--seed {a.seed}: the family was trained on this seed's draws; hold out another")
    plant = cfg.plant()
    nominal = cfg.nominal()
    fam = PhaseScheduler.load(a.family, preset=cfg.preset)
    ship = PhaseScheduler.load(preset=cfg.preset)
    held = draw_pairs(replace(cfg, conditions=a.conditions), a.motors, a.seed)

    t = time.perf_counter()
    _, j_oracle = oracle_labels(held, plant)
    log(f"J_oracle of {len(j_oracle)} held-out pairs in {time.perf_counter() - t:.0f} s")
    t = time.perf_counter()
    g_held_nom, _ = oracle_labels(held.on(nominal), plant)
    log(f"nominal-motor oracle of the held-out conditions in {time.perf_counter() - t:.0f} s")

    # fixed-nominal: training conditions on the nominal motor, their labels the candidates
    t = time.perf_counter()
    n_nom = min(a.nominal_conditions, len(train.scenarios))
    nom = FamilyPairs((nominal,), train.scenarios[:n_nom], train.seeds[:n_nom], (0,) * n_nom)
    g_nom, j_nom = oracle_labels(nom, plant)
    k_nom = best_constant(constant_objectives(nom, plant, g_nom), j_nom)
    gains_nominal = g_nom[k_nom]
    # fixed-family: the training labels' gains on the training pairs
    k_fam = best_constant(constant_objectives(train, plant, g_train, log), j_train)
    gains_family = g_train[k_fam]
    log(f"constant PIDs chosen in {time.perf_counter() - t:.0f} s")

    t = time.perf_counter()
    table = dict(zip(held.scenarios, g_held_nom, strict=True))
    runs: dict[str, list[Run]] = {c: [] for c in CONTROLLERS}
    for m, idx in held.by_motor():
        ctrls: list[tuple[str, Any]] = [
            ("family", fam),
            ("fixed-nominal", FixedController(tuple(gains_nominal))),
            ("fixed-family", FixedController(tuple(gains_family))),
            ("phase", ship),
            ("oracle-nominal", ScenarioGains(table)),
        ]
        res = evaluate(ctrls, [held.scenarios[i] for i in idx], motor_plant(plant, held.motors[m]), workers=1)
        for r in res:
            runs[r.controller].append(r)
    log(f"harness runs in {time.perf_counter() - t:.0f} s")
    # runs of each controller are in held-out pair order (motor by motor, its conditions in order)
    order = np.concatenate([idx for _, idx in held.by_motor()])
    ref = j_oracle[order]
    held_sorted = FamilyPairs(
        held.motors,
        tuple(held.scenarios[i] for i in order),
        tuple(held.seeds[i] for i in order),
        tuple(held.motor_index[i] for i in order),
    )
    ratios = {c: sm.ratios([r.objective for r in runs[c]], ref) for c in CONTROLLERS}

    def fmt(g: np.ndarray) -> str:
        return "(" + ", ".join(f"{x:.4g}" for x in g) + ")"

    labels = {
        "family": "",
        "fixed-nominal": fmt(gains_nominal),
        "fixed-family": fmt(gains_family),
        "phase": "(shipped)",
        "oracle-nominal": "",
    }
    text, numbers = tables(ratios, held_sorted, nominal.j, runs, labels)
    print(
        f"{a.motors} held-out motors (seed {a.seed}; J, Ra, La {cfg.draw} within ±{cfg.spread:.0%} of"
        f" nominal) x {a.conditions} conditions; J_oracle: the GA oracle on each motor's plant.\n"
    )
    print(text)
    seconds = time.perf_counter() - t_start
    print(f"\n{seconds:.0f} s in all")
    if a.out:
        body = {
            "family": a.family,
            "seed": a.seed,
            "motors": a.motors,
            "conditions": a.conditions,
            "gains": {"fixed-nominal": gains_nominal.tolist(), "fixed-family": gains_family.tolist()},
            "summary": numbers,
            "seconds": round(seconds, 1),
        }
        with open(a.out, "w") as f:
            json.dump(body, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
