from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from agents.fixed import NOMINAL_GAINS, FixedController
from agents.ga import GAConfig, GAOracleController
from dcmotor_env import Scenario, simulate
from dcmotor_env.controller import Controller, Task, reset_controller


def run_episode(ctrl: Controller, options: dict, preset: str = "paper") -> dict:
    env = gym.make("DCMotorPID-v0", preset=preset)
    obs, info = env.reset(seed=0, options=options)
    u = env.unwrapped
    reset_controller(ctrl, 0, Task(u.scenario, u.plant, u.config.action_map, u.config.weights))
    while True:
        obs, _, te, tr, info = env.step(ctrl.act(obs, info))
        if te or tr:
            return info


def test_fixed_controller_reproduces_simulate() -> None:
    ctrl = FixedController()
    assert isinstance(ctrl, Controller)
    info = run_episode(ctrl, {"scenario": "trial1"})
    np.testing.assert_allclose(info["gains"], NOMINAL_GAINS, rtol=1e-14)
    assert info["objective"] == pytest.approx(simulate("trial1", info["gains"], record="none").objective)
    # the stated gains, not their float32 rounding (Kp 2.0499998: J 0.0417 instead of 0.0455 here)
    info = run_episode(FixedController(), {"scenario": "trial1"}, preset="realistic")
    j = simulate("trial1", NOMINAL_GAINS, preset="realistic", record="none").objective
    assert info["objective"] == pytest.approx(j, rel=1e-9) and j == pytest.approx(0.04555, abs=1e-5)
    with pytest.raises(ValueError, match="gains"):
        FixedController((1.0, -1.0, 0.0))


def test_ga_oracle_tunes_per_scenario() -> None:
    ctrl = GAOracleController(GAConfig(population=16, generations=8))
    sc = Scenario(1200.0, 1800.0, 0.3, 1.0)
    info = run_episode(ctrl, sc.to_dict())
    assert ctrl.result is not None
    # the env's run of the oracle's action scores what the GA found (its action is float64, exact)
    assert info["objective"] == pytest.approx(ctrl.result.objective, rel=1e-9)
    with pytest.raises(ValueError, match="task"):
        ctrl.reset(seed=0)
