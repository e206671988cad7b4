"""SB3 training throughput: today's 4 Python env copies against the batched VecEnv, side by side.

    python -m experiments.perf_sb3 [--timesteps 38400] [--n-envs 64]

Prints steps/s of (1) environment stepping alone (a stable constant-gain policy, and random actions,
which diverge within a step or two and so reset almost every step) and (2) whole PPO training
(collection + updates), for SB3's ``make_vec_env`` of 4 ``DCMotorPID-v0`` envs with ``Monitor`` (what
``train-sb3`` used before) and for ``agents.sb3_vec.DCMotorSB3VecEnv`` with ``--n-envs`` motors, in one
run on the same machine, one torch thread each, and their ratio.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

#: PPO as ``train-sb3`` ran it before the batched VecEnv (4 Python envs from ``make_vec_env``)
BEFORE = {"n_steps": 600, "batch_size": 300, "learning_rate": 3e-4, "gamma": 0.99, "n_epochs": 10}


def _python_envs(n: int, seed: int) -> Any:
    import gymnasium as gym
    from stable_baselines3.common.env_util import make_vec_env

    import dcmotor_env  # noqa: F401

    return make_vec_env(lambda: gym.make("DCMotorPID-v0"), n_envs=n, seed=seed)


def _batched(n: int, seed: int) -> Any:
    from agents.sb3_vec import DCMotorSB3VecEnv

    v = DCMotorSB3VecEnv(n)
    v.seed(seed)
    return v


def env_steps_per_s(venv: Any, steps: int, random: bool) -> float:
    from agents.fixed import FixedController
    from dcmotor_env.actions import ActionMap

    rng = np.random.default_rng(0)
    stable = np.tile(ActionMap().to_action(FixedController().gains).astype(np.float32), (venv.num_envs, 1))
    venv.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        a = rng.uniform(-1, 1, (venv.num_envs, 3)).astype(np.float32) if random else stable
        venv.step(a)
    return steps * venv.num_envs / (time.perf_counter() - t0)


def ppo_steps_per_s(venv: Any, timesteps: int, **hp: Any) -> float:
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", venv, seed=0, device="cpu", verbose=0, **hp)
    t0 = time.perf_counter()
    model.learn(timesteps)
    return model.num_timesteps / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> dict[str, float]:
    import torch

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--timesteps", type=int, default=38_400, help="PPO steps per configuration")
    ap.add_argument("--n-envs", type=int, default=64, help="motors in the batched VecEnv")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    n = a.n_envs
    before_hp = dict(BEFORE)
    # same epochs and learning rate; n_steps x n_envs per rollout and minibatches sized for the batch
    after_hp = {**before_hp, "n_steps": 150, "batch_size": 150 * n // 4}
    res = {
        "env_stable_before": env_steps_per_s(_python_envs(4, 0), 600, random=False),
        "env_stable_after": env_steps_per_s(_batched(n, 0), 150, random=False),
        "env_random_before": env_steps_per_s(_python_envs(4, 0), 600, random=True),
        "env_random_after": env_steps_per_s(_batched(n, 0), 60, random=True),
        "ppo_before": ppo_steps_per_s(_python_envs(4, 0), a.timesteps, **before_hp),
        "ppo_after": ppo_steps_per_s(_batched(n, 0), a.timesteps, **after_hp),
    }
    print(f"SB3 throughput, steps/s (1 torch thread); before: make_vec_env 4 envs, after: batched {n} envs")
    print(f"{'':34}{'before':>10}{'after':>10}{'ratio':>8}")
    for key, label in (
        ("env_stable", "env steps, stable gains"),
        ("env_random", "env steps, random actions"),
        ("ppo", "PPO training (collect + update)"),
    ):
        b, x = res[f"{key}_before"], res[f"{key}_after"]
        print(f"{label:34}{b:10.0f}{x:10.0f}{x / b:7.1f}x")
    print(f"PPO before: {before_hp}\nPPO after:  {after_hp}")
    return res


if __name__ == "__main__":
    main()
