"""Held-out closed-loop quality of the learned controllers (issue: LSTM). Prints a table.

    python -m experiments.heldout --data data/paper-1000 [--controllers lstm,ann,ppo,sac] [--n-fit 100]

The held-out conditions are the dataset's test split (never used for training or model selection). Rows:
the GA oracle (its labels: constant gains tuned on each test condition itself), the best single fixed-gain
PID (the one gain set, among the GA labels of the training conditions, with the lowest median objective on
``--n-fit`` training conditions), the LSTM and the ANN in closed loop through the env. Objective: eq. 21.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from agents.fixed import FixedController
from agents.registry import display_name, make_controller
from dcmotor_env import Scenario, simulate
from experiments.dataset import LabelDataset
from experiments.evaluate import objectives


def best_fixed_gains(ds: LabelDataset, train: np.ndarray, n_fit: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    fit = rng.choice(train, size=min(n_fit, train.size), replace=False)
    cands = ds.gains[train]
    scs = [Scenario(*ds.conditions[i], 1.5) for i in fit]
    scores = np.empty(len(cands))
    for k, g in enumerate(cands):
        r = simulate(
            scs,
            np.tile(g, (len(scs), 1)),
            preset=ds.preset,
            batch=True,
            record="none",
            features=False,
            stats="objective",
        )
        scores[k] = np.median(r.objective)
    return cands[int(np.argmin(scores))]


def summary(j: np.ndarray) -> dict[str, float]:
    q1, med, q3 = np.percentile(j, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "mean": float(np.mean(j))}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument(
        "--controllers",
        default="lstm,ann",
        help="comma-separated registry names (NAME=PATH for another artifact), e.g. lstm,ann,ppo,sac",
    )
    ap.add_argument("--n-fit", type=int, default=100)
    ap.add_argument("--split-seed", type=int, default=0)
    args = ap.parse_args(argv)
    ds = LabelDataset.load(args.data)
    split = ds.split(args.split_seed)
    test = split.test
    scs = [Scenario(*ds.conditions[i], 1.5) for i in test]
    up = ds.conditions[test, 1] > ds.conditions[test, 0]
    rows = {"ga-oracle": ds.arrays["objective"][test]}
    g_fixed = best_fixed_gains(ds, split.train, args.n_fit)
    rows["fixed (best single)"] = objectives(FixedController(tuple(g_fixed)), scs, ds.preset)
    for spec in args.controllers.split(","):
        rows[display_name(spec)] = objectives(make_controller(spec, ds.preset), scs, ds.preset)
    print(f"held-out: {len(test)} test conditions of {args.data} ({int(up.sum())} upward steps)")
    print(f"best single fixed gains: {np.array2string(g_fixed, precision=4)}")
    print(
        f"{'controller':>20} {'median':>9} {'IQR':>19} {'median up':>10} {'median down':>12} {'/oracle':>8}"
    )
    oracle = np.median(rows["ga-oracle"])
    out = {}
    for name, j in rows.items():
        s = summary(j)
        out[name] = {**s, "median_up": float(np.median(j[up])), "median_down": float(np.median(j[~up]))}
        print(
            f"{name:>20} {s['median']:9.4f} [{s['q1']:8.4f}, {s['q3']:8.4f}] {np.median(j[up]):10.4f}"
            f" {np.median(j[~up]):12.4f} {s['median'] / oracle:8.2f}"
        )
    print(json.dumps({"fixed_gains": g_fixed.tolist(), **out}))
    return out


if __name__ == "__main__":
    main()
