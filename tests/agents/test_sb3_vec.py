"""The batched SB3 VecEnv gives what DummyVecEnv over single envs gives, step for step."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize

import dcmotor_env  # noqa: F401
from agents.sb3_vec import INFO_METRICS, DCMotorSB3VecEnv

SHORT = {"omega0_rpm": 800.0, "setpoint_rpm": 1500.0, "load_torque_nm": 0.2, "duration_s": 0.05}


def dummy(n: int, **kw) -> DummyVecEnv:
    return DummyVecEnv([lambda: gym.make("DCMotorPID-v0", **kw) for _ in range(n)])


def rollout(venv, actions: np.ndarray) -> tuple[list, list]:
    obs = [venv.reset()]
    out = []
    for a in actions:
        venv.step_async(a)
        o, r, d, infos = venv.step_wait()
        obs.append(o)
        out.append((r.copy(), d.copy(), [dict(i) for i in infos]))
    return obs, out


@pytest.mark.parametrize(
    "options", [None, [SHORT, {"scenario": "trial1"}, {}, {**SHORT, "setpoint_rpm": 300.0}]]
)
@pytest.mark.parametrize(
    "kw", [{}, {"action_map": "residual", "action_decades": (1, 1, 1), "reward_j_scale": 1e-3}]
)
def test_identical_to_dummy_vec_env_with_autoreset(options, kw) -> None:
    """Random episodes (including divergences: random gains often diverge within 2 steps) and short
    scenarios, so that many auto-resets happen inside the 60 steps."""
    n, rng = 4, np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (60, n, 3)).astype(np.float32)
    ref, ours = dummy(n, **kw), DCMotorSB3VecEnv(n, **kw)
    for v in (ref, ours):
        v.seed(7)
        if options is not None:
            v.set_options(options)
    (o1, s1), (o2, s2) = rollout(ref, acts), rollout(ours, acts)
    np.testing.assert_array_equal(np.array(o1), np.array(o2))
    n_done = 0
    for (r1, d1, i1), (r2, d2, i2) in zip(s1, s2, strict=True):
        np.testing.assert_allclose(r1, r2, rtol=1e-6, atol=1e-9)
        np.testing.assert_array_equal(d1, d2)
        for a, b in zip(i1, i2, strict=True):
            assert a["TimeLimit.truncated"] == b["TimeLimit.truncated"]
            if "terminal_observation" in a:
                n_done += 1
                np.testing.assert_array_equal(a["terminal_observation"], b["terminal_observation"])
                assert a["objective"] == pytest.approx(b["objective"], rel=1e-12)
            else:
                assert "terminal_observation" not in b
            for k in ("omega_rpm", "current_a", "time_s"):
                assert a[k] == pytest.approx(b[k], rel=1e-12, abs=1e-12)
    assert n_done >= 4


def test_seeding_later_resets_and_wrappers() -> None:
    a, b = DCMotorSB3VecEnv(3), DCMotorSB3VecEnv(3)
    a.seed(5)
    b.seed(5)
    np.testing.assert_array_equal(a.reset(), b.reset())
    np.testing.assert_array_equal(a.reset(), b.reset())  # no new seed: each env keeps its generator
    mon = VecMonitor(DCMotorSB3VecEnv(2), info_keywords=("objective", *INFO_METRICS))
    mon.set_options(SHORT)
    mon.reset()
    for _ in range(5):
        _, _, dones, infos = mon.step(np.zeros((2, 3), dtype=np.float32))
    assert dones.all() and all("objective" in i["episode"] for i in infos)
    norm = VecNormalize(DCMotorSB3VecEnv(2))
    assert norm.reset().shape == (2, 5)


def test_sb3_trains_on_it() -> None:
    from stable_baselines3 import PPO

    venv = DCMotorSB3VecEnv(8)
    venv.seed(0)
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(256)
    assert model.num_timesteps == 256
    check_env(gym.make("DCMotorPID-v0"))  # the single env it mirrors passes SB3's checker
