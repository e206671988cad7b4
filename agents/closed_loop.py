"""Closed-loop training of a gain scheduler: CMA-ES on the eq.-21 objective of its own rollouts.

After imitation of the GA labels, the network's output layer (``head.weight``, ``head.bias``: a few
hundred numbers) is optimised by CMA-ES (``cma``) on the closed loop itself: a candidate's fitness is the
mean over a minibatch of training conditions of ``log(J / J_label)``, the log-ratio of its eq.-21
objective to the label's (the constant GA gains of that condition; clipped to ``±log(1000)`` so that one
diverging condition, or one where J reaches 0, does not drown the rest). Every candidate of a generation
sees the same minibatch (common random numbers), drawn afresh each generation from the training
conditions. All rollouts go through the evaluation harness (the candidates one process scores share its
vector env, each in blocks of the harness's size). Every ``val_every`` generations the current mean is
scored on fixed validation conditions (geometric mean of J / J_label); the best head on validation, the
imitation head included, is kept. Test conditions are never seen.

The candidates of a generation are scored in ``workers`` processes; a candidate's fitness is the same
number whichever process scores it and whichever candidates share its vector env (the harness's fixed
block size), so the result does not depend on ``workers``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from dcmotor_env.evaluation import Run, evaluate
from dcmotor_env.metrics import UNDEFINED_TERM_PENALTY
from dcmotor_env.params import PlantConfig
from dcmotor_env.scenario import SETPOINT_RANGE_RPM, Scenario, random_profiles

HEAD_KEYS = ("head.weight", "head.bias")
PROFILE_REFERENCES = ("fixed", "oracle")
#: what the closed-loop phase optimises: the output layer, or every weight of the network
TRAIN_PARTS = ("head", "all")
#: the share of every minibatch drawn from ``ClosedLoopConfig.extra_data`` unless ``extra_share`` says
EXTRA_SHARE = 0.1


@dataclass(frozen=True)
class ClosedLoopConfig:
    """CMA-ES settings of the closed-loop phase (``generations = 0``: no closed-loop phase)."""

    #: CMA-ES generations on the closed loop (0: off)
    generations: int = 0
    #: time budget of the CMA-ES phase [min]
    minutes: float = 15.0
    batch: int = 64
    popsize: int = 16
    sigma: float = 0.05
    val_every: int = 10
    n_val: int = 128
    clip_log_ratio: float = math.log(1000.0)
    #: share of set-point/load profiles in every minibatch (and in the validation set): random profiles
    #: (``training_profiles``), so that the scheduler also learns set-point changes during operation
    profile_share: float = 0.25
    n_profiles: int = 400
    #: rpm by which a profile's set-point moves at each change (0: each drawn over the paper's whole
    #: range, mostly large jumps; > 0: the moderate changes of a drive in operation, with the integrator
    #: charged by the load)
    profile_change_rpm: float = 0.0
    #: a profile's J_ref in the fitness: fixed, the documented fixed gains' J; oracle, the GA's best
    #: constant gains for the whole profile (as the bench's ga-oracle, tuned once per profile). The mean
    #: log-ratio does not depend on it, but the worst 10 % (``cvar``) does: against the fixed gains
    #: profiles look easy and that term never sees them
    profile_reference: str = field(default="fixed", metadata={"choices": PROFILE_REFERENCES})
    #: weight of the worst 10 % of log-ratios in the fitness (mean log-ratio + cvar x their mean)
    cvar: float = 0.0
    #: where CMA-ES starts: best (the start head that scores best on validation), imitation, or the name
    #: of another start (fixed, median-label in training); the kept head is the best on validation among
    #: every start and every generation's mean either way
    start: str = "best"
    #: a second label dataset (a ``dcmotor label`` folder) whose conditions join the closed-loop phase
    #: only (not the imitation): its first 80 % train, the rest validate. For rare conditions (low
    #: set-points) the imitation should not be bent towards, but the closed loop must see
    extra_data: str | None = None
    extra_share: float | None = field(
        default=None,
        metadata={
            "help": f"share of every closed-loop minibatch drawn from extra_data (None: {EXTRA_SHARE:g} with"
            " extra_data, 0 without)"
        },
    )
    #: in the fitness only, a step not settled at the end of its horizon D is run on to this many seconds
    #: (> D), and its settling term ramps from D up to the penalty with the time it settles there
    #: (0: off; 3-60; ``training_objectives``, only where the label settled)
    settle_horizon_s: float = 0.0
    #: the weights CMA-ES searches: head (the output layer, a few hundred numbers) or all (every weight:
    #: the hidden layers learn from the closed loop too; for small networks, CMA-ES scales with the size)
    train: str = field(default="head", metadata={"choices": TRAIN_PARTS})
    # Eq. 21's penalty is flat in how nearly a step settles, and CMA-ES got no slope towards it; the
    # ramp is continuous at both ends. Validation and every reported figure are plain eq. 21.

    def __post_init__(self) -> None:
        o = "ClosedLoopConfig"
        if self.extra_share is None:  # the default: EXTRA_SHARE of the minibatch when there is extra data
            object.__setattr__(self, "extra_share", 0.0 if self.extra_data is None else EXTRA_SHARE)
        for name, lo in (("generations", 0), ("batch", 1), ("popsize", 2), ("val_every", 1), ("n_val", 1)):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or val < lo:
                raise ValueError(f"{o}.{name} = {val!r}: must be an int >= {lo}")
        width = SETPOINT_RANGE_RPM[1] - SETPOINT_RANGE_RPM[0]
        for name, hi in (
            ("profile_share", 1.0),
            ("cvar", 10.0),
            ("profile_change_rpm", width),
            ("extra_share", 1.0),
        ):
            val = getattr(self, name)
            if isinstance(val, bool) or not (isinstance(val, (int, float)) and 0.0 <= val <= hi):
                raise ValueError(f"{o}.{name} = {val!r}: must be a number in [0, {hi:g}]")
        if self.train not in TRAIN_PARTS:
            raise ValueError(f"{o}.train = {self.train!r}: must be one of {TRAIN_PARTS}")
        if self.profile_reference not in PROFILE_REFERENCES:
            raise ValueError(
                f"{o}.profile_reference = {self.profile_reference!r}: must be one of {PROFILE_REFERENCES}"
            )
        if not isinstance(self.start, str) or not self.start:
            raise ValueError(f"{o}.start = {self.start!r}: must be 'best', 'imitation' or a start's name")
        if isinstance(self.n_profiles, bool) or not isinstance(self.n_profiles, int) or self.n_profiles < 0:
            raise ValueError(f"{o}.n_profiles = {self.n_profiles!r}: must be an int >= 0")
        if self.extra_data is not None and (not isinstance(self.extra_data, str) or not self.extra_data):
            raise ValueError(f"{o}.extra_data = {self.extra_data!r}: must be None or a dataset folder")
        if (self.extra_data is None) != (self.extra_share == 0.0):
            raise ValueError(
                f"{o}.extra_share = {self.extra_share!r}: must be 0 without extra_data and > 0 with it"
                f" (extra_data = {self.extra_data!r})"
            )
        assert self.extra_share is not None
        if self.profile_share + self.extra_share >= 1.0 and self.extra_share > 0:
            raise ValueError(
                f"{o}.extra_share = {self.extra_share!r}: with profile_share {self.profile_share!r} it"
                " leaves no training conditions in a minibatch (their sum must be < 1)"
            )
        h = self.settle_horizon_s
        if isinstance(h, bool) or not (isinstance(h, (int, float)) and (h == 0 or 3.0 <= h <= 60.0)):
            raise ValueError(
                f"{o}.settle_horizon_s = {h!r}: must be 0 (off) or a number of seconds in [3, 60]"
            )
        for name in ("minutes", "sigma", "clip_log_ratio"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ValueError(f"{o}.{name} = {val!r}: must be a finite number > 0")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for name, off in OPTIONAL_FIELDS.items():  # recorded when used: older records stay comparable
            if d[name] == off:
                del d[name]
        return d


#: ``ClosedLoopConfig`` fields that ``to_dict`` records only when they are used (not this value)
OPTIONAL_FIELDS: dict[str, Any] = {
    "extra_data": None,
    "extra_share": 0.0,
    "settle_horizon_s": 0.0,
    "train": "head",
}
#: the share of the extra dataset's conditions that joins validation (``ClosedLoopConfig.extra_data``)
EXTRA_VAL_FRACTION = 0.2


def training_profiles(
    n: int, seed: int, segments: int = 3, segment_s: float = 0.5, change_rpm: float = 0.0
) -> list[Scenario]:
    """``dcmotor_env.scenario.random_profiles``: the profiles of the closed-loop phase (seed 0 trains;
    ``dcmotor bench --scenarios profiles:100:4242`` holds out another seed's)."""
    return random_profiles(n, seed, segments, segment_s, change_rpm)


def profile_references(
    profiles: Sequence[Scenario], preset: str | PlantConfig, kind: str, seed: int
) -> np.ndarray:
    """J_ref of each profile (``ClosedLoopConfig.profile_reference``): the documented fixed gains', or
    the GA oracle's (the bench's ``ga-oracle`` settings, seeded per profile from ``seed``; J of the gains
    as the env applies them, through a float64 action as the oracle's)."""
    if kind == "fixed":
        from agents.fixed import FixedController

        return np.array([r.objective for r in evaluate([("fixed", FixedController())], profiles, preset)])
    import dcmotor_env
    from agents.ga import GAOracleController, labeller, tune_many

    scs = list(profiles)
    if len({s.duration_s for s in scs}) > 1:
        raise ValueError("profile_references: the profiles must share one duration")
    seeds = [np.random.SeedSequence([seed, 13, i]) for i in range(len(scs))]
    res = tune_many(scs, seeds, preset, config=labeller(preset))
    gains = GAOracleController.applied_gains(np.array([r.gains for r in res]))
    roll = dcmotor_env.simulate(scs, gains, preset=preset, batch=True, record="none", stats="objective")
    return np.asarray(roll.objective)


def fitness_of(lr: np.ndarray, cvar: float) -> float:
    """Mean log-ratio, plus ``cvar`` times the mean of the worst 10 % of them."""
    if cvar == 0.0:
        return float(np.mean(lr))
    k = max(1, int(np.ceil(0.1 * lr.size)))
    return float(np.mean(lr) + cvar * np.mean(np.sort(lr)[-k:]))


def log_ratios(j: np.ndarray, j_ref: np.ndarray, clip: float) -> np.ndarray:
    """``log(J / J_ref)`` clipped to ``[-clip, clip]``: one diverging condition cannot drown the rest, and
    one condition where J reaches 0 (a tiny step met within a substep, J = 0 exactly) cannot either,
    which unclipped it did: log(1e-300) on one of 108 validation conditions made a geometric mean 0.0008."""
    return np.clip(np.log(np.maximum(j, 1e-300) / np.maximum(j_ref, 1e-300)), -clip, clip)


def settling_ramp(settle_s: float, duration_s: float, horizon_s: float) -> float:
    """The fitness's settling term of a step that had not settled at ``duration_s`` and settles at
    ``settle_s`` when run on to ``horizon_s`` (inf: not by then): from ``duration_s`` up to
    ``UNDEFINED_TERM_PENALTY``, linear in the settling time."""
    if not math.isfinite(settle_s):
        return UNDEFINED_TERM_PENALTY
    f = min(max((settle_s - duration_s) / (horizon_s - duration_s), 0.0), 1.0)
    return duration_s + f * (UNDEFINED_TERM_PENALTY - duration_s)


def training_objectives(
    ctrl: Any,
    runs: Sequence[Run],
    shape: Sequence[bool],
    horizon_s: float,
    preset: str | PlantConfig = "paper",
) -> np.ndarray:
    """The fitness's J of ``ctrl``'s ``runs``: eq. 21, except that each step run with ``shape[k]`` that has
    not settled is run on to ``horizon_s`` and pays :func:`settling_ramp` of the time it settles there
    for its settling term (the other three terms are the run's own). Assumes the unit weight of the
    settling term (the presets' and the closed loop's)."""
    j = np.array([r.objective for r in runs])
    if horizon_s <= 0:
        return j
    late = [
        k
        for k, r in enumerate(runs)
        if shape[k]
        and r.scenario.is_step
        and not r.diverged
        and not math.isfinite(r.metrics["settling_time_s"])
    ]
    if not late:
        return j
    longer = [dataclasses.replace(runs[k].scenario, duration_s=horizon_s) for k in late]
    for k, r in zip(late, evaluate([("late", ctrl)], longer, preset), strict=True):
        if r.diverged:
            continue
        d = runs[k].scenario.duration_s
        ramp = settling_ramp(float(r.metrics["settling_time_s"]), d, horizon_s)
        j[k] += ramp - UNDEFINED_TERM_PENALTY
    return j


def trained_keys(weights: dict[str, np.ndarray], part: str = "head") -> tuple[str, ...]:
    """The weights the closed-loop phase searches (``ClosedLoopConfig.train``), in a fixed order."""
    return HEAD_KEYS if part == "head" else (*sorted(k for k in weights if k not in HEAD_KEYS), *HEAD_KEYS)


def head_vector(weights: dict[str, np.ndarray], keys: Sequence[str] = HEAD_KEYS) -> np.ndarray:
    """The weights ``keys`` (default: the output layer) as one flat float64 vector, in that order."""
    return np.concatenate([np.asarray(weights[k], dtype=np.float64).ravel() for k in keys])


def with_head(
    weights: dict[str, np.ndarray], theta: np.ndarray, keys: Sequence[str] = HEAD_KEYS
) -> dict[str, np.ndarray]:
    """Inverse of :func:`head_vector`: ``weights`` with the weights ``keys`` replaced by ``theta``."""
    out = dict(weights)
    o = 0
    for k in keys:
        n = weights[k].size
        out[k] = np.asarray(theta[o : o + n]).reshape(weights[k].shape).astype(weights[k].dtype)
        o += n
    if o != np.size(theta):
        raise ValueError(f"vector of {np.size(theta)} numbers, the model's {len(keys)} tensors have {o}")
    return out


def head_objectives(
    make_controller: Callable[[dict[str, np.ndarray]], Any],
    weights: dict[str, np.ndarray],
    thetas: Sequence[np.ndarray],
    scs: Sequence[Scenario],
    preset: str | PlantConfig,
    shape: Sequence[bool] = (),
    horizon_s: float = 0.0,
    keys: Sequence[str] = HEAD_KEYS,
) -> list[np.ndarray]:
    """The eq.-21 objectives on ``scs`` of each head in ``thetas`` (one harness call: the heads share
    its vector envs, each still in blocks of the harness's size, so a head's objectives do not depend
    on the company): :func:`training_objectives`, plain eq. 21 unless ``horizon_s`` > 0."""
    entries = [(f"candidate-{i}", make_controller(with_head(weights, t, keys))) for i, t in enumerate(thetas)]
    runs = evaluate(entries, scs, preset)
    n = len(scs)
    return [
        training_objectives(c, runs[i * n : (i + 1) * n], shape, horizon_s, preset)
        for i, (_, c) in enumerate(entries)
    ]


def finetune_head(
    make_controller: Callable[[dict[str, np.ndarray]], Any],
    weights: dict[str, np.ndarray],
    preset: str | PlantConfig,
    train_scs: Sequence[Scenario],
    train_ref: np.ndarray,
    val_scs: Sequence[Scenario],
    val_ref: np.ndarray,
    cfg: ClosedLoopConfig,
    seed: int,
    log: Callable[[str, float, int], None] | None = None,
    starts: dict[str, dict[str, np.ndarray]] | None = None,
    workers: int = 1,
    extra_scs: Sequence[Scenario] = (),
    extra_ref: np.ndarray | None = None,
    progress: bool = False,
    backend: str = "loky",
    scheduler: str | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """CMA-ES on the head of ``weights`` (every weight with ``cfg.train = "all"``); returns the best
    weights on validation and a summary.

    ``starts``: other heads to start from (name -> ``HEAD_KEYS`` arrays), e.g. one that outputs constant
    gains; the search starts from whichever of them and the imitation head scores best on validation.
    An imitation head that diverges on most conditions gives CMA-ES a flat, clipped landscape; constant
    stable gains give it a slope to descend. ``workers`` / ``backend`` / ``scheduler``: where a
    generation's candidates are scored (``dcmotor_env.procs.CandidatePool``: local processes or Dask; the
    result does not depend on it). ``extra_scs`` / ``extra_ref``: the conditions and label J of
    ``cfg.extra_data`` (its first 80 % train, the rest validate). ``progress``: a bar on stderr (the
    references, the start heads, then one step per generation)."""
    from dcmotor_env.procs import CandidatePool

    CandidatePool.check(workers, backend, scheduler)
    # the heads CMA-ES may start from, as flat vectors (checked before any rollout); with train = all
    # a start is the imitation network with that head
    keys = trained_keys(weights, cfg.train)
    heads = {"imitation": head_vector(weights, keys)}
    for name, head in (starts or {}).items():
        heads[name] = head_vector({**weights, **head}, keys)
        if heads[name].shape != heads["imitation"].shape:
            raise ValueError(
                f"start {name!r}: head of {heads[name].size} numbers, the model's has"
                f" {heads['imitation'].size}"
            )
    extra_ref = np.zeros(0) if extra_ref is None else np.asarray(extra_ref, dtype=np.float64)
    extra_share = cfg.extra_share or 0.0  # never None after __post_init__
    if len(extra_scs) != extra_ref.size or (extra_share > 0) != (len(extra_scs) > 0):
        raise ValueError(
            f"extra conditions: {len(extra_scs)} scenarios and {extra_ref.size} references, with"
            f" ClosedLoopConfig.extra_share = {cfg.extra_share!r} (both or neither)"
        )
    n_extra_val = round(EXTRA_VAL_FRACTION * len(extra_scs))
    if extra_scs and not 1 <= n_extra_val < len(extra_scs):
        raise ValueError(f"extra conditions: {len(extra_scs)} are too few to split (need at least 3)")
    if cfg.start != "best" and cfg.start not in heads:
        raise ValueError(f"ClosedLoopConfig.start = {cfg.start!r}: must be 'best' or one of {sorted(heads)}")

    from tqdm import tqdm

    # a disabled bar is a no-op: the search below reports to it either way
    with tqdm(
        total=cfg.generations,
        unit="gen",
        desc="closed loop: setting up",
        smoothing=0.1,
        disable=not progress,
    ) as bar:
        import cma

        def stage(text: str) -> None:
            bar.set_description_str(f"closed loop: {text}")

        def objective(theta: np.ndarray, scs: Sequence[Scenario]) -> np.ndarray:
            return head_objectives(make_controller, weights, [theta], scs, preset, keys=keys)[0]

        def val_score(theta: np.ndarray) -> float:
            return float(
                np.exp(np.mean(log_ratios(objective(theta, val_all), val_ref_all, cfg.clip_log_ratio)))
            )

        extra_share = cfg.extra_share or 0.0
        n_extra_val = round(EXTRA_VAL_FRACTION * len(extra_scs))
        rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
        n_steps = len(train_scs)
        profiles: list[Scenario] = []
        prof_ref = np.zeros(0)
        n_prof_val = 0
        if cfg.profile_share > 0 and cfg.n_profiles > 0:
            # profiles have no label in the dataset: their reference is made here (in log space a
            # per-scenario constant: it moves the mean term's optimum nowhere, but it decides which
            # log-ratios are the worst 10 % and it scales the reported ratio)
            profiles = training_profiles(cfg.n_profiles, seed, change_rpm=cfg.profile_change_rpm)
            stage(f"J_ref of {len(profiles)} profiles ({cfg.profile_reference} gains)")
            prof_ref = profile_references(profiles, preset, cfg.profile_reference, seed)
            n_prof_val = max(1, round(cfg.profile_share * len(val_scs)))
        n_extra_tr = len(extra_scs) - n_extra_val
        tr_extra, tr_extra_ref = list(extra_scs[:n_extra_tr]), extra_ref[:n_extra_tr]
        val_all = list(val_scs) + profiles[:n_prof_val] + list(extra_scs[n_extra_tr:])
        val_ref_all = np.concatenate([val_ref, prof_ref[:n_prof_val], extra_ref[n_extra_tr:]])
        tr_profiles, tr_prof_ref = profiles[n_prof_val:], prof_ref[n_prof_val:]
        stage(f"scoring {len(heads)} start heads on {len(val_all)} validation conditions")
        start_scores = {name: val_score(theta) for name, theta in heads.items()}
        best_name = min(start_scores, key=start_scores.__getitem__)  # ties: the earlier (imitation first)
        best_theta, best_val = heads[best_name].copy(), start_scores[best_name]
        start_name = best_name if cfg.start == "best" else cfg.start
        theta0 = heads[start_name].copy()
        start_val = start_scores[start_name]
        es = cma.CMAEvolutionStrategy(
            theta0,
            cfg.sigma,
            {"popsize": cfg.popsize, "seed": int(rng.integers(1, 2**31 - 1)), "verbose": -9},
        )
        if log:
            log("closed_loop/val_geomean_ratio", best_val, 0)
        t0 = time.perf_counter()
        g = 0
        history: list[tuple[int, float]] = [(0, best_val)]
        n_prof = round(cfg.profile_share * cfg.batch) if tr_profiles else 0
        n_extra = min(max(1, round(extra_share * cfg.batch)), n_extra_tr) if tr_extra else 0
        stage(f"CMA-ES from {start_name} (at most {cfg.minutes:g} min)")
        with CandidatePool(workers, backend, scheduler) as pool:
            while g < cfg.generations and time.perf_counter() - t0 < 60.0 * cfg.minutes:
                g += 1
                pick = rng.choice(n_steps, size=min(cfg.batch - n_prof - n_extra, n_steps), replace=False)
                pick_p = rng.choice(len(tr_profiles), size=min(n_prof, len(tr_profiles)), replace=False)
                scs = [train_scs[i] for i in pick] + [tr_profiles[i] for i in pick_p]
                ref = np.concatenate([train_ref[pick], tr_prof_ref[pick_p]])
                if n_extra:  # drawn only when used, so the minibatches without extra data are unchanged
                    pick_e = rng.choice(n_extra_tr, size=n_extra, replace=False)
                    scs += [tr_extra[i] for i in pick_e]
                    ref = np.concatenate([ref, tr_extra_ref[pick_e]])
                # shaped only where the label settled: its J is plain eq. 21, and a shaped run must not
                # look better than a reference that pays the whole penalty for the same failure
                shape = list(ref < UNDEFINED_TERM_PENALTY)
                cands = es.ask()
                calls = [
                    (
                        make_controller,
                        weights,
                        [np.asarray(cands[i]) for i in grp],
                        scs,
                        preset,
                        shape,
                        cfg.settle_horizon_s,
                        keys,
                    )
                    for grp in pool.groups(len(cands))
                ]
                parts = pool.map(head_objectives, calls)
                fit = [
                    fitness_of(log_ratios(j, ref, cfg.clip_log_ratio), cfg.cvar)
                    for j in itertools.chain.from_iterable(parts)
                ]
                es.tell(cands, fit)
                if log:
                    log("closed_loop/train_mean_log_ratio", float(np.mean(fit)), g)
                    log("closed_loop/sigma", float(es.sigma), g)
                if g % cfg.val_every == 0 or g == cfg.generations:
                    v = val_score(np.asarray(es.mean))
                    history.append((g, v))
                    if log:
                        log("closed_loop/val_geomean_ratio", v, g)
                    if v < best_val:
                        best_val, best_theta = v, np.asarray(es.mean).copy()
                bar.update(1)
                bar.set_postfix(fitness=f"{np.mean(fit):.3g}", best_val=f"{best_val:.4g}")
        summary = {
            "config": cfg.to_dict(),
            "generations_run": g,
            "seconds": round(time.perf_counter() - t0, 1),
            "start": start_name,
            "searched": int(theta0.size),
            "start_val_geomean_ratio": start_scores,
            "val_geomean_ratio_before": start_val,
            "val_geomean_ratio_after": best_val,
            "history": history,
            "n_train_conditions": n_steps,
            "n_train_profiles": len(tr_profiles),
            "n_val_conditions": len(val_scs),
            "n_val_profiles": n_prof_val,
            **({"n_train_extra": n_extra_tr, "n_val_extra": n_extra_val} if extra_scs else {}),
        }
        return with_head(weights, best_theta, keys), summary
