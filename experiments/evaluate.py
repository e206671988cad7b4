"""Closed-loop evaluation of controllers on scenarios through the env (one objective definition: eq. 21)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

import dcmotor_env  # noqa: F401  (registers the env)
from agents.base import Controller, Task, reset_controller
from dcmotor_env.params import PlantConfig
from dcmotor_env.scenario import Scenario


def run_episode(
    ctrl: Controller,
    scenario: Scenario,
    preset: str | PlantConfig = "paper",
    seed: int = 0,
    env: gym.Env | None = None,
) -> dict[str, Any]:
    """One episode; returns the last step's info (``metrics``, ``objective``) plus the traces per 0.01 s."""
    env = env or gym.make("DCMotorPID-v0", preset=preset)
    obs, info = env.reset(seed=seed, options=scenario.to_dict())
    u = env.unwrapped
    reset_controller(ctrl, seed, Task(scenario, u.plant, u.config.action_map, u.config.weights))
    t, w, sp, v, g = [], [], [], [], []
    while True:
        obs, _, te, tr, info = env.step(ctrl.act(obs, info))
        t.append(info["time_s"])
        w.append(info["omega_rpm"])
        sp.append(info["setpoint_rpm"])
        v.append(info["voltage_v"])
        g.append(info["gains"])
        if te or tr:
            break
    info["trace"] = {"time_s": t, "omega_rpm": w, "setpoint_rpm": sp, "voltage_v": v, "gains": g}
    return info


def objectives(ctrl: Controller, scenarios: Sequence[Scenario], preset: str = "paper") -> np.ndarray:
    env = gym.make("DCMotorPID-v0", preset=preset)
    return np.array(
        [run_episode(ctrl, s, preset, seed=i, env=env)["objective"] for i, s in enumerate(scenarios)]
    )
