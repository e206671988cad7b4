"""Genetic-algorithm tuning of constant PID gains per operating condition (the paper's labels, Section V.G).

The GA searches the env's action coordinates ``u`` in [-1, 1]^3, decoded to (Kp, Ki, Kd) by the env's
action map (log-spaced within the gain bounds, ``dcmotor_env.actions``), so that the narrow stable region
(Kd below about 0.05) is as easy to find as the rest. Fitness is the shared eq.-21 objective
(``dcmotor_env.metrics``) on the shared kernel, a whole population per kernel call, streaming only the
eq.-21 terms (no trace). Diverging rollouts get the finite divergence penalty, so a population that mostly
diverges still ranks.

Two engines, the same operators and defaults:

* ``"pygad"`` (default): pygad with ``fitness_batch_size`` = population. Selection: tournament of 3;
  crossover: uniform, probability 0.9; mutation: each gene with probability 0.3 gets a uniform offset in
  [-s, s], s shrinking geometrically from 0.8 to 0.02 over the run (explore, then refine; a fixed step
  left a third of the seeds in a local optimum twice as bad on Trials 1-2); the result is clipped into
  the box; elitism: the best 2 survive; 20 parents mate.
* ``"vectorized"``: the same scheme in numpy over many conditions at once (one kernel call per
  generation for all of them), for labelling throughput; pygad's own bookkeeping costs about as much as
  the simulation of a small population.

Every condition is seeded from its own ``np.random.SeedSequence``; neither engine touches the global
``np.random`` or ``random`` state (pygad 3.x keeps its generators per instance; ``tune`` also restores
the global states in case a pygad version does not).
"""

from __future__ import annotations

import math
import random
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from dcmotor_env import metrics as mt
from dcmotor_env.actions import ActionMap
from dcmotor_env.batch import MotorBatch
from dcmotor_env.controller import GainController
from dcmotor_env.evaluation import scenario_kind
from dcmotor_env.params import GainBounds, PlantConfig, get_preset
from dcmotor_env.plant import closed_loop_stable, limits_free
from dcmotor_env.scenario import Scenario, as_scenario

ENGINES = ("pygad", "vectorized")


#: the largest GA settings ``GAConfig`` accepts (the labeller's: population 50, 50 generations, 1-3 restarts)
GA_LIMITS = {"population": 100_000, "generations": 100_000, "restarts": 1_000, "polish": 100_000}


def _check_hops(hops: object) -> tuple[tuple[float, int, int], ...]:
    """``GAConfig.hops`` as a tuple of (radius, points, starts), or a ValueError naming the rule."""
    rule = (
        "must be (radius, points, starts) triples: radius in (0, 1], points in [1, 100000], starts in"
        " [1, points]"
    )
    try:
        out = tuple((float(r), p, k) for r, p, k in hops)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        raise ValueError(f"GAConfig.hops = {hops!r}: {rule}") from None
    for r, p, k in out:
        ok_int = all(isinstance(x, int) and not isinstance(x, bool) for x in (p, k))
        if not (math.isfinite(r) and 0.0 < r <= 1.0 and ok_int and 1 <= p <= 100_000 and 1 <= k <= p):
            raise ValueError(f"GAConfig.hops = {hops!r}: {rule}")
    return out


@dataclass(frozen=True)
class GAConfig:
    """GA settings (defaults: population 50, 50 generations, as the paper's labelling)."""

    population: int = 50
    generations: int = 50
    parents_mating: int | None = None  # default: 40 % of the population (20 of 50)
    tournament: int = 3
    crossover_probability: float = 0.9
    mutation_probability: float = 0.3
    mutation_step: float = 0.8
    mutation_step_final: float = 0.02
    elitism: int = 2
    engine: str = "pygad"
    #: local polish after the GA: Nelder-Mead (in action coordinates) from the ``polish`` best distinct
    #: points the GA evaluated (0: off); distinct = more than ``polish_separation`` apart in every
    #: coordinate's max norm; ``polish_step`` is the initial simplex edge
    polish: int = 0
    polish_iterations: int = 60
    polish_step: float = 0.1
    polish_separation: float = 0.25
    #: independent GA + polish runs per condition (each from its own seed); the best result is kept
    restarts: int = 1
    #: gain sets (Kp, Ki, Kd) placed in every initial population in place of its last Sobol points: a
    #: library of the basins where eq. 21's optima lie, so a short GA does not miss one it never sampled
    seed_points: tuple[tuple[float, float, float], ...] = ()
    #: only gains whose closed loop is stable, on a plant without supply or current limit
    #: (``dcmotor_env.plant.closed_loop_stable``, exact there but for an encoder's quantum; with a limit
    #: the loop chatters at it instead, and the objective alone decides): a condition whose search ends
    #: on an unstable loop, one growing too slowly to reach the speed limit within the horizon, is
    #: searched again (same seeds) with unstable gains counted as diverging. The second search only where
    #: needed, so that every other condition keeps exactly the unconstrained search's result
    stable_only: bool = False
    #: basin hops after the restarts, in turn, on every condition but an upward step: for each
    #: (radius, points, starts), the ``points`` points of a fixed Sobol design in the box of half-width
    #: ``radius`` (action coordinates) around the best gains, Nelder-Mead from the ``starts`` best
    #: distinct of them, then a compass search. On a drive's braking steps eq. 21's optimum is one of a
    #: chain of narrow basins a few hundredths apart, separated by walls several times higher, that a
    #: local search from one of them does not cross; on upward steps the polish already lands within
    #: 1.10x of differential evolution (docs/results/labels.md)
    hops: tuple[tuple[float, int, int], ...] = ()

    def __post_init__(self) -> None:
        o = "GAConfig"
        if self.parents_mating is None and isinstance(self.population, int):
            object.__setattr__(self, "parents_mating", max(2, round(0.4 * self.population)))
        for name, lo in (("population", 4), ("generations", 1), ("parents_mating", 2), ("tournament", 1)):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or val < lo:
                raise ValueError(f"{o}.{name} = {val!r}: must be an int >= {lo}")
        for name, hi in GA_LIMITS.items():  # refused before any allocation or a run of centuries
            val = getattr(self, name)
            if isinstance(val, int) and val > hi:
                raise ValueError(f"{o}.{name} = {val!r}: must be at most {hi}")
        assert self.parents_mating is not None
        if self.parents_mating > self.population:
            raise ValueError(f"{o}.parents_mating = {self.parents_mating}: must be <= population")
        if not (isinstance(self.elitism, int) and 0 <= self.elitism < self.population):
            raise ValueError(f"{o}.elitism = {self.elitism!r}: must be an int in [0, population)")
        for name in ("crossover_probability", "mutation_probability"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and 0.0 <= val <= 1.0):
                raise ValueError(f"{o}.{name} = {val!r}: must be in [0, 1]")
        if not (isinstance(self.mutation_step, (int, float)) and 0.0 < self.mutation_step <= 2.0):
            raise ValueError(f"{o}.mutation_step = {self.mutation_step!r}: must be in (0, 2]")
        if not (isinstance(self.mutation_step_final, (int, float)) and 0.0 < self.mutation_step_final <= 2.0):
            raise ValueError(f"{o}.mutation_step_final = {self.mutation_step_final!r}: must be in (0, 2]")
        if self.engine not in ENGINES:
            raise ValueError(f"{o}.engine = {self.engine!r}: must be one of {ENGINES}")
        for name, lo in (("polish", 0), ("polish_iterations", 1), ("restarts", 1)):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or val < lo:
                raise ValueError(f"{o}.{name} = {val!r}: must be an int >= {lo}")
        try:
            pts = tuple(tuple(float(g) for g in q) for q in self.seed_points)
        except (TypeError, ValueError):
            pts = ((),)
        if any(len(q) != 3 or not all(math.isfinite(g) and g >= 0.0 for g in q) for q in pts):
            raise ValueError(
                f"{o}.seed_points = {self.seed_points!r}: must be gain sets of 3 finite numbers >= 0"
            )
        if len(pts) >= self.population:
            raise ValueError(
                f"{o}.seed_points: {len(pts)} gain sets: must be fewer than population ({self.population})"
            )
        object.__setattr__(self, "seed_points", pts)
        if not isinstance(self.stable_only, bool):
            raise ValueError(f"{o}.stable_only = {self.stable_only!r}: must be a bool")
        object.__setattr__(self, "hops", _check_hops(self.hops))
        for name in ("polish_step", "polish_separation"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not 0.0 < val <= 1.0:
                raise ValueError(f"{o}.{name} = {val!r}: must be in (0, 1]")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["seed_points"] = [list(q) for q in self.seed_points]  # as JSON reads it back
        if not self.stable_only:  # absent, as before the option: the config hashes of older datasets hold
            del d["stable_only"]
        if self.hops:
            d["hops"] = [list(h) for h in self.hops]
        else:  # likewise without hops (the paper preset's labeller)
            del d["hops"]
        return d

    def step_at(self, generation: int) -> float:
        """Mutation step for ``generation`` (0-based): geometric from mutation_step to mutation_step_final."""
        if self.generations <= 1:
            return float(self.mutation_step)
        f = generation / (self.generations - 1)
        return float(self.mutation_step * (self.mutation_step_final / self.mutation_step) ** f)


@dataclass
class GAResult:
    """Best constant gains found, their objective, and ``history[g]``: the best objective in population g
    (g = 0 is the initial population, so ``generations + 1`` entries)."""

    gains: np.ndarray
    objective: float
    history: np.ndarray = field(repr=False)
    evaluations: int = 0


class Fitness:
    """Eq.-21 objective of a population of gain sets on one scenario (or one per condition)."""

    def __init__(
        self,
        scenarios: Sequence[Scenario],
        plant: PlantConfig,
        action_map: ActionMap,
        weights: Sequence[float],
        population: int,
        stable_only: bool = False,
    ) -> None:
        self.scenarios = list(scenarios)
        self.n_sub = self.scenarios[0].grid(plant)[1]
        if any(s.grid(plant)[1] != self.n_sub for s in self.scenarios):
            raise ValueError("conditions tuned together must share one duration")
        self.population = population
        self.action_map = action_map
        self.weights = np.asarray(mt.check_weights(weights))
        self.plant = plant
        self.stable_only = stable_only and limits_free(plant)
        self._batches: dict[int, MotorBatch] = {}
        self._start: MotorBatch | None = None
        self.evaluations = 0

    def _run(self, cond: np.ndarray, gains: np.ndarray, keep: bool) -> MotorBatch:
        """A batch with motor i on condition ``cond[i]``, run with ``gains[i]`` over the horizon; ``keep``
        caches it for the next call of its size (the GA's few sizes; the local search's shrinking
        batches come in hundreds of sizes, and building a batch costs far less than running it)."""
        n = cond.size
        mb = self._batches.get(n)
        if mb is None:
            mb = MotorBatch(self.plant, n, stats="objective")
            if keep:
                self._batches[n] = mb
        if mb.noisy:  # reset keys the sensor noise by the motor index
            mb.reset([self.scenarios[int(c)] for c in cond])
        else:
            if self._start is None:  # reset once: reading the scenarios was a third of the labeller's time
                self._start = MotorBatch(self.plant, len(self.scenarios), stats="objective")
                self._start.reset(self.scenarios)
            mb.restart_from(self._start, cond)
        mb.advance(gains, self.n_sub)
        self.evaluations += n
        return mb

    def _score(self, mb: MotorBatch, gains: np.ndarray) -> np.ndarray:
        j = mb.objective(self.weights)
        if self.stable_only:
            j = np.where(closed_loop_stable(self.plant, gains), j, mt.DIVERGENCE_PENALTY)
        return j

    def __call__(self, u: np.ndarray) -> np.ndarray:
        """``u`` (C * k, 3) action coordinates, k per condition -> objective (C * k,)."""
        per, rem = divmod(u.shape[0], len(self.scenarios))
        if rem:
            raise ValueError(
                f"{u.shape[0]} solutions do not split evenly over {len(self.scenarios)} conditions"
            )
        gains = self.action_map.to_gains(u)
        return self._score(self._run(np.repeat(np.arange(len(self.scenarios)), per), gains, True), gains)

    def pairs(self, cond: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Objective of point ``u[i]`` on condition ``cond[i]`` (any number of points per condition)."""
        gains = self.action_map.to_gains(np.clip(u, -1.0, 1.0))
        return self._score(self._run(np.asarray(cond, dtype=np.int64), gains, False), gains)


#: The paper preset's basins of eq. 21 (Kp, Ki, Kd): the 6 k-means centres, in action coordinates, of the
#: optima differential evolution found on 100 conditions of a ``--seed 780`` dataset, a calibration set no
#: benchmark or dataset of the repo uses, over any gains of the box (the last one is just past the stability
#: edge; ``stable_only`` searches drop it). Made by
#: ``python -m benchmarks.label_quality --n 100 --seed 780 --library 6 --reference any``.
LABELLER_LIBRARY: tuple[tuple[float, float, float], ...] = (
    (4.206, 10.0, 0.00578),
    (1.598, 10.0, 0.003068),
    (10.0, 0.0, 0.008296),
    (0.1148, 10.0, 0.0003312),
    (10.0, 9.862, 0.008202),
    (3.456, 10.0, 0.05243),
)

#: The labeller (``dcmotor label``, ``ga-oracle``, ``gain-table``): a short vectorised GA from a Sobol start
#: that includes the library, Nelder-Mead from its 6 best distinct points, a compass search with bound
#: moves, twice from independent seeds; only gains with a stable closed loop (``stable_only``).
#: ``python -m benchmarks.label_quality`` measures it against differential evolution.
LABELLER = GAConfig(
    population=32,
    generations=3,
    engine="vectorized",
    polish=6,
    polish_step=0.05,
    restarts=2,
    seed_points=LABELLER_LIBRARY,
    stable_only=True,
)


#: A drive's basins (plants with a supply or current limit): the 24 k-means centres of the optima that
#: differential evolution (the best of two seeds, polished) found on 100 realistic conditions of a
#: ``--seed 780`` dataset, over any gains of the box. On a drive eq. 21's optima are narrow ridges (a
#: 0.5 % change of one gain doubles J on a typical step) in several nearby basins, so the library is
#: larger and the polish starts closer together (``polish_separation``) than on the ideal amplifier.
#: Made by ``python -m benchmarks.label_quality --preset realistic --n 100 --seed 780 --library 24``.
DRIVE_LIBRARY: tuple[tuple[float, float, float], ...] = (
    (0.5914, 5.967, 0.001307),
    (1.26, 9.549, 0.002111),
    (0.4326, 9.732, 0.001064),
    (0.6008, 7.146, 0.001251),
    (0.7744, 7.944, 0.001662),
    (0.2212, 8.772, 0.0008121),
    (1.62e-06, 0.5026, 2.098e-07),
    (0.2769, 9.89, 0.000877),
    (0.7339, 4.668, 0.001567),
    (0.3311, 9.862, 0.0009538),
    (0.8334, 5.625, 0.001749),
    (0.2635, 2.911, 0.0006686),
    (0.1765, 9.919, 0.0006513),
    (0.4651, 4.476, 0.001077),
    (0.1307, 6.292, 0.0006588),
    (0.6452, 8.156, 0.001444),
    (0.5278, 9.872, 0.001181),
    (0.5063, 7.686, 0.001207),
    (0.2197, 9.942, 0.0007473),
    (0.5677, 9.409, 0.001323),
    (1.344, 9.886, 0.002607),
    (0.161, 7.233, 0.0007125),
    (1.052, 6.665, 0.00212),
    (0.9077, 6.464, 0.001865),
)

#: The labeller on a drive (``labeller``): the same search from the drive's library, its polish from
#: points 0.1 apart instead of 0.25, then two basin hops (48 points in a box of half-width 0.12, 32 in
#: one of 0.06) on every condition but an upward step.
DRIVE_LABELLER = replace(
    LABELLER, seed_points=DRIVE_LIBRARY, polish_separation=0.1, hops=((0.12, 48, 3), (0.06, 32, 2))
)


def labeller(plant: str | PlantConfig) -> GAConfig:
    """The labeller's settings for ``plant``: ``LABELLER`` on an ideal amplifier (no supply or current
    limit), ``DRIVE_LABELLER`` on a drive. ``dcmotor label``, the ``ga-oracle`` and the schedule oracle
    use it; ``python -m benchmarks.label_quality --preset P`` measures it on either."""
    return LABELLER if limits_free(get_preset(plant)) else DRIVE_LABELLER


def distinct_best(u: np.ndarray, j: np.ndarray, k: int, separation: float) -> list[int]:
    """Indices of up to ``k`` best points of ``u`` (T, 3) by ``j``, each more than ``separation`` from the
    others chosen (max norm): starts in different basins for the local search."""
    chosen: list[int] = []
    for i in np.argsort(j, kind="stable"):
        if all(np.max(np.abs(u[i] - u[c])) > separation for c in chosen):
            chosen.append(int(i))
            if len(chosen) == k:
                break
    return chosen


def nelder_mead_many(
    fit: Fitness, cond: np.ndarray, u0: np.ndarray, j0: np.ndarray, step: float, iterations: int
) -> tuple[np.ndarray, np.ndarray]:
    """Nelder-Mead from each start ``u0[m]`` on condition ``cond[m]``, all simplices advanced together
    (one kernel call for every reflection, one for every expansion/contraction, one for the shrinks).
    Points are clipped into the box. Standard coefficients (1, 2, 0.5, 0.5); stops when a simplex is
    smaller than 2e-4 in action units or after ``iterations``."""
    m_n, n = u0.shape
    x = np.empty((m_n, n + 1, n))
    f = np.empty((m_n, n + 1))
    x[:, 0], f[:, 0] = u0, j0
    for i in range(n):  # the first simplex steps inwards at a bound
        p = u0.copy()
        p[:, i] = np.where(p[:, i] + step <= 1.0, p[:, i] + step, p[:, i] - step)
        x[:, i + 1] = p
    f[:, 1:] = fit.pairs(np.repeat(cond, n), x[:, 1:].reshape(-1, n)).reshape(m_n, n)
    rows = np.arange(m_n)
    for _ in range(iterations):
        order = np.argsort(f, axis=1, kind="stable")
        x, f = x[rows[:, None], order], f[rows[:, None], order]
        act = np.nonzero(np.max(np.abs(x[:, 1:] - x[:, :1]), axis=(1, 2)) > 2e-4)[0]
        if act.size == 0:
            break
        xo, xw = x[act, :n].mean(axis=1), x[act, n]
        xr = np.clip(2.0 * xo - xw, -1.0, 1.0)
        fr = fit.pairs(cond[act], xr)
        f1, fn, fw = f[act, 0], f[act, n - 1], f[act, n]
        expand, contract = fr < f1, fr >= fn
        outside = contract & (fr < fw)
        x2 = np.where(
            expand[:, None],
            np.clip(xo + 2.0 * (xr - xo), -1.0, 1.0),
            np.where(outside[:, None], xo + 0.5 * (xr - xo), xo + 0.5 * (xw - xo)),
        )
        need = expand | contract
        f2 = np.full(act.size, np.inf)
        if need.any():
            f2[need] = fit.pairs(cond[act[need]], x2[need])
        take2 = (expand & (f2 < fr)) | (contract & (f2 < np.minimum(fr, fw)))
        taker = ~take2 & ~contract
        new_x = np.where(take2[:, None], x2, np.where(taker[:, None], xr, xw))
        new_f = np.where(take2, f2, np.where(taker, fr, fw))
        x[act, n], f[act, n] = new_x, new_f
        shrink = act[contract & ~take2]
        if shrink.size:
            x[shrink, 1:] = x[shrink, :1] + 0.5 * (x[shrink, 1:] - x[shrink, :1])
            f[shrink, 1:] = fit.pairs(np.repeat(cond[shrink], n), x[shrink, 1:].reshape(-1, n)).reshape(-1, n)
    best = np.argmin(f, axis=1)
    return x[rows, best], f[rows, best]


def compass_many(
    fit: Fitness, cond: np.ndarray, u0: np.ndarray, j0: np.ndarray, step: float, min_step: float = 5e-4
) -> tuple[np.ndarray, np.ndarray]:
    """Coordinate (compass) search from each ``u0[m]``, all together: try +-step along each axis and, at
    first, each coordinate moved onto its bound (optima often sit on a gain bound, where a simplex
    flattens); move to the best improvement, else halve the step, until ``min_step``."""
    m_n, n = u0.shape
    u, j = u0.copy(), j0.copy()
    h = np.full(m_n, float(step))
    dirs = np.vstack([np.eye(n), -np.eye(n)])
    snap = np.repeat(u[:, None, :], 2 * n, axis=1)
    for i in range(n):
        snap[:, i, i], snap[:, n + i, i] = 1.0, -1.0
    first = True
    while True:
        act = np.nonzero(h >= min_step)[0]
        if act.size == 0:
            break
        cand = np.clip(u[act, None, :] + h[act, None, None] * dirs[None], -1.0, 1.0)
        if first:
            cand = np.concatenate([cand, snap[act]], axis=1)
            first = False
        k = cand.shape[1]
        jc = fit.pairs(np.repeat(cond[act], k), cand.reshape(-1, n)).reshape(act.size, k)
        b = np.argmin(jc, axis=1)
        jb = jc[np.arange(act.size), b]
        better = jb < j[act]
        u[act[better]] = cand[np.arange(act.size), b][better]
        j[act[better]] = jb[better]
        h[act[~better]] *= 0.5
    return u, j


def polish_many(
    fit: Fitness, archive_u: Sequence[np.ndarray], archive_j: Sequence[np.ndarray], cfg: GAConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Best point per condition after Nelder-Mead from the ``cfg.polish`` best distinct points of its
    archive (every point the GA evaluated for it); the archive's best if that is better."""
    cond, starts, j0 = [], [], []
    for c, (u, j) in enumerate(zip(archive_u, archive_j, strict=True)):
        for i in distinct_best(u, j, cfg.polish, cfg.polish_separation):
            cond.append(c)
            starts.append(u[i])
            j0.append(j[i])
    ci = np.array(cond, dtype=np.int64)
    u_p, j_p = nelder_mead_many(
        fit, ci, np.array(starts), np.array(j0), cfg.polish_step, cfg.polish_iterations
    )
    c_n = len(archive_u)
    best_u = np.array([u[int(np.argmin(j))] for u, j in zip(archive_u, archive_j, strict=True)])
    best_j = np.array([float(np.min(j)) for j in archive_j])
    for m in range(ci.size):  # in start order: ties keep the earlier (better-ranked) start
        if j_p[m] < best_j[ci[m]]:
            best_u[ci[m]], best_j[ci[m]] = u_p[m], j_p[m]
    assert best_u.shape[0] == c_n
    return compass_many(fit, np.arange(c_n), best_u, best_j, 0.02, 1e-4)


def basin_hop(
    fit: Fitness, best: list[GAResult], radius: float, points: int, starts: int, iterations: int
) -> list[GAResult]:
    """``best`` (the result on each of ``fit``'s conditions) after a basin hop (``GAConfig.hops``) on
    every condition but an upward step: a condition's result where the hop finds lower J."""
    cond = np.array([c for c, sc in enumerate(fit.scenarios) if scenario_kind(sc) != "up"], dtype=np.int64)
    best = list(best)
    if cond.size == 0:
        return best
    # a fixed design (seed 0): no draw from any condition's stream, the same for every grouping
    design = sobol(points, 0) * 2.0 - 1.0
    amap = fit.action_map
    u0 = amap.to_action(np.array([best[c].gains for c in cond]), dtype=np.float64)
    j0 = np.array([best[c].objective for c in cond])
    cand = np.clip(u0[:, None, :] + radius * design[None], -1.0, 1.0)
    jc = fit.pairs(np.repeat(cond, points), cand.reshape(-1, 3)).reshape(cond.size, -1)
    m_i, p_i = [], []
    for m in range(cond.size):
        for i in distinct_best(cand[m], jc[m], starts, 0.02):
            m_i.append(m)
            p_i.append(i)
    mi, pi = np.array(m_i, dtype=np.int64), np.array(p_i, dtype=np.int64)
    u_p, j_p = nelder_mead_many(fit, cond[mi], cand[mi, pi], jc[mi, pi], 0.02, iterations)
    u, j = u0.copy(), j0.copy()
    for q in range(mi.size):  # in rank order: ties keep the better-ranked start
        if j_p[q] < j[mi[q]]:
            u[mi[q]], j[mi[q]] = u_p[q], j_p[q]
    u, j = compass_many(fit, cond, u, j, 0.01, 1e-4)
    for m, c in enumerate(cond):
        if j[m] < best[c].objective:
            b = best[c]
            best[c] = GAResult(amap.to_gains(u[m]), float(j[m]), b.history, b.evaluations)
    return best


def sobol(n: int, seed: int | np.random.Generator) -> np.ndarray:
    """The first ``n`` points of a scrambled 3-D Sobol sequence in [0, 1)^3: ``qmc.Sobol.random(n)``,
    drawn as the next power of 2 and cut, so that a count that is not one (still well spread) raises no
    warning. A ``warnings.catch_warnings`` block here instead reset Python's once-per-message registry
    on every call, so that each ``tune`` printed the same GainBoxWarning again."""
    from scipy.stats import qmc

    return qmc.Sobol(3, scramble=True, seed=seed).random_base2(max(0, (n - 1).bit_length()))[:n]


def child(ss: np.random.SeedSequence, k: int) -> np.random.SeedSequence:
    """Child ``k`` of ``ss``, as a fresh ``ss``'s ``spawn`` would make it, without advancing any counter."""
    return np.random.SeedSequence(ss.entropy, spawn_key=(*ss.spawn_key, k), pool_size=ss.pool_size)


def initial_population(rng: np.random.Generator, p: int) -> np.ndarray:
    """``p`` points spread over the action box: a scrambled Sobol sequence (better coverage of the few
    basins than uniform draws), seeded from ``rng``."""
    # scipy spawns a child of the Generator's SeedSequence (advancing its spawn counter, so a second run
    # from the same SeedSequence object would differ): give it a fresh copy to spawn from
    sq = rng.bit_generator.seed_seq
    assert isinstance(sq, np.random.SeedSequence)
    fresh = np.random.SeedSequence(sq.entropy, spawn_key=sq.spawn_key, pool_size=sq.pool_size)
    return sobol(p, np.random.Generator(type(rng.bit_generator)(fresh))) * 2.0 - 1.0


def with_seed_points(pop: np.ndarray, cfg: GAConfig, action_map: ActionMap) -> np.ndarray:
    """``pop`` (..., P, 3): one population or a stack of them, with the last points of each replaced by
    ``cfg.seed_points`` (in ``action_map``'s coordinates, clipped into the box). The Sobol draws come
    first, so the rest of the run's random stream is the same with or without a library."""
    k = len(cfg.seed_points)
    if k:
        pop = pop.copy()
        pop[..., -k:, :] = np.clip(action_map.to_action(np.array(cfg.seed_points, dtype=np.float64)), -1, 1)
    return pop


def _seed_sequence(seed: int | np.random.SeedSequence | None) -> np.random.SeedSequence:
    return seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)


@contextmanager
def global_rng_untouched() -> Iterator[None]:
    np_state = np.random.get_state()  # noqa: NPY002 (saved to prove nothing touched it)
    py_state = random.getstate()
    try:
        yield
    finally:
        np.random.set_state(np_state)  # noqa: NPY002
        random.setstate(py_state)


_PYGAD_LOCK = threading.Lock()


def pygad_settings(cfg: GAConfig) -> dict[str, Any]:
    """The pygad.GA arguments that encode ``cfg`` (everything but fitness, population and seed)."""
    return {
        "num_generations": cfg.generations,
        "num_parents_mating": cfg.parents_mating,
        "fitness_batch_size": cfg.population,
        "gene_type": float,
        "parent_selection_type": "tournament",
        "K_tournament": cfg.tournament,
        "keep_elitism": cfg.elitism,
        "crossover_type": "uniform",
        "crossover_probability": cfg.crossover_probability,
        "mutation_type": "random",
        "mutation_probability": cfg.mutation_probability,
        "random_mutation_min_val": -cfg.mutation_step,
        "random_mutation_max_val": cfg.mutation_step,
        "suppress_warnings": True,
        "save_best_solutions": False,
    }


def _tune_pygad(fit: Fitness, cfg: GAConfig, ss: np.random.SeedSequence) -> GAResult:
    import pygad

    p = cfg.population
    history: list[float] = []
    # ss's first child, built rather than spawned: spawning advances ss's counter, so the same SeedSequence
    # object passed twice gave two different GA runs
    init = with_seed_points(initial_population(np.random.default_rng(child(ss, 0)), p), cfg, fit.action_map)
    seen_u: list[np.ndarray] = []
    seen_j: list[np.ndarray] = []

    def fitness(_ga: Any, solutions: np.ndarray, _idx: Any) -> np.ndarray:
        u = np.clip(np.asarray(solutions, dtype=np.float64), -1.0, 1.0)
        j = fit(u)
        seen_u.append(u)
        seen_j.append(j)
        return -j

    def on_generation(ga: Any) -> None:
        history.append(-float(np.max(ga.last_generation_fitness)))
        step = cfg.step_at(len(history))  # the step the next generation's mutation uses
        ga.random_mutation_min_val, ga.random_mutation_max_val = -step, step

    with _PYGAD_LOCK, global_rng_untouched():
        ga = pygad.GA(
            **pygad_settings(cfg),
            fitness_func=fitness,
            initial_population=init,
            random_seed=int(ss.generate_state(1)[0]),
            on_generation=on_generation,
        )
        ga.run()
        best, best_fit, _ = ga.best_solution(ga.last_generation_fitness)
    u = np.clip(np.asarray(best, dtype=np.float64), -1.0, 1.0)
    history.append(-float(best_fit))
    j_best = -float(best_fit)
    if cfg.polish:
        pu, pj = polish_many(fit, [np.concatenate(seen_u)], [np.concatenate(seen_j)], cfg)
        if pj[0] < j_best:
            u, j_best = pu[0], float(pj[0])
    return GAResult(fit.action_map.to_gains(u), j_best, np.array(history), fit.evaluations)


def _tune_vectorized(fit: Fitness, cfg: GAConfig, seeds: Sequence[np.random.SeedSequence]) -> list[GAResult]:
    c, p = len(seeds), cfg.population
    rngs = [np.random.default_rng(s) for s in seeds]
    pop = with_seed_points(
        np.stack([initial_population(r, p) for r in rngs]), cfg, fit.action_map
    )  # (C, P, 3)
    j = fit(pop.reshape(-1, 3)).reshape(c, p)
    hist = [j.min(axis=1)]
    seen_u, seen_j = [pop], [j]
    rows = np.arange(c)[:, None]
    n_child = p - cfg.elitism
    n_par = int(cfg.parents_mating or 2)
    k = cfg.tournament
    for g in range(cfg.generations):
        step = cfg.step_at(g)
        # one block of draws per condition and generation: results do not depend on how conditions are
        # grouped into calls
        draws = np.stack(
            [
                np.concatenate(
                    [
                        r.integers(0, p, n_par * k).astype(np.float64),
                        r.integers(0, n_par, 2 * n_child).astype(np.float64),
                        r.random(n_child),
                        r.random(n_child * 3),
                        r.random(n_child * 3),
                        r.uniform(-1.0, 1.0, n_child * 3),
                    ]
                )
                for r in rngs
            ]
        )
        o = 0
        cand = draws[:, o : o + n_par * k].astype(np.int64).reshape(c, n_par, k)
        o += n_par * k
        win = np.take_along_axis(cand, np.argmin(j[rows[:, :, None], cand], axis=2)[..., None], axis=2)[
            ..., 0
        ]
        parents = pop[rows, win]  # (C, M, 3)
        pair = draws[:, o : o + 2 * n_child].astype(np.int64).reshape(c, n_child, 2)
        o += 2 * n_child
        a = parents[rows, pair[..., 0]]
        b = parents[rows, pair[..., 1]]
        do_cross = (draws[:, o : o + n_child] < cfg.crossover_probability)[..., None]
        o += n_child
        mask = draws[:, o : o + n_child * 3].reshape(c, n_child, 3) < 0.5
        o += n_child * 3
        child = np.where(do_cross & mask, b, a)
        mutate = draws[:, o : o + n_child * 3].reshape(c, n_child, 3) < cfg.mutation_probability
        o += n_child * 3
        delta = step * draws[:, o : o + n_child * 3].reshape(c, n_child, 3)
        child = np.clip(np.where(mutate, child + delta, child), -1.0, 1.0)
        elite = np.argsort(j, axis=1, kind="stable")[:, : cfg.elitism]
        pop = np.concatenate([pop[rows, elite], child], axis=1)
        j_child = fit(child.reshape(-1, 3)).reshape(c, n_child)
        j = np.concatenate([j[rows, elite], j_child], axis=1)
        hist.append(j.min(axis=1))
        seen_u.append(child)
        seen_j.append(j_child)
    best = np.argmin(j, axis=1)
    best_u, best_j = pop[rows[:, 0], best], j[rows[:, 0], best]
    if cfg.polish:
        arch_u, arch_j = np.concatenate(seen_u, axis=1), np.concatenate(seen_j, axis=1)
        best_u, best_j = polish_many(fit, list(arch_u), list(arch_j), cfg)
    h = np.stack(hist, axis=1)
    per = fit.evaluations // c
    return [GAResult(fit.action_map.to_gains(best_u[i]), float(best_j[i]), h[i], per) for i in range(c)]


GAIN_NAMES = ("Kp", "Ki", "Kd")


class GainBoxWarning(UserWarning):
    """An optimum lies on a bound of the gain box: the box may be too small for the plant."""


def on_bounds(gains: np.ndarray, bounds: GainBounds) -> np.ndarray:
    """(..., 3) whether each gain lies on the box's upper bound, or on a lower bound above 0 (a gain of 0
    is a choice: no integral, no derivative; a bound above it is a limit)."""
    g = np.asarray(gains, dtype=np.float64)
    lo, hi = np.asarray(bounds.low), np.asarray(bounds.high)
    return (g >= hi * (1 - 1e-9)) | ((lo > 0) & (g <= lo * (1 + 1e-9)))


def warn_on_bounds(gains: Sequence[np.ndarray], bounds: GainBounds, where: str) -> None:
    """Warn (``GainBoxWarning``, once per message) which gains of the optima ``gains`` lie on the box."""
    import warnings

    hit = on_bounds(np.atleast_2d(np.asarray(gains, dtype=np.float64)), bounds).any(axis=0)
    for j in np.nonzero(hit)[0]:
        warnings.warn(
            f"{where}: an optimum has {GAIN_NAMES[j]} on a bound of the gain box ({bounds.low[j]:g},"
            f" {bounds.high[j]:g}); the best gains may lie outside it: widen PlantConfig.gain_bounds",
            GainBoxWarning,
            stacklevel=3,
        )


def tune(
    scenario: Scenario | dict | str,
    preset: str | PlantConfig = "paper",
    *,
    bounds: GainBounds | None = None,
    action_map: ActionMap | None = None,
    weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
    config: GAConfig | None = None,
    seed: int | np.random.SeedSequence | None = 0,
) -> GAResult:
    """GA-optimal constant gains for one scenario (eq. 21, lower is better)."""
    cfg = config or GAConfig()
    plant = get_preset(preset)
    amap = action_map or ActionMap(bounds or plant.box)
    sc = as_scenario(scenario)
    ss = _seed_sequence(seed)
    fit = Fitness([sc], plant, amap, weights, cfg.population)
    res = _search([fit], cfg, [ss])[0]
    warn_on_bounds([res.gains], amap.bounds, "agents.ga.tune")
    return res


def tune_many(
    scenarios: Sequence[Scenario],
    seeds: Sequence[np.random.SeedSequence],
    preset: str | PlantConfig = "paper",
    *,
    action_map: ActionMap | None = None,
    weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
    config: GAConfig | None = None,
) -> list[GAResult]:
    """``tune`` for many conditions; the vectorized engine runs them together, pygad one by one.
    Condition i's result depends only on (scenarios[i], seeds[i], settings), never on the grouping."""
    cfg = config or GAConfig()
    plant = get_preset(preset)
    amap = action_map or ActionMap(plant.box)
    if len(scenarios) != len(seeds):
        raise ValueError(f"got {len(scenarios)} scenarios and {len(seeds)} seeds")
    if cfg.engine == "pygad":
        fits = [Fitness([s], plant, amap, weights, cfg.population) for s in scenarios]
    else:
        fits = [Fitness(scenarios, plant, amap, weights, cfg.population)]
    return _search(fits, cfg, list(seeds))


def _search(fits: list[Fitness], cfg: GAConfig, seeds: list[np.random.SeedSequence]) -> list[GAResult]:
    """``_restarted``, then (``cfg.stable_only``) the same search again, unstable gains counted as
    diverging, for the conditions whose best gains have an unstable closed loop."""
    best = _restarted(fits, cfg, seeds)
    if not best:
        return best
    plant = fits[0].plant
    if not (cfg.stable_only and limits_free(plant)):
        return best
    bad = np.nonzero(~closed_loop_stable(plant, np.array([b.gains for b in best])))[0].tolist()
    if not bad:
        return best
    f0 = fits[0]
    if cfg.engine == "vectorized":  # one Fitness over all conditions, as tune_many builds it
        groups = [[f0.scenarios[i] for i in bad]]
    else:
        groups = [fits[i].scenarios for i in bad]
    again = _restarted(
        [
            Fitness(g, plant, f0.action_map, f0.weights.tolist(), cfg.population, stable_only=True)
            for g in groups
        ],
        cfg,
        [seeds[i] for i in bad],
    )
    for i, r in zip(bad, again, strict=True):
        r.evaluations += best[i].evaluations
        best[i] = r
    return best


def _restarted(fits: list[Fitness], cfg: GAConfig, seeds: list[np.random.SeedSequence]) -> list[GAResult]:
    """``cfg.restarts`` independent runs per condition (restart r seeded by the condition's seed, or its
    r-th spawn when restarting); the best result of each condition (ties: the earlier run)."""
    runs = [seeds if cfg.restarts == 1 else [child(s, r) for s in seeds] for r in range(cfg.restarts)]
    if cfg.engine == "pygad":
        per_run = [[_tune_pygad(f, cfg, x) for f, x in zip(fits, ss, strict=True)] for ss in runs]
    else:
        # all restarts in one search over the conditions repeated: a condition's result does not depend
        # on the company, and twice the motors per kernel call run faster per motor
        f0, c = fits[0], len(seeds)
        together = f0
        if cfg.restarts > 1:
            scs = f0.scenarios * cfg.restarts
            together = Fitness(
                scs, f0.plant, f0.action_map, f0.weights.tolist(), cfg.population, f0.stable_only
            )
        flat = _tune_vectorized(together, cfg, [x for ss in runs for x in ss])
        per_run = [flat[r * c : (r + 1) * c] for r in range(cfg.restarts)]
        if together is not f0:
            f0.evaluations += together.evaluations
    best: list[GAResult] = []
    for res in per_run:
        if not best:
            best = res
            continue
        for i, x in enumerate(res):
            if x.objective < best[i].objective:
                best[i] = GAResult(x.gains, x.objective, x.history, x.evaluations)
    for radius, points, starts in cfg.hops:
        if len(fits) == 1:
            best = basin_hop(fits[0], best, radius, points, starts, cfg.polish_iterations)
        else:  # pygad: one fitness per condition
            best = [
                basin_hop(f, [b], radius, points, starts, cfg.polish_iterations)[0]
                for f, b in zip(fits, best, strict=True)
            ]
    total = sum(f.evaluations for f in fits) // max(1, len(seeds))
    for b in best:
        b.evaluations = total
    return best


class GAOracleController(GainController):
    """The benchmark's ``ga-oracle``: at every reset it tunes constant gains for that episode's scenario
    (it sees the scenario, which no deployable controller can), then holds them, applied exactly (a
    float64 action)."""

    action_dtype = np.float64

    def __init__(self, config: GAConfig | None = None, seed: int = 0) -> None:
        #: None: the labeller of the episode's plant (``labeller``), chosen at each reset
        self.settings = config
        self.config = config or LABELLER
        self.seed = seed
        self.result: GAResult | None = None
        self.action_map = ActionMap()
        self._gains = self.action_map.to_gains(np.zeros(3))  # the action 0 until the first reset

    def seed_sequence(self, seed: int | None = None) -> np.random.SeedSequence:
        """The GA's seed for an episode reset with ``seed`` (``studies.fragility`` tunes with it too)."""
        return np.random.SeedSequence([self.seed] if seed is None else [self.seed, seed])

    def reset(self, seed: int | None = None, task: Any = None) -> None:
        if task is None or task.scenario is None:
            raise ValueError("GAOracleController.reset needs task= with the scenario to tune for")
        self.config = self.settings or labeller(task.plant)
        self.result = tune(
            task.scenario,
            task.plant,
            action_map=task.action_map,
            weights=task.weights,
            config=self.config,
            seed=self.seed_sequence(seed),
        )
        self.action_map = task.action_map
        self._gains = np.asarray(self.result.gains, dtype=np.float64)

    @classmethod
    def applied_gains(cls, gains: np.ndarray, action_map: ActionMap | None = None) -> np.ndarray:
        """The gains the env applies when it acts for tuned ``gains`` (any leading shape, e.g. (N, 3))."""
        amap = action_map or ActionMap()
        return amap.to_gains(amap.to_action(gains, cls.action_dtype))

    def decide_gains(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        return self._gains.copy()
