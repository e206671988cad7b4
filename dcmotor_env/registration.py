"""Gymnasium registration of ``DCMotorPID-v0`` (also reachable as ``dcmotor_env:DCMotorPID-v0``)."""

from __future__ import annotations

import gymnasium as gym

ENV_ID = "DCMotorPID-v0"


def register_envs() -> None:
    if ENV_ID in gym.registry:
        return
    # No max_episode_steps: the env truncates itself at the scenario's duration (Trial 3 has 500 steps).
    gym.register(
        id=ENV_ID,
        entry_point="dcmotor_env.env:DCMotorPIDEnv",
        vector_entry_point="dcmotor_env.vector:DCMotorPIDVectorEnv",
    )
