"""Speed-sensor noise: the PID measures w + n, n ~ N(0, sigma) drawn anew each substep, seeded."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from dcmotor_env import PRESETS, PlantConfig, Scenario, simulate
from dcmotor_env.batch import MotorBatch

RAD = np.pi / 30
NOISY = PlantConfig(name="noisy", speed_noise_std_rpm=10.0)


def recovered_noise(sigma_rpm: float, seed: int = 0) -> np.ndarray:
    # with Kp = 1 alone, V_k = sp - (w_k + n_k) [rad/s], so n_k follows from the trace
    plant = PlantConfig(name="n", speed_noise_std_rpm=sigma_rpm)
    r = simulate(Scenario(1000, 1200, 0.1, 1.0), (1.0, 0.0, 0.0), preset=plant, noise_seed=seed)
    w_prev = np.concatenate([[1000.0], r.omega_rpm[:-1]]) * RAD
    return (1200 * RAD - w_prev - r.voltage_v) / RAD


def test_noise_statistics() -> None:
    n = recovered_noise(10.0)
    assert n.std() == pytest.approx(10.0, rel=0.03)
    assert abs(n.mean()) < 0.3  # 10 / sqrt(10000) * 3
    assert abs(np.corrcoef(n[1:], n[:-1])[0, 1]) < 0.03
    np.testing.assert_allclose(recovered_noise(0.0), 0.0, atol=1e-9)


def test_zero_noise_is_the_noise_free_plant() -> None:
    a = simulate("trial1", (2.05, 10.0, 0.009))
    b = simulate("trial1", (2.05, 10.0, 0.009), preset=PlantConfig(name="z", speed_noise_std_rpm=0.0))
    np.testing.assert_array_equal(a.omega_rpm, b.omega_rpm)


def test_noise_is_seeded_and_independent_of_call_splitting() -> None:
    a = simulate("trial1", (2.05, 10.0, 0.009), preset=NOISY, noise_seed=3)
    b = simulate("trial1", (2.05, 10.0, 0.009), preset=NOISY, noise_seed=3)
    c = simulate("trial1", (2.05, 10.0, 0.009), preset=NOISY, noise_seed=4)
    np.testing.assert_array_equal(a.omega_rpm, b.omega_rpm)
    assert not np.array_equal(a.omega_rpm, c.omega_rpm)
    sc = Scenario.trial(1)
    one, many = MotorBatch(NOISY, 1), MotorBatch(NOISY, 1)
    key = np.array([12345], dtype=np.uint64)
    one.reset([sc], noise_keys=key)
    many.reset([sc], noise_keys=key)
    g = np.array([[2.0, 9.0, 0.005]])
    one.advance(g, 15000)
    for chunk in (1, 99, 5000, 9900):
        many.advance(g, chunk)
    np.testing.assert_array_equal(one.x, many.x)
    # the first derivative sample stays 0 with noise: V_0 = Kp e_0 + Ki e_0 dt
    r = simulate(Scenario(1000, 1200, 0.1, 0.01), (1.0, 5.0, 0.5), preset=NOISY)
    n0 = recovered_noise(10.0)[0]
    e0 = (200.0 - n0) * RAD
    assert r.voltage_v[0] == pytest.approx(1.0 * e0 + 5.0 * e0 * 1e-4, rel=1e-9)


def test_noisy_env_checker_determinism_and_vector_equality() -> None:
    from gymnasium.utils.env_checker import check_env

    check_env(gym.make("DCMotorPID-v0", preset=NOISY).unwrapped)
    acts = np.random.default_rng(0).uniform(-1, 1, (160, 4, 3)).astype(np.float32)
    venv = gym.make_vec("DCMotorPID-v0", num_envs=4, vectorization_mode="vector_entry_point", preset=NOISY)
    ref = gym.vector.SyncVectorEnv([lambda: gym.make("DCMotorPID-v0", preset=NOISY) for _ in range(4)])
    x0, y0 = venv.reset(seed=5)[0], ref.reset(seed=5)[0]
    np.testing.assert_array_equal(x0, y0)
    for a in acts:
        x, y = venv.step(a), ref.step(a)
        for k in range(4):
            np.testing.assert_array_equal(x[k], y[k])
    assert PRESETS["realistic"].speed_noise_std_rpm == 0.0
