"""Schedule-oracle quality: the schedule oracle against an independent optimiser on the same schedules.

    python -m benchmarks.schedule_quality [--n 20] [--seed 7] [--preset realistic] [--workers 2]

For the steps of ``dcmotor bench --scenarios heldout:N:SEED``, J_schedule (the schedule oracle of
``bench --references schedule``: CMA-ES from the GA oracle's constant gains, tuned here, with the
bench's seeds; ``agents.schedule``) is compared with J_DE: scipy's differential evolution over the
same coordinates (``phases`` gain sets in the env's action box, 3 x phases numbers; population 20 x
dimensions, 300 generations, Sobol start, nothing from the oracle in it), then Nelder-Mead from its
best point, on the same fitness (``agents.schedule.ScheduleFitness``). Prints the geometric mean of
J_schedule / J_DE, the share within 1.10x, the worst ratio and its condition, split into upward and
downward steps, and each one's geometric mean against the constant oracle (J / J_oracle), so that a
reader sees whether both optimisers find the schedules' gain over constant gains.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from agents.schedule import ScheduleConfig, ScheduleFitness, tune_schedules
from dcmotor_env.actions import ActionMap
from dcmotor_env.evaluation import scenario_kind
from dcmotor_env.params import PlantConfig, get_preset
from dcmotor_env.scenario import Scenario
from experiments.summary import ratio_figures


def de_schedule(scenario: Scenario, plant: PlantConfig, phases: int, seed: int) -> float:
    """J_DE of one step: differential evolution over its schedule, then Nelder-Mead."""
    from scipy.optimize import differential_evolution, minimize

    fit = ScheduleFitness([scenario], plant, phases, ActionMap())
    d = 3 * fit.width

    def many(u: np.ndarray) -> np.ndarray:  # scipy passes (D, S)
        x = np.ascontiguousarray(np.atleast_2d(np.asarray(u).T)).reshape(-1, fit.width, 3)
        return fit(np.zeros(x.shape[0], dtype=np.int64), x)

    de = differential_evolution(
        many,
        [(-1.0, 1.0)] * d,
        seed=seed,
        popsize=20,
        maxiter=300,
        tol=0.0,
        polish=False,
        init="sobol",
        updating="deferred",
        vectorized=True,
    )

    def one(u: np.ndarray) -> float:
        return float(many(np.clip(np.asarray(u, dtype=np.float64), -1.0, 1.0)[:, None])[0])

    simplex = de.x + np.vstack([np.zeros(d), 0.02 * np.eye(d)])
    nm = minimize(one, de.x, method="Nelder-Mead", options={"initial_simplex": simplex, "xatol": 1e-5})
    return float(min(nm.fun, de.fun))


def run(n: int, seed: int, preset: str, workers: int = 2, bench_seed: int = 0) -> dict[str, Any]:
    from joblib import delayed

    from dcmotor_env.procs import parallel
    from experiments.bench import parse_scenarios

    plant = get_preset(preset)
    scs = parse_scenarios(f"heldout:{n}:{seed}").scenarios
    cfg = ScheduleConfig()
    res = tune_schedules(
        scs, plant, config=cfg, seeds=[np.random.SeedSequence([bench_seed, 17, i]) for i in range(n)]
    )
    j_s = np.array([r.objective for r in res])
    j_c = np.array([r.constant_objective for r in res])
    j_de = np.array(
        parallel(workers)(delayed(de_schedule)(s, plant, cfg.phases, i) for i, s in enumerate(scs))
    )
    up = np.array([scenario_kind(s) == "up" for s in scs])
    out = ratio_figures(j_s, j_de, up)
    for k, m in (("all", np.ones(n, bool)), ("up", up), ("down", ~up)):
        if k in out:
            out[k]["geomean_schedule_over_oracle"] = float(np.exp(np.mean(np.log(j_s[m] / j_c[m]))))
            out[k]["geomean_de_over_oracle"] = float(np.exp(np.mean(np.log(j_de[m] / j_c[m]))))
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--preset", default="realistic", choices=["paper", "realistic"])
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    for flag, val, lo in (("--n", args.n, 1), ("--seed", args.seed, 0), ("--workers", args.workers, 1)):
        if val < lo:
            ap.exit(2, f"{ap.prog}: {flag} {val}: must be an int >= {lo}\n")
    fig = run(args.n, args.seed, args.preset, args.workers)
    print(f"J_schedule / J_DE on heldout:{args.n}:{args.seed} ({args.preset}), and both against J_oracle")
    for k, f in fig.items():
        print(
            f"{k:>4}: n {f['n']:3d}  geomean {f['geomean_ratio']:.4f}  within 1.10x {f['within_1.10']:.1%}"
            f"  worst {f['worst_ratio']:.3f} (condition {f['worst_condition']})"
            f"  J_schedule/J_oracle {f['geomean_schedule_over_oracle']:.3f}"
            f"  J_DE/J_oracle {f['geomean_de_over_oracle']:.3f}"
        )
    return fig


if __name__ == "__main__":
    main()
