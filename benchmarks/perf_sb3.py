"""SB3 training throughput: today's 4 Python env copies against the batched VecEnv, side by side.

    python -m benchmarks.perf_sb3 [--timesteps N] [--n-envs 256]

Prints steps/s of (1) environment stepping alone (a stable constant-gain policy, and random actions,
which diverge within a step or two and so reset almost every step) and (2) whole PPO training
(collection + updates), for SB3's ``make_vec_env`` of 4 ``DCMotorPID-v0`` envs with ``Monitor`` and
PPO's settings as ``train-sb3`` ran them before (``BEFORE``), and for ``agents.sb3_vec.DCMotorSB3VecEnv``
with the shipped recipe (``agents/hyperparams/ppo.yml``: its ``n_envs`` motors and hyperparameters), in
one run on the same machine, one torch thread each, and their ratio. PPO is timed on the default env
(where an untrained policy diverges and resets almost every step) and on the env options the shipped RL
models learn with (``train_sb3.RL_ENV_KWARGS``), each side with the same env; the batched side of the
latter also runs the shipped PPO's residual base (the gain table), which plain envs do not have.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

#: PPO as ``train-sb3`` ran it before the batched VecEnv (4 Python envs from ``make_vec_env``)
BEFORE = {"n_steps": 600, "batch_size": 300, "learning_rate": 3e-4, "gamma": 0.99, "n_epochs": 10}


def _python_envs(n: int, seed: int, **env_kwargs: Any) -> Any:
    import gymnasium as gym
    from stable_baselines3.common.env_util import make_vec_env

    import dcmotor_env  # noqa: F401

    return make_vec_env(lambda: gym.make("DCMotorPID-v0", **env_kwargs), n_envs=n, seed=seed)


def _batched(n: int, seed: int, **env_kwargs: Any) -> Any:
    from agents.sb3_vec import DCMotorSB3VecEnv

    v = DCMotorSB3VecEnv(n, **env_kwargs)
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

    from experiments.train_sb3 import RL_ENV_KWARGS, SHIPPED_RECIPE, load_conf

    conf = load_conf("ppo")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--timesteps", type=int, default=None, help="PPO steps per run (default: 4 rollouts)")
    ap.add_argument("--n-envs", type=int, default=conf["n_envs"], help="motors in the batched VecEnv")
    a = ap.parse_args(argv)
    for flag, val in (("--timesteps", a.timesteps), ("--n-envs", a.n_envs)):
        if val is not None and val < 1:
            ap.error(f"{flag} {val}: must be an int >= 1")
    torch.set_num_threads(1)
    n = a.n_envs
    before_hp = dict(BEFORE)
    after_hp = dict(conf["hyperparams"])  # the shipped recipe (agents/hyperparams/ppo.yml)
    if n != conf["n_envs"]:  # keep the file's number of minibatches per rollout
        after_hp["batch_size"] = after_hp["batch_size"] * n // conf["n_envs"]
    steps = a.timesteps or 4 * after_hp["n_steps"] * n
    res = {
        "env_stable_before": env_steps_per_s(_python_envs(4, 0), 600, random=False),
        "env_stable_after": env_steps_per_s(_batched(n, 0), 150, random=False),
        "env_random_before": env_steps_per_s(_python_envs(4, 0), 600, random=True),
        "env_random_after": env_steps_per_s(_batched(n, 0), 60, random=True),
    }
    # the shipped PPO's env: the residual map, and (batched only: plain envs have none) its base
    rl_after = {**RL_ENV_KWARGS, "residual_base": SHIPPED_RECIPE["paper"]["ppo"]["residual_base"]}
    for tag, kw, kw_after in (("default", {}, {}), ("rl", RL_ENV_KWARGS, rl_after)):
        res[f"ppo_{tag}_before"] = ppo_steps_per_s(_python_envs(4, 0, **kw), steps, **before_hp)
        res[f"ppo_{tag}_after"] = ppo_steps_per_s(_batched(n, 0, **kw_after), steps, **after_hp)
    print(f"SB3 throughput, steps/s (1 torch thread); before: make_vec_env 4 envs, after: batched {n} envs")
    print(f"{'':52}{'before':>10}{'after':>10}{'ratio':>8}")
    for key, label in (
        ("env_stable", "env steps, stable gains"),
        ("env_random", "env steps, random actions"),
        ("ppo_default", "PPO training (collect + update), default env"),
        ("ppo_rl", "PPO training, the shipped PPO's env (residual map)"),
    ):
        b, x = res[f"{key}_before"], res[f"{key}_after"]
        print(f"{label:52}{b:10.0f}{x:10.0f}{x / b:7.1f}x")
    print(f"PPO before: {before_hp}\nPPO after ({conf['path']}): {after_hp}\n{steps} steps per PPO run")
    print(f"shipped PPO's env: {RL_ENV_KWARGS}; after: also {rl_after['residual_base']} as the residual base")
    return res


if __name__ == "__main__":
    main()
