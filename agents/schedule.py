"""The schedule oracle: per condition, the best piecewise-constant gain schedule at the decision rate.

A reference for what adaptation can gain over the GA oracle's constant gains. After every set-point
change the schedule has ``phases`` gain sets: one for each of the first ``phases - 1`` decisions (0.01 s
each) and one held until the next change; a step has ``phases`` gain sets, a three-segment profile
``3 x phases``. It is searched by CMA-ES in the env's action coordinates, started from the GA oracle's
constant gains (a schedule whose phases are all equal), batched over conditions; the constant gains are
the first incumbent, so J_schedule <= J_oracle on every condition. Like the GA oracle it sees the
scenario, which no deployable controller can: it is a yardstick, not a controller to deploy.

    from agents.schedule import ScheduleConfig, tune_schedules
    res = tune_schedules(scenarios, "realistic")  # res[i].objective, res[i].gains (S * phases, 3)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from dcmotor_env import metrics as mt
from dcmotor_env.actions import ActionMap
from dcmotor_env.batch import MotorBatch
from dcmotor_env.controller import GainController
from dcmotor_env.params import PlantConfig, get_preset
from dcmotor_env.scenario import Scenario


@dataclass(frozen=True)
class ScheduleConfig:
    """Settings of the schedule oracle's search (CMA-ES per condition, from the constant oracle)."""

    #: gain sets per set-point segment: the first ``phases - 1`` decisions after the change, then the rest
    phases: int = 3
    #: CMA-ES population and generations per condition
    population: int = 16
    generations: int = 80
    #: initial step size in action coordinates (the box is [-1, 1] per gain)
    sigma: float = 0.1
    #: independent CMA-ES runs per condition (the first from sigma, the others from sigma / 4 ** k)
    restarts: int = 2

    def __post_init__(self) -> None:
        o = "ScheduleConfig"
        for name, lo in (("phases", 1), ("population", 4), ("generations", 1), ("restarts", 1)):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or val < lo:
                raise ValueError(f"{o}.{name} = {val!r}: must be an int >= {lo}")
        s = self.sigma
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not 0.0 < s <= 1.0:
            raise ValueError(f"{o}.sigma = {s!r}: must be a number in (0, 1]")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class ScheduleResult:
    """A condition's best schedule: ``gains`` (S * phases, 3), row ``s * phases + p`` for phase p of
    segment s; ``columns`` (n_steps,): the row applied at each decision; its eq.-21 ``objective``; the
    constant gains it started from and their objective."""

    gains: np.ndarray
    columns: np.ndarray
    objective: float
    constant_gains: np.ndarray
    constant_objective: float
    evaluations: int = 0

    def gains_at(self) -> np.ndarray:
        """(n_steps, 3): the gains of every decision."""
        return self.gains[self.columns]


def columns(scenario: Scenario, plant: PlantConfig, phases: int) -> np.ndarray:
    """(n_steps,) the schedule row of each decision: segment s (from the set-point changes; a change
    between decisions begins at the next one) and phase ``min(decisions since its start, phases - 1)``."""
    n_steps = scenario.grid(plant)[0]
    starts = [math.ceil(t / plant.control_dt_s - 1e-9) for t, _ in scenario.setpoint_profile]
    col = np.zeros(n_steps, dtype=np.int64)
    for s, k0 in enumerate(starts):
        k1 = starts[s + 1] if s + 1 < len(starts) else n_steps
        k = np.arange(k0, min(k1, n_steps))
        col[k] = s * phases + np.minimum(k - k0, phases - 1)
    return col


class ScheduleFitness:
    """Eq. 21 of schedules on conditions: motor i runs condition ``cond[i]`` with schedule ``u[i]``
    (action coordinates, (M, K, 3)); a condition's decisions take their rows from ``columns``."""

    def __init__(
        self,
        scenarios: Sequence[Scenario],
        plant: PlantConfig,
        phases: int,
        action_map: ActionMap,
        weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
    ) -> None:
        self.scenarios = list(scenarios)
        self.plant = plant
        self.action_map = action_map
        self.weights = np.asarray(mt.check_weights(weights))
        grids = {s.grid(plant)[0] for s in self.scenarios}
        if len(grids) != 1:
            raise ValueError("conditions searched together must share one duration")
        self.n_steps = grids.pop()
        self.cols = np.stack([columns(s, plant, phases) for s in self.scenarios])
        self.width = int(self.cols.max()) + 1
        self._start = MotorBatch(plant, len(self.scenarios), stats="objective")
        self._start.reset(self.scenarios)
        self.evaluations = 0

    def __call__(self, cond: np.ndarray, u: np.ndarray) -> np.ndarray:
        cond = np.asarray(cond, dtype=np.int64)
        gains = self.action_map.to_gains(np.clip(u, -1.0, 1.0))
        mb = MotorBatch(self.plant, cond.size, stats="objective")
        if mb.noisy:
            mb.reset([self.scenarios[int(c)] for c in cond])
        else:
            mb.restart_from(self._start, cond)
        cols = self.cols[cond]
        rows = np.arange(cond.size)
        per = self.plant.substeps_per_control
        k = 0
        while k < self.n_steps:  # hold each gain set as long as no motor changes its row
            k1 = k + 1
            while k1 < self.n_steps and np.array_equal(cols[:, k1], cols[:, k]):
                k1 += 1
            mb.advance(gains[rows, cols[:, k]], (k1 - k) * per)
            k = k1
        self.evaluations += cond.size
        return mb.objective(self.weights)


def _cma(
    fit: ScheduleFitness,
    x0: np.ndarray,
    f0: np.ndarray,
    cfg: ScheduleConfig,
    sigma: float,
    rng: list[np.random.Generator],
    active: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """CMA-ES (Hansen's standard settings) on every condition at once, over the coordinates ``active``
    of x0 (C, D) (action coordinates; the others stay as they are); the best point seen (starting with
    ``x0``, objective ``f0``) and its objective per condition."""
    c, d = x0.shape[0], active.size
    lam = cfg.population
    mu = lam // 2
    w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w /= w.sum()
    mueff = 1.0 / np.sum(w**2)
    cs = (mueff + 2) / (d + mueff + 5)
    ds = 1 + 2 * max(0.0, math.sqrt((mueff - 1) / (d + 1)) - 1) + cs
    cc = (4 + mueff / d) / (d + 4 + 2 * mueff / d)
    c1 = 2 / ((d + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((d + 2) ** 2 + mueff))
    chi = math.sqrt(d) * (1 - 1 / (4 * d) + 1 / (21 * d * d))
    m = x0[:, active].copy()
    sig = np.full(c, sigma)
    cov = np.tile(np.eye(d), (c, 1, 1))
    ps = np.zeros((c, d))
    pc = np.zeros((c, d))
    best_x, best_f = x0.copy(), f0.copy()
    cond = np.repeat(np.arange(c), lam)
    shape = fit.width, 3
    for g in range(cfg.generations):
        ev, b = np.linalg.eigh(cov)
        dd = np.sqrt(np.maximum(ev, 1e-20))
        z = np.stack([r.standard_normal((lam, d)) for r in rng])  # (C, lam, D)
        y = np.einsum("cij,clj->cli", b, z * dd[:, None, :])
        xa = np.clip(m[:, None, :] + sig[:, None, None] * y, -1.0, 1.0)
        y = (xa - m[:, None, :]) / sig[:, None, None]  # the repaired steps drive the update
        x = np.repeat(best_x[:, None, :], lam, axis=1)
        x[:, :, active] = xa
        f = fit(cond, x.reshape(c * lam, *shape)).reshape(c, lam)
        order = np.argsort(f, axis=1, kind="stable")
        i_best = order[:, 0]
        better = f[np.arange(c), i_best] < best_f
        best_f = np.where(better, f[np.arange(c), i_best], best_f)
        best_x[better] = x[np.arange(c), i_best][better]
        ys = np.take_along_axis(y, order[:, :mu, None], axis=1)  # (C, mu, D)
        yw = np.einsum("m,cmd->cd", w, ys)
        m = np.clip(m + sig[:, None] * yw, -1.0, 1.0)
        inv_sqrt = np.einsum("cij,cj,ckj->cik", b, 1.0 / dd, b)
        ps = (1 - cs) * ps + math.sqrt(cs * (2 - cs) * mueff) * np.einsum("cij,cj->ci", inv_sqrt, yw)
        nps = np.linalg.norm(ps, axis=1)
        hs = (nps / np.sqrt(1 - (1 - cs) ** (2 * (g + 1))) / chi < 1.4 + 2 / (d + 1)).astype(float)
        pc = (1 - cc) * pc + hs[:, None] * math.sqrt(cc * (2 - cc) * mueff) * yw
        rank_mu = np.einsum("m,cmi,cmj->cij", w, ys, ys)
        cov = (
            (1 - c1 - cmu) * cov
            + c1 * (np.einsum("ci,cj->cij", pc, pc) + ((1 - hs) * cc * (2 - cc))[:, None, None] * cov)
            + cmu * rank_mu
        )
        cov = 0.5 * (cov + np.transpose(cov, (0, 2, 1)))
        sig = np.minimum(sig * np.exp((cs / ds) * (nps / chi - 1)), 1.0)
    return best_x, best_f


def tune_schedules(
    scenarios: Sequence[Scenario],
    preset: str | PlantConfig = "paper",
    *,
    constant_gains: np.ndarray | None = None,
    action_map: ActionMap | None = None,
    weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
    config: ScheduleConfig | None = None,
    seeds: Sequence[np.random.SeedSequence] | None = None,
) -> list[ScheduleResult]:
    """The best schedule found for each scenario (all of one duration), searched together. The search
    starts from ``constant_gains`` (N, 3) (default: the GA oracle's, tuned here with the same seeds) and
    keeps them unless a schedule scores better. A condition's result depends only on it and its seed."""
    from agents.ga import GAOracleController, labeller, tune_many

    cfg = config or ScheduleConfig()
    plant = get_preset(preset)
    amap = action_map or ActionMap()
    scs = list(scenarios)
    if not scs:
        return []
    ss = list(seeds) if seeds is not None else [np.random.SeedSequence([0, i]) for i in range(len(scs))]
    if len(ss) != len(scs):
        raise ValueError(f"got {len(ss)} seeds for {len(scs)} scenarios")
    if constant_gains is None:
        res = tune_many(scs, ss, plant, weights=weights, config=labeller(plant))
        constant_gains = np.array([r.gains for r in res])
    g0 = GAOracleController.applied_gains(np.asarray(constant_gains, dtype=np.float64), amap)
    if g0.shape != (len(scs), 3):
        raise ValueError(f"constant_gains of shape {g0.shape}: must be ({len(scs)}, 3)")
    fit = ScheduleFitness(scs, plant, cfg.phases, amap, weights)
    u0 = np.repeat(amap.to_action(g0, np.float64)[:, None, :], fit.width, axis=1)  # (C, K, 3)
    f0 = fit(np.arange(len(scs)), u0)
    x, f = u0.reshape(len(scs), -1), f0.copy()
    rngs = [np.random.default_rng(s.spawn(1)[0]) for s in ss]
    n_seg = fit.width // cfg.phases
    block = cfg.phases * 3
    for r in range(cfg.restarts):
        # segment by segment (a profile's 3 x 9 coordinates at once were too many for the budget)
        for s in range(n_seg):
            x, f = _cma(fit, x, f, cfg, cfg.sigma / 4.0**r, rngs, np.arange(s * block, (s + 1) * block))
    out = []
    for i in range(len(scs)):
        out.append(
            ScheduleResult(
                gains=amap.to_gains(x[i].reshape(fit.width, 3)),
                columns=fit.cols[i].copy(),
                objective=float(f[i]),
                constant_gains=g0[i].copy(),
                constant_objective=float(f0[i]),
                evaluations=fit.evaluations // len(scs),
            )
        )
    return out


class ScheduleOracleController(GainController):
    """The benchmark's ``schedule-oracle``: at every reset it searches the episode's scenario for the best
    gain schedule (``tune_schedules``; it sees the scenario, as the GA oracle does), then plays it back,
    one row per decision, applied exactly (a float64 action)."""

    action_dtype = np.float64

    def __init__(self, config: ScheduleConfig | None = None, seed: int = 0) -> None:
        self.config = config or ScheduleConfig()
        self.seed = seed
        self.result: ScheduleResult | None = None
        self.action_map = ActionMap()
        self._k = 0

    def reset(self, seed: int | None = None, task: Any = None) -> None:
        if task is None or task.scenario is None:
            raise ValueError("ScheduleOracleController.reset needs task= with the scenario to tune for")
        ss = np.random.SeedSequence([self.seed] if seed is None else [self.seed, seed])
        (self.result,) = tune_schedules(
            [task.scenario],
            task.plant,
            action_map=task.action_map,
            weights=task.weights,
            config=self.config,
            seeds=[ss],
        )
        self.action_map = task.action_map
        self._k = 0

    def decide_gains(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        if self.result is None:
            raise RuntimeError("ScheduleOracleController: reset(task=...) first")
        k = min(self._k, self.result.columns.size - 1)
        self._k += 1
        return self.result.gains[self.result.columns[k]].copy()
