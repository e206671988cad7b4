from __future__ import annotations

import dataclasses
import random

import numpy as np
import pytest
from scipy.optimize import differential_evolution

from agents.ga import ENGINES, Fitness, GAConfig, tune, tune_many
from dcmotor_env import Scenario, simulate
from dcmotor_env.actions import ActionMap
from dcmotor_env.batch import MotorBatch
from dcmotor_env.params import GainBounds, PlantConfig, get_preset


def de_reference(sc: Scenario) -> float:
    """scipy's differential evolution on the same objective and search space."""
    fit = Fitness([sc], get_preset("paper"), ActionMap(), (1, 1, 1, 1), 1)
    r = differential_evolution(
        lambda u: fit(np.ascontiguousarray(np.atleast_2d(u.T))),
        [(-1.0, 1.0)] * 3,
        vectorized=True,
        seed=0,
        maxiter=200,
        popsize=20,
        tol=1e-8,
        polish=False,
        updating="deferred",
    )
    return float(r.fun)


@pytest.mark.parametrize("trial", [1, 2])
@pytest.mark.parametrize("engine", ["pygad", "vectorized"])
def test_ga_within_10_percent_of_differential_evolution(trial: int, engine: str) -> None:
    # the plain GA alone lands 2-3x off on some seeds (a second basin at Kp ~ 0.25): each engine with
    # the labeller's polish and restart reaches DE's optimum
    sc = Scenario.trial(trial)
    ref = de_reference(sc)
    r = tune(sc, config=GAConfig(engine=engine, polish=6, polish_step=0.05, restarts=2), seed=0)
    assert r.objective <= 1.10 * ref, (r.objective, ref)
    # the reported gains really score that objective
    assert simulate(sc, r.gains, record="none").objective == pytest.approx(r.objective, rel=1e-12)
    assert r.history.shape == (51,) and np.all(np.diff(r.history) <= 1e-15)
    assert r.history[-1] >= r.objective  # the GA's best, which the polish only improves


def test_ga_is_seeded_and_leaves_global_rngs_alone() -> None:
    np.random.seed(123)  # noqa: NPY002 (the legacy global state is what must stay untouched)
    random.seed(123)
    before_np, before_py = np.random.get_state()[1].copy(), random.getstate()  # noqa: NPY002
    cfg = GAConfig(population=12, generations=4)
    a = tune("trial1", config=cfg, seed=5)
    b = tune("trial1", config=cfg, seed=5)
    c = tune("trial1", config=cfg, seed=6)
    assert np.array_equal(a.gains, b.gains) and a.objective == b.objective
    assert not np.array_equal(a.gains, c.gains)
    assert np.array_equal(np.random.get_state()[1], before_np)  # noqa: NPY002
    assert random.getstate() == before_py
    # the same SeedSequence object twice, the same run: pygad's start spawned a child from it, which
    # advanced its counter, so the second call drew another start population
    for engine in ENGINES:
        ss = np.random.SeedSequence(5)
        x, y = (tune("trial1", config=dataclasses.replace(cfg, engine=engine), seed=ss) for _ in range(2))
        assert np.array_equal(x.gains, y.gains), engine


def test_ga_copes_with_mostly_diverging_population() -> None:
    # Trial 2, paper preset: most random gain sets of the search box diverge (Kd above ~0.05), yet the
    # GA ranks them (finite penalty) and returns stable gains
    sc = Scenario.trial(2)
    u = np.random.default_rng(0).uniform(-1, 1, (400, 3))
    j = Fitness([sc], get_preset("paper"), ActionMap(), (1, 1, 1, 1), 1)(u)
    assert np.all(np.isfinite(j)) and np.mean(j >= 1e6) > 0.5
    r = tune(sc, config=GAConfig(population=20, generations=15), seed=1)
    assert np.isfinite(r.objective) and r.objective < 1.0
    assert not simulate(sc, r.gains, record="none").diverged


def test_vectorized_results_do_not_depend_on_grouping() -> None:
    scs = Scenario.heldout(4, 3)
    seeds = [np.random.SeedSequence(7, spawn_key=(i,)) for i in range(4)]
    cfg = GAConfig(population=10, generations=5, engine="vectorized")
    together = tune_many(scs, seeds, config=cfg)
    # the same SeedSequence objects again: using a seed must not change it
    alone = [tune_many([s], [ss], config=cfg)[0] for s, ss in zip(scs, seeds, strict=True)]
    for x, y in zip(together, alone, strict=True):
        assert np.array_equal(x.gains, y.gains) and x.objective == y.objective


@pytest.mark.parametrize("engine", ["vectorized", "pygad"])
def test_restarts_are_the_best_of_independent_runs(engine: str) -> None:
    # The vectorized engine runs all restarts in one search over the conditions repeated; the result
    # must still be, per condition, the better of the runs from the r-th spawned seeds (ties: the first).
    scs = Scenario.heldout(3, 4)
    seeds = [np.random.SeedSequence(11, spawn_key=(i,)) for i in range(3)]
    two = GAConfig(population=8, generations=2, engine=engine, polish=2, polish_iterations=5, restarts=2)
    one = dataclasses.replace(two, restarts=1)
    got = tune_many(scs, seeds, config=two)
    runs = [
        tune_many(
            scs, [np.random.SeedSequence(s.entropy, spawn_key=(*s.spawn_key, r)) for s in seeds], config=one
        )
        for r in range(2)
    ]
    for i, g in enumerate(got):
        want = runs[1][i] if runs[1][i].objective < runs[0][i].objective else runs[0][i]
        assert np.array_equal(g.gains, want.gains) and g.objective == want.objective
        # evaluations are a per-condition mean, rounded down in each call
        assert 0 <= g.evaluations - (runs[0][i].evaluations + runs[1][i].evaluations) <= 1


@pytest.mark.parametrize("noise_rpm", [0.0, 5.0])
def test_fitness_scores_each_point_as_its_own_simulation(noise_rpm: float) -> None:
    # Fitness reuses its batches (and, without sensor noise, copies one reset instead of resetting): a
    # point's objective is still the simulation of its condition, in any call and any order.
    plant = (
        get_preset("paper") if noise_rpm == 0.0 else PlantConfig(name="noisy", speed_noise_std_rpm=noise_rpm)
    )
    scs = [*Scenario.heldout(3, 8), Scenario.trial(1)]
    amap = ActionMap()
    fit = Fitness(scs, plant, amap, (1, 1, 1, 1), 2)
    rng = np.random.default_rng(0)
    for cond in ([0, 1, 2, 3], [3, 3, 0, 2], [1, 0, 3, 2]):
        u = rng.uniform(-1, 1, (4, 3))
        mb = MotorBatch(plant, 4, stats="objective")
        mb.reset([scs[c] for c in cond])
        mb.advance(amap.to_gains(u), fit.n_sub)
        np.testing.assert_array_equal(fit.pairs(np.array(cond), u), mb.objective())
    u = rng.uniform(-1, 1, (8, 3))
    mb = MotorBatch(plant, 8, stats="objective")
    mb.reset([s for s in scs for _ in range(2)])
    mb.advance(amap.to_gains(u), fit.n_sub)
    np.testing.assert_array_equal(fit(u), mb.objective())


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"population": 2}, "population"),
        ({"engine": "cma"}, "engine"),
        ({"mutation_probability": 1.5}, "mutation_probability"),
        ({"population": 10, "parents_mating": 11}, "parents_mating"),
        ({"elitism": 50}, "elitism"),
        ({"stable_only": 1}, "stable_only"),
    ],
)
def test_config_validation(kwargs: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        GAConfig(**kwargs)


def test_the_labeller_refuses_a_growing_loop_that_has_not_diverged_yet() -> None:
    """Condition 56 of a ``--seed 779`` dataset (a 36 rpm downward step): the search that does not
    check stability ends on (3.1055, 9.1521, 0.052444), a loop growing by 1.00003 per substep that is
    still finite at 1.5 s. The labeller searches that condition again with unstable gains counted as
    diverging; a condition whose search ends stable (condition 0) keeps the unconstrained result bit for
    bit, alone or among others, and a plant with a supply limit (where the loop chatters instead) is not
    checked."""
    from dataclasses import replace

    from agents.dataset import condition
    from agents.ga import LABELLER
    from dcmotor_env.metrics import DIVERGENCE_PENALTY
    from dcmotor_env.plant import closed_loop_stable

    paper = get_preset("paper")
    loose_cfg = replace(LABELLER, stable_only=False)
    (sc, ss), (sc0, ss0) = condition(779, 56), condition(779, 0)
    loose = tune(sc, config=loose_cfg, seed=ss)
    assert not closed_loop_stable(paper, loose.gains) and loose.objective < 2.0
    assert not simulate(sc, tuple(loose.gains)).diverged
    r = tune(sc, config=LABELLER, seed=ss)
    assert closed_loop_stable(paper, r.gains) and r.objective < 2.0
    assert r.objective == pytest.approx(simulate(sc, tuple(r.gains)).objective, rel=1e-9)
    both = tune_many([sc0, sc], [ss0, ss], config=LABELLER)
    assert np.array_equal(both[1].gains, r.gains) and both[1].objective == r.objective
    r0 = tune(sc0, config=loose_cfg, seed=ss0)
    assert np.array_equal(both[0].gains, r0.gains) and both[0].objective == r0.objective
    # what the check scores as diverging, and where it applies
    fit = Fitness([sc], paper, ActionMap(), (1, 1, 1, 1), 1, stable_only=True)
    u = ActionMap().to_action(np.array([loose.gains, r.gains]))
    assert fit(u)[0] == DIVERGENCE_PENALTY and fit(u)[1] < 2.0
    drive = Fitness([sc], get_preset("realistic"), ActionMap(), (1, 1, 1, 1), 1, stable_only=True)
    assert not drive.stable_only
    assert "stable_only" not in loose_cfg.to_dict() and LABELLER.to_dict()["stable_only"] is True
    assert tune_many([], [], config=replace(LABELLER, engine="pygad")) == []


def test_gain_box_warning_is_shown_once_per_message_however_many_tunes() -> None:
    # Regression: the start population's Sobol draw ran under warnings.catch_warnings, which resets the
    # once-per-message registry, so bench printed the same warning again for every scenario it tuned
    import warnings

    from scipy.stats import qmc

    from agents.ga import GainBoxWarning, sobol, warn_on_bounds

    def warn() -> None:  # the warning names the caller of the caller: one place for every call
        warn_on_bounds([np.array([1.0, 10.0, 0.01])], GainBounds(), "here")

    cfg = GAConfig(population=12, generations=2)
    tune("trial1", "realistic", config=cfg)  # numba loads its kernels under catch_warnings: first
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("default")  # Python's own rule: the first of each message and place
        for seed in range(3):
            warn()
            tune("trial1", "realistic", config=cfg, seed=seed)
    mine = [w for w in seen if issubclass(w.category, GainBoxWarning) and str(w.message).startswith("here:")]
    assert len(mine) == 1, [str(w.message) for w in seen]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        want = qmc.Sobol(3, scramble=True, seed=0).random(48)
    assert np.array_equal(sobol(48, 0), want)  # the points scipy gives, without its warning
