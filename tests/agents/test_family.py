"""The family scheduler: seeded draws within the family, a fitness that is the harness's eq. 21 on each
motor's own plant, a training run whose checkpoint loads and acts on a family motor, checked config."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from agents import checkpoint as ck
from agents.family import (
    FamilyConfig,
    FamilyPairs,
    draw_motors,
    draw_pairs,
    motor_plant,
    read_labels,
    shipped_start,
    train_family,
)
from agents.phase import PhaseFitness, PhaseScheduler, meta_for, unflatten
from dcmotor_env.evaluation import evaluate
from dcmotor_env.params import get_preset
from dcmotor_env.scenario import Scenario

PLANT = get_preset("realistic")


def test_the_draw_is_seeded_and_within_the_spread() -> None:
    for draw in ("uniform", "log-uniform"):
        cfg = FamilyConfig(draw=draw)
        motors = draw_motors(cfg, 40, seed=5)
        assert motors == draw_motors(cfg, 40, seed=5)
        assert motors[10:15] == draw_motors(cfg, 5, seed=5, first=10)  # motor i does not depend on n
        assert motors[:5] != draw_motors(cfg, 5, seed=6)
        m0 = PLANT.motor
        for m in motors:
            for c in ("j", "ra", "la"):
                assert 0.7 <= getattr(m, c) / getattr(m0, c) <= 1.3
            assert (m.kt, m.ke, m.b) == (m0.kt, m0.ke, m0.b)
        f = np.array([m.j / m0.j for m in motors])
        assert f.min() < 0.85 and f.max() > 1.15  # the draws span the family
    pairs = draw_pairs(FamilyConfig(conditions=3), 2, seed=5, first=1)
    assert pairs.motor_index == (0, 0, 0, 1, 1, 1) and pairs.motors == tuple(
        draw_motors(FamilyConfig(), 2, 5, 1)
    )
    from agents.dataset import condition

    assert pairs.scenarios[4] == condition(5, 2 * 3 + 1)[0]  # motor 2 of the seed, its condition 1


def _pairs() -> FamilyPairs:
    cfg = FamilyConfig()
    motors = tuple(draw_motors(cfg, 3, seed=2))
    scs = (
        Scenario(1000, 2000, 0.1, duration_s=0.6),
        Scenario(2500, 300, 0.4, duration_s=0.6),
        Scenario(500, [[0, 1500], [0.3, 700]], [[0, 0.1], [0.25, 0.3]], duration_s=0.6),
        Scenario(2000, 2600, 0.2, duration_s=0.6),
    )
    return FamilyPairs(motors, scs, (np.random.SeedSequence(0),) * 4, (0, 1, 2, 0))


def test_the_per_motor_fitness_is_the_harness_objective_on_each_motor() -> None:
    cfg = FamilyConfig(hidden=4)
    pcfg, spec = cfg.phase_config(), cfg.motor_spec()
    pairs = _pairs()
    rng = np.random.default_rng(0)
    th = rng.normal(0, 0.3, (2, (7 + 3) * 4 + 4 + 4 * 9 + 9))
    for motor_spec, n_motor in ((spec, 3), (None, 0)):  # with and without the motor features
        t = th[:, : th.shape[1] - 3 * 4] if n_motor == 0 else th
        j = PhaseFitness(pairs.scenarios, PLANT, pcfg, pairs.pair_motors, motor_spec)(t)
        meta = meta_for(pcfg, PLANT, {}, {}, motor_spec)
        for c in range(2):
            ctrl = PhaseScheduler({k: v[0] for k, v in unflatten(t[c], pcfg, n_motor).items()}, meta)
            for p, (sc, m) in enumerate(zip(pairs.scenarios, pairs.pair_motors, strict=True)):
                (run,) = evaluate([("c", ctrl)], [sc], motor_plant(PLANT, m), workers=0)
                assert j[c, p] == run.objective  # bit for bit
    with pytest.raises(ValueError, match="the plant's kt and b"):
        PhaseFitness(pairs.scenarios[:1], PLANT, pcfg, [PLANT.motor.scaled(kt=1.1)], spec)


def test_the_motor_features_change_the_gains_and_the_shipped_start_acts_as_shipped() -> None:
    cfg = FamilyConfig()
    pcfg, spec = cfg.phase_config(), cfg.motor_spec()
    ship = PhaseScheduler.load(preset="realistic")
    theta = shipped_start(cfg)
    ctrl = PhaseScheduler(
        {k: v[0] for k, v in unflatten(theta, pcfg, 3).items()}, meta_for(pcfg, PLANT, {}, {}, spec)
    )
    sc = [Scenario(1000, 2000, 0.1, duration_s=0.3)]
    motor = draw_motors(cfg, 1, seed=3)[0]
    a, b = (
        evaluate([(n, c)], sc, motor_plant(PLANT, motor), workers=0)[0] for n, c in (("s", ship), ("f", ctrl))
    )
    np.testing.assert_array_equal(a.gains, b.gains)
    # an input weight on log(J / J0): other gains on a heavier motor
    w = {k: v[0].copy() for k, v in unflatten(theta, pcfg, 3).items()}
    w["w1"][7] = 0.5
    ctrl = PhaseScheduler(w, meta_for(pcfg, PLANT, {}, {}, spec))
    g = [
        evaluate([("f", ctrl)], sc, motor_plant(PLANT, PLANT.motor.scaled(j=f)), workers=0)[0].gains[0]
        for f in (1.0, 1.2)
    ]
    assert not np.array_equal(g[0], g[1])


def test_a_tiny_training_writes_a_checkpoint_that_runs_on_a_family_motor(tmp_path: Path) -> None:
    cfg = FamilyConfig(
        n_motors=2,
        n_val_motors=1,
        conditions=1,
        hidden=2,
        generations=2,
        popsize=4,
        val_every=1,
        start="constant",
    )
    res = train_family(tmp_path / "f", cfg, log=lambda s: None)
    assert (res["n_train_pairs"], res["n_val_pairs"], res["generations_run"]) == (2, 1, 2)
    assert res["val_geomean_ratio_after"] <= res["val_geomean_ratio_before"]
    ctrl = PhaseScheduler.load(tmp_path / "f", preset="realistic")
    assert ctrl.motor_spec == cfg.motor_spec() and ctrl.meta["family"]["nominal_plant"] == PLANT.to_dict()
    assert ctrl.meta["train_config"] == cfg.to_dict()
    got, pairs, gains, j = read_labels(tmp_path / "f")
    assert got == cfg and len(pairs.scenarios) == 2 and gains.shape == (2, 3) and np.all(j > 0)
    motor = draw_motors(cfg, 1, seed=9)[0]
    (run,) = evaluate(
        [("family", ctrl)], [Scenario(800, 2400, 0.2, duration_s=0.3)], motor_plant(PLANT, motor)
    )
    assert math.isfinite(run.objective) and not run.diverged
    # an edited motor record is refused (the contract's hashes), as a bad one is
    meta = ctrl.meta
    bad = {**meta, "model": {**meta["model"], "motor": {**meta["model"]["motor"], "scale": -1.0}}}
    with pytest.raises(ck.CheckpointError, match="field model"):
        PhaseScheduler(ctrl.weights, bad)


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"spread": 1.5}, "FamilyConfig.spread = 1.5: must be a number in (0, 1)"),
        ({"draw": "normal"}, "FamilyConfig.draw = 'normal': must be one of"),
        ({"constants": ("kt",)}, "FamilyConfig.constants = ('kt',): must be distinct names of"),
        ({"constants": ("j", "j")}, "FamilyConfig.constants"),
        ({"n_motors": 0}, "FamilyConfig.n_motors = 0: must be an int >= 1"),
        ({"preset": "nope"}, "FamilyConfig.preset = 'nope': must be one of"),
        ({"minutes": -1.0}, "FamilyConfig.minutes = -1.0: must be a finite number > 0"),
        ({"start": "best"}, "FamilyConfig.start = 'best': must be one of"),
    ],
)
def test_the_config_is_checked(kw: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=re.escape(needle)):
        FamilyConfig(**kw)
