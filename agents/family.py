"""A phase scheduler for a family of motors: it also reads the constants of the motor it drives.

A family is a nominal plant (a preset: its drive and its ``MotorParams``) whose motor's J, Ra and La
(``FamilyConfig.constants``) are each drawn within ``±spread`` of the nominal, uniformly or
log-uniformly, every other constant nominal. The scheduler is ``agents.phase``'s, its inputs extended by
``log(c / c0) / spread`` of each drawn constant (``agents.phase.motor_features``), read from the plant
the env gives at reset (what a user knows from the motor's datasheet or plant file). It is trained by
CMA-ES on the closed loop alone, as ``train_phase``: the fitness is the mean over training (motor,
condition) pairs of ``log(J / J_ref)``, J_ref the GA oracle of that condition on that motor (eq. 21,
both floored at ``J_FLOOR``), each candidate scored by ``PhaseFitness`` on one batch of per-row motors
(bit for bit the harness's J on each motor's own plant, a test). The weights best on validation motors
(their own draws, never trained on) are kept. Motors and conditions come from explicit seeds
(``draw_pairs``): a benchmark holds out another seed's.

    from agents.family import FamilyConfig, train_family
    train_family("runs/family", FamilyConfig(minutes=20))       # writes a phase checkpoint folder
    PhaseScheduler.load("runs/family", preset="realistic")      # agents.phase; acts on any family motor
    python -m benchmarks.motor_family --family runs/family       # the held-out measurement
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from agents.phase import (
    MOTOR_CONSTANTS,
    PhaseConfig,
    PhaseFitness,
    PhaseScheduler,
    log_ratios,
    meta_for,
    score,
    search,
    start_vector,
    unflatten,
    weight_shapes,
)
from dcmotor_env import validate as v
from dcmotor_env.actions import ActionMap
from dcmotor_env.params import PRESETS, MotorParams, PlantConfig, get_preset
from dcmotor_env.procs import CandidatePool
from dcmotor_env.scenario import Scenario

#: how a constant's factor is drawn within [1 - spread, 1 + spread]: uniformly, or uniformly in its log
DRAWS = ("uniform", "log-uniform")
#: where CMA-ES starts: the shipped phase scheduler of the preset (its motor inputs at 0: the nominal
#: scheduler whatever the motor), or a constant PID (the training labels' median gains)
STARTS = ("shipped", "constant")
#: the seed stream of the motors (the conditions are ``agents.dataset.condition``'s of the same seed)
MOTOR_STREAM = 71
#: the duration of every condition (the datasets')
DURATION_S = 1.5


@dataclass(frozen=True)
class FamilyConfig:
    """The family (nominal preset, spread, draw), its training draws and the scheduler's search."""

    #: the nominal plant: this preset's drive and motor
    preset: str = "realistic"
    #: each drawn constant within ±spread of the nominal (0.3: ±30 %); also the motor features' scale
    spread: float = 0.3
    draw: str = "uniform"
    #: the constants drawn (names of ``agents.phase.MOTOR_CONSTANTS``); the others stay nominal
    constants: tuple[str, ...] = ("j", "ra", "la")
    #: seeds the training and validation motors and conditions, and CMA-ES (held out: another seed's)
    seed: int = 0
    #: training motors, validation motors (drawn after them, never trained on), conditions per motor
    n_motors: int = 64
    n_val_motors: int = 12
    conditions: int = 8
    #: the network (``PhaseConfig``): gain sets per change and hidden tanh units
    phases: int = 3
    hidden: int = 8
    #: CMA-ES: generations, time budget [min], population, initial step (action coordinates)
    generations: int = 100000
    minutes: float = 20.0
    popsize: int = 16
    sigma: float = 0.01
    #: validation every this many generations (its best mean is kept)
    val_every: int = 25
    #: log(J / J_ref) clipped to ±this in the fitness
    clip_log_ratio: float = math.log(1000.0)
    start: str = "shipped"

    def __post_init__(self) -> None:
        o = "FamilyConfig"
        if self.preset not in PRESETS:
            raise ValueError(f"{o}.preset = {self.preset!r}: must be one of {sorted(PRESETS)}")
        for name, choices in (("draw", DRAWS), ("start", STARTS)):
            if getattr(self, name) not in choices:
                raise ValueError(f"{o}.{name} = {getattr(self, name)!r}: must be one of {choices}")
        try:
            names = tuple(self.constants)
        except TypeError:
            names = ()
        if not names or len(set(names)) != len(names) or not set(names) <= set(MOTOR_CONSTANTS):
            raise ValueError(
                f"{o}.constants = {self.constants!r}: must be distinct names of {MOTOR_CONSTANTS}"
            )
        object.__setattr__(self, "constants", names)
        s = self.spread
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not 0.0 < s < 1.0:
            raise ValueError(f"{o}.spread = {s!r}: must be a number in (0, 1)")
        ints = (
            ("seed", 0),
            ("n_motors", 1),
            ("n_val_motors", 1),
            ("conditions", 1),
            ("phases", 1),
            ("hidden", 0),
            ("generations", 0),
            ("popsize", 4),
            ("val_every", 1),
        )
        v.int_fields(o, self, ints)
        v.positive_fields(o, self, ("minutes", "sigma", "clip_log_ratio"))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["constants"] = list(self.constants)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FamilyConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"FamilyConfig: unknown field(s) {unknown}")
        kw: dict[str, Any] = {k: tuple(v) if k == "constants" else v for k, v in d.items()}
        return cls(**kw)

    def plant(self) -> PlantConfig:
        """The nominal plant (a DC motor's: the motor features read ``MotorParams``)."""
        plant = get_preset(self.preset)
        if not isinstance(plant.motor, MotorParams):
            raise ValueError(f"FamilyConfig.preset = {self.preset!r}: its motor must be a DC motor")
        return plant

    def nominal(self) -> MotorParams:
        """The nominal motor (the preset's)."""
        m = self.plant().motor
        assert isinstance(m, MotorParams)  # plant() checked it
        return m

    def motor_spec(self) -> dict[str, Any]:
        """The scheduler's motor features (``agents.phase.check_motor_spec``): the drawn constants, their
        nominal values, and ``spread`` as their scale (a feature of ±1 is about the family's edge)."""
        m = self.nominal()
        return {
            "constants": list(self.constants),
            "nominal": [float(getattr(m, c)) for c in self.constants],
            "scale": float(self.spread),
        }

    def phase_config(self) -> PhaseConfig:
        """The ``PhaseConfig`` of the network and its search (its dataset fields are unused here)."""
        return PhaseConfig(
            phases=self.phases,
            hidden=self.hidden,
            generations=self.generations,
            minutes=self.minutes,
            popsize=self.popsize,
            sigma=self.sigma,
            val_every=self.val_every,
            n_profiles=0,
            n_val_profiles=0,
            n_load_steps=0,
            n_val_load_steps=0,
            clip_log_ratio=self.clip_log_ratio,
            seed=self.seed,
        )


def draw_motors(cfg: FamilyConfig, n: int, seed: int, first: int = 0) -> list[MotorParams]:
    """Motors ``first`` to ``first + n - 1`` of the family drawn with ``seed``: motor i's factors from
    ``SeedSequence([seed, MOTOR_STREAM], spawn_key=(i,))`` alone (not from n)."""
    nominal = cfg.nominal()
    lo, hi = 1.0 - cfg.spread, 1.0 + cfg.spread
    out = []
    for i in range(first, first + n):
        rng = np.random.default_rng(np.random.SeedSequence([seed, MOTOR_STREAM], spawn_key=(i,)))
        if cfg.draw == "uniform":
            f = rng.uniform(lo, hi, len(cfg.constants))
        else:
            f = np.exp(rng.uniform(math.log(lo), math.log(hi), len(cfg.constants)))
        out.append(nominal.scaled(**{c: float(x) for c, x in zip(cfg.constants, f, strict=True)}))
    return out


@dataclass(frozen=True)
class FamilyPairs:
    """Motors and their conditions: pair p is condition p of ``agents.dataset.condition(seed, ·)``, on
    motor ``motor_index[p]``."""

    motors: tuple[MotorParams, ...]
    scenarios: tuple[Scenario, ...]
    seeds: tuple[np.random.SeedSequence, ...]
    motor_index: tuple[int, ...]

    @property
    def pair_motors(self) -> list[MotorParams]:
        """The motor of each pair."""
        return [self.motors[i] for i in self.motor_index]

    def by_motor(self) -> Iterator[tuple[int, np.ndarray]]:
        """(motor, indices of its pairs) for each motor."""
        idx = np.asarray(self.motor_index)
        for m in range(len(self.motors)):
            yield m, np.nonzero(idx == m)[0]

    def on(self, motor: MotorParams) -> FamilyPairs:
        """The same conditions, all on ``motor`` (one motor)."""
        return FamilyPairs((motor,), self.scenarios, self.seeds, (0,) * len(self.scenarios))


def draw_pairs(cfg: FamilyConfig, n_motors: int, seed: int, first: int = 0) -> FamilyPairs:
    """Motors ``first`` to ``first + n_motors - 1`` of ``seed`` (``draw_motors``), each on
    ``cfg.conditions`` conditions: motor i's j-th is the dataset condition ``i * conditions + j`` of
    ``seed`` (``agents.dataset.condition``: omega0, set-point and load over the paper's ranges, with its
    GA seed)."""
    from agents.dataset import condition

    k = cfg.conditions
    motors = draw_motors(cfg, n_motors, seed, first)
    scs, seeds, owner = [], [], []
    for m in range(n_motors):
        for j in range(k):
            sc, ss = condition(seed, (first + m) * k + j, DURATION_S)
            scs.append(sc)
            seeds.append(ss)
            owner.append(m)
    return FamilyPairs(tuple(motors), tuple(scs), tuple(seeds), tuple(owner))


def motor_plant(plant: PlantConfig, motor: MotorParams) -> PlantConfig:
    """The plant of one family motor: the nominal drive with ``motor``."""
    return plant.replace(motor=motor)


def oracle_labels(pairs: FamilyPairs, plant: PlantConfig) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) gains and (N,) J of the GA oracle of each pair on its motor's plant: the labeller
    (``agents.ga.labeller``) seeded by the pair's GA seed, the gains as the env applies them and their J
    as ``agents.closed_loop.profile_references`` scores the oracle."""
    import dcmotor_env
    from agents.ga import GAOracleController, labeller, tune_many

    gains = np.zeros((len(pairs.scenarios), 3))
    j = np.zeros(len(pairs.scenarios))
    for m, idx in pairs.by_motor():
        if not idx.size:
            continue
        pm = motor_plant(plant, pairs.motors[m])
        scs = [pairs.scenarios[i] for i in idx]
        res = tune_many(scs, [pairs.seeds[i] for i in idx], pm, config=labeller(pm))
        g = GAOracleController.applied_gains(np.array([r.gains for r in res]), ActionMap(pm.box))
        roll = dcmotor_env.simulate(scs, g, preset=pm, batch=True, record="none", stats="objective")
        gains[idx], j[idx] = g, np.asarray(roll.objective)
    return gains, j


def constant_objectives(
    pairs: FamilyPairs, plant: PlantConfig, candidates: np.ndarray, log: Callable[[str], None] | None = None
) -> np.ndarray:
    """(C, N) J of each constant gain set of ``candidates`` (C, 3) on every pair, each on its motor
    (``simulate``'s per-row ``motor_params``; the gains applied as given)."""
    import dcmotor_env

    n = len(pairs.scenarios)
    motors = pairs.pair_motors
    out = np.zeros((len(candidates), n))
    per = max(1, 20000 // n)  # about 20,000 runs per kernel call
    for c0 in range(0, len(candidates), per):
        c = candidates[c0 : c0 + per]
        roll = dcmotor_env.simulate(
            list(pairs.scenarios) * len(c),
            np.repeat(c, n, axis=0),
            preset=plant,
            batch=True,
            record="none",
            features=False,
            stats="objective",
            motor_params=motors * len(c),
        )
        out[c0 : c0 + len(c)] = np.asarray(roll.objective).reshape(len(c), n)
        if log is not None:
            log(f"constant gains: {c0 + len(c)} of {len(candidates)} candidates scored")
    return out


def best_constant(j: np.ndarray, j_ref: np.ndarray) -> int:
    """The candidate (row of ``j``, (C, N)) with the lowest geometric mean of J / J_ref (eq.-21 floor)."""
    return int(np.argmin(log_ratios(j, j_ref[None, :], math.inf).mean(axis=1)))


def flatten(weights: dict[str, np.ndarray], phases: int, hidden: int, n_motor: int) -> np.ndarray:
    """The flat vector of one network's tensors (``agents.phase.unflatten``'s inverse)."""
    shapes = weight_shapes(phases, hidden, n_motor)
    return np.concatenate(
        [np.asarray(weights[k], dtype=np.float64).reshape(shapes[k]).ravel() for k in shapes]
    )


def shipped_start(cfg: FamilyConfig) -> np.ndarray:
    """The shipped phase scheduler of ``cfg.preset`` as a family network: its weights, the motor
    features' input weights 0 (so it acts as shipped on every motor)."""
    ship = PhaseScheduler.load(preset=cfg.preset)
    if (ship.phases, ship.hidden, ship.motor_spec) != (cfg.phases, cfg.hidden, None):
        raise ValueError(
            f"FamilyConfig.start = 'shipped': the shipped scheduler has phases = {ship.phases}, hidden ="
            f" {ship.hidden}; set those (or start = 'constant')"
        )
    w = {k: v[0] for k, v in ship.weights.items()}
    first = "w" if cfg.hidden == 0 else "w1"  # the input layer: one zero row per motor feature
    w[first] = np.vstack([w[first], np.zeros((len(cfg.constants), w[first].shape[1]))])
    return flatten(w, cfg.phases, cfg.hidden, len(cfg.constants))


def train_family(
    out: str | os.PathLike[str],
    cfg: FamilyConfig | None = None,
    *,
    workers: int = 1,
    backend: str = "loky",
    scheduler: str | None = None,
    progress: bool = False,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train a family scheduler; writes ``out``: the checkpoint (``agents.checkpoint.save``, recording
    the family, its seeds and the nominal plant), ``closed_loop.json`` and ``labels.json`` (the training
    pairs: motor, condition, the GA oracle's gains and J). Returns the results it records.
    ``workers`` / ``backend`` / ``scheduler``: where candidates are scored (``CandidatePool``)."""

    from agents import checkpoint as ck
    from dcmotor_env.files import atomic_write_text, output_folder

    cfg = cfg or FamilyConfig()
    CandidatePool.check(workers, backend, scheduler)  # bad arguments before any work
    out_dir = output_folder(out)
    plant, spec, pcfg = cfg.plant(), cfg.motor_spec(), cfg.phase_config()
    n_motor = len(cfg.constants)
    train = draw_pairs(cfg, cfg.n_motors, cfg.seed)
    val = draw_pairs(cfg, cfg.n_val_motors, cfg.seed, first=cfg.n_motors)
    t0 = time.perf_counter()
    g_train, j_train = oracle_labels(train, plant)
    _, j_val = oracle_labels(val, plant)
    label_s = time.perf_counter() - t0
    log(f"family: GA oracle of {len(j_train)} training and {len(j_val)} validation pairs in {label_s:.0f} s")
    sets = {"train": (train, j_train), "val": (val, j_val)}
    fits = {k: PhaseFitness(p.scenarios, plant, pcfg, p.pair_motors, spec) for k, (p, _) in sets.items()}

    def scores(name: str, thetas: np.ndarray) -> np.ndarray:
        return log_ratios(score(pool, fits[name], thetas), sets[name][1], cfg.clip_log_ratio)

    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 37]))
    if cfg.start == "shipped":
        theta0 = shipped_start(cfg)
    else:
        median = np.median(ActionMap().to_action(g_train, np.float64), axis=0)
        theta0 = start_vector(pcfg, ActionMap().to_gains(median), rng, n_motor)
    pool = CandidatePool(workers, backend, scheduler)
    try:
        best_theta, best_val, start_val, history, g, seconds = search(
            theta0,
            cfg,
            int(rng.integers(1, 2**31 - 1)),
            lambda c: scores("train", c).mean(axis=1),
            lambda t: float(np.exp(scores("val", t[None]).mean())),
            progress,
            log,
        )
    finally:
        pool.close()
    results = {
        "generations_run": g,
        "seconds": round(seconds, 1),
        "label_seconds": round(label_s, 1),
        "searched": int(theta0.size),
        "n_train_pairs": len(j_train),
        "n_val_pairs": len(j_val),
        "val_geomean_ratio_before": start_val,
        "val_geomean_ratio_after": best_val,
    }
    weights = {k: v[0] for k, v in unflatten(best_theta, pcfg, n_motor).items()}
    family = {
        **cfg.to_dict(),
        "nominal_plant": plant.to_dict(),
        "motor_stream": MOTOR_STREAM,
        "duration_s": DURATION_S,
        "pairs": "motor i: draw_motors(seed); its j-th condition: agents.dataset.condition(seed,"
        " i * conditions + j)",
    }
    meta = meta_for(pcfg, plant, results, {"kind": "motor-family", "seed": cfg.seed}, spec)
    meta["train_config"] = cfg.to_dict()
    meta["family"] = family
    ck.save(out_dir, {k: v.astype(np.float64) for k, v in weights.items()}, meta)
    summary = {"config": cfg.to_dict(), **results, "history": history}
    atomic_write_text(out_dir / "closed_loop.json", json.dumps(summary, indent=1, allow_nan=False) + "\n")
    labels = {
        "family": family,
        "motor_index": list(train.motor_index),
        "motors": [asdict(m) for m in train.motors],
        "scenarios": [s.to_dict() for s in train.scenarios],
        "gains": g_train.tolist(),
        "objective": j_train.tolist(),
    }
    atomic_write_text(out_dir / "labels.json", json.dumps(labels, allow_nan=False) + "\n")
    return results


def read_labels(path: str | os.PathLike[str]) -> tuple[FamilyConfig, FamilyPairs, np.ndarray, np.ndarray]:
    """A family checkpoint folder's training labels (``labels.json``): its config, pairs, the GA oracle's
    gains and J of each pair."""
    d = json.loads((Path(path) / "labels.json").read_text())
    fam = d["family"]
    cfg = FamilyConfig.from_dict({f.name: fam[f.name] for f in fields(FamilyConfig)})
    motors = tuple(MotorParams(**m) for m in d["motors"])
    pairs = draw_pairs(cfg, cfg.n_motors, cfg.seed)
    if pairs.motors != motors or [s.to_dict() for s in pairs.scenarios] != d["scenarios"]:
        raise ValueError(f"{path}/labels.json: its pairs are not the draws its family config gives")
    return cfg, pairs, np.asarray(d["gains"], dtype=np.float64), np.asarray(d["objective"], dtype=np.float64)
