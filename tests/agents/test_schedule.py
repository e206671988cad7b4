"""The schedule oracle (agents.schedule) and the plant's labeller (agents.ga.labeller)."""

from __future__ import annotations

import numpy as np
import pytest

import dcmotor_env
from agents.ga import DRIVE_LABELLER, LABELLER, labeller
from agents.registry import parse_specs
from agents.schedule import (
    ScheduleConfig,
    ScheduleFitness,
    ScheduleOracleController,
    columns,
    tune_schedules,
)
from dcmotor_env.actions import ActionMap
from dcmotor_env.evaluation import evaluate
from dcmotor_env.params import get_preset
from dcmotor_env.scenario import Scenario, random_profiles

REAL = get_preset("realistic")
QUICK = ScheduleConfig(population=8, generations=25, restarts=1)


def test_columns_count_decisions_from_each_setpoint_change() -> None:
    step = Scenario(1000.0, 2000.0, 0.1, 0.05)
    assert columns(step, REAL, 3).tolist() == [0, 1, 2, 2, 2]
    prof = Scenario(1000.0, [[0.0, 2000.0], [0.03, 500.0]], 0.1, 0.06)
    assert columns(prof, REAL, 3).tolist() == [0, 1, 2, 3, 4, 5]
    assert columns(prof, REAL, 1).tolist() == [0, 0, 0, 1, 1, 1]


def test_fitness_is_the_simulation_of_the_schedule() -> None:
    """Eq. 21 the search scores equals simulate's for the same (n_steps, 3) gain schedule."""
    amap = ActionMap()
    scs = [Scenario.trial(1), random_profiles(1, 5)[0]]
    fit = ScheduleFitness(scs, REAL, 3, amap)
    rng = np.random.default_rng(0)
    u = rng.uniform(-0.3, 0.3, (2, fit.width, 3)) + amap.to_action(np.array([0.3, 9.0, 0.001]))
    j = fit(np.arange(2), u)
    for i, s in enumerate(scs):
        sched = amap.to_gains(np.clip(u[i], -1, 1))[fit.cols[i]]
        ref = dcmotor_env.simulate(s, sched, preset=REAL, record="none").objective
        assert j[i] == pytest.approx(ref, rel=1e-12)


def test_schedule_oracle_beats_its_constant_start_and_replays_exactly() -> None:
    scs = [Scenario.trial(1), Scenario(2600.0, 400.0, 0.3)]
    res = tune_schedules(scs, REAL, seeds=[np.random.SeedSequence([3, i]) for i in range(2)])
    for r in res:
        assert r.objective <= r.constant_objective
    # on Trial 1 adapting after the first decision gains at least 5 % (measured: 14 %)
    assert res[0].objective < 0.95 * res[0].constant_objective
    # a condition's result does not depend on the company it was searched in
    alone = tune_schedules(scs[1:], REAL, seeds=[np.random.SeedSequence([3, 1])])
    assert alone[0].objective == res[1].objective
    # the controller plays the schedule back through the env: the harness scores what the search did
    ctrl = ScheduleOracleController(QUICK)
    (run,) = evaluate([("sched", ctrl)], [scs[0]], REAL, seed=0)
    ss = np.random.SeedSequence([0, 0])
    (again,) = tune_schedules([scs[0]], REAL, config=QUICK, seeds=[ss])
    assert run.objective == pytest.approx(again.objective, rel=1e-12)


def test_schedule_config_errors_name_field_value_and_rule() -> None:
    with pytest.raises(ValueError, match=r"ScheduleConfig.phases = 0: must be an int >= 1"):
        ScheduleConfig(phases=0)
    with pytest.raises(ValueError, match=r"ScheduleConfig.sigma = 2: must be a number in \(0, 1\]"):
        ScheduleConfig(sigma=2)
    with pytest.raises(ValueError, match="schedule-oracle takes no argument"):
        parse_specs(["schedule-oracle=x"])[0].build("realistic")


def test_the_labeller_follows_the_plant() -> None:
    from agents.dataset import LabelConfig

    assert labeller("paper") is LABELLER and labeller(REAL) is DRIVE_LABELLER
    assert LabelConfig(n=1, seed=0, preset="realistic").ga == DRIVE_LABELLER
    assert LabelConfig(n=1, seed=0).ga == LABELLER
    assert parse_specs(["ga-oracle"])[0].build("realistic").config == DRIVE_LABELLER
    assert parse_specs(["ga-oracle"])[0].build("paper").config == LABELLER
