from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from agents.base import Controller, Task, reset_controller
from agents.fixed import NOMINAL_GAINS, FixedController
from agents.ga import GAConfig, GAOracleController
from dcmotor_env import Scenario, simulate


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
    np.testing.assert_allclose(info["gains"], NOMINAL_GAINS, rtol=1e-6)
    assert info["objective"] == pytest.approx(simulate("trial1", info["gains"], record="none").objective)
    with pytest.raises(ValueError, match="gains"):
        FixedController((1.0, -1.0, 0.0))


def test_ga_oracle_tunes_per_scenario() -> None:
    ctrl = GAOracleController(GAConfig(population=16, generations=8))
    sc = Scenario(1200.0, 1800.0, 0.3, 1.0)
    info = run_episode(ctrl, sc.to_dict())
    assert ctrl.result is not None
    # the env's run of the oracle's action scores (to float32 action rounding) what the GA found
    assert info["objective"] == pytest.approx(ctrl.result.objective, rel=1e-3)
    with pytest.raises(ValueError, match="task"):
        ctrl.reset(seed=0)
