"""An optimiser independent of the labeller for constant gains: differential evolution, then Nelder-Mead.

The yardstick of the labeller and the GA oracle (``dcmotor label``'s audit, ``benchmarks.label_quality``):
the same objective and search space (the env's action box), a different search. Eq. 21's optima are
narrow ridges (a 0.5 % change of one gain doubles J on a typical realistic step), so one run of
differential evolution can end on the wrong one: the reference is the best of ``DE_SEEDS`` runs from
independent seeds, polished by Nelder-Mead.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from agents.ga import Fitness
from dcmotor_env.actions import ActionMap
from dcmotor_env.params import PlantConfig
from dcmotor_env.procs import parallel
from dcmotor_env.scenario import Scenario

#: differential evolution settings of the reference ("generous": about 27,000 evaluations per condition)
DE_SETTINGS: dict[str, Any] = {
    "popsize": 30,
    "maxiter": 300,
    "tol": 0.0,
    "polish": False,
    "init": "sobol",
    "updating": "deferred",
    "vectorized": True,
}
#: independent differential-evolution runs per condition (the best one is polished)
DE_SEEDS = 2


def reference_optimum(
    scenario: Scenario,
    plant: PlantConfig,
    seed: int,
    weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
    stable_only: bool = True,
    seeds: int = DE_SEEDS,
) -> tuple[float, np.ndarray]:
    """J_best and its gains: the best of ``seeds`` differential-evolution runs over the env's action box
    (seeds ``seed``, ``seed + 1_000_003``, ...), then Nelder-Mead from it; with ``stable_only`` over the
    gains whose closed loop is stable (``GAConfig.stable_only``)."""
    from scipy.optimize import differential_evolution, minimize

    amap = ActionMap()
    fit = Fitness([scenario], plant, amap, weights, 1, stable_only)

    def many(u: np.ndarray) -> np.ndarray:  # scipy passes (3, S)
        return fit(np.ascontiguousarray(np.atleast_2d(np.asarray(u).T)))

    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds = {seeds!r}: must be an int >= 1")
    runs = [
        differential_evolution(many, [(-1.0, 1.0)] * 3, seed=seed + 1_000_003 * k, **DE_SETTINGS)
        for k in range(seeds)
    ]
    de = min(runs, key=lambda r: float(r.fun))

    def one(u: np.ndarray) -> float:
        return float(fit(np.clip(np.asarray(u, dtype=np.float64)[None], -1.0, 1.0))[0])

    simplex = de.x + np.vstack([np.zeros(3), 0.02 * np.eye(3)])
    nm = minimize(one, de.x, method="Nelder-Mead", options={"initial_simplex": simplex, "xatol": 1e-5})
    u = np.clip(nm.x, -1.0, 1.0) if nm.fun < de.fun else de.x
    return float(min(nm.fun, de.fun)), amap.to_gains(u)


def reference_many(
    scs: Sequence[Scenario],
    plant: PlantConfig,
    workers: int,
    stable_only: bool = True,
    seeds: int = DE_SEEDS,
) -> list[tuple[float, np.ndarray]]:
    from joblib import delayed

    par = parallel(workers)
    return list(
        par(
            delayed(reference_optimum)(s, plant, i, stable_only=stable_only, seeds=seeds)
            for i, s in enumerate(scs)
        )
    )
