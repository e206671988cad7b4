from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import dcmotor_env


@pytest.mark.parametrize("preset", ["paper", "realistic"])
def test_vector_env_equals_n_single_envs(preset: str) -> None:
    n = 5
    venv = gym.make_vec("DCMotorPID-v0", num_envs=n, vectorization_mode="vector_entry_point", preset=preset)
    ref = gym.vector.SyncVectorEnv([lambda: gym.make("DCMotorPID-v0", preset=preset) for _ in range(n)])
    o1, i1 = venv.reset(seed=11)
    o2, i2 = ref.reset(seed=11)
    assert o1.tobytes() == o2.tobytes()
    np.testing.assert_array_equal(i1["omega_rpm"], i2["omega_rpm"])
    rng = np.random.default_rng(0)
    ended = 0
    for t in range(320):  # crosses two autoresets
        a = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
        x, y = venv.step(a), ref.step(a)
        for k in range(4):
            np.testing.assert_array_equal(x[k], y[k], err_msg=f"step {t}, item {k}")
        for key in ("omega_rpm", "voltage_v", "gains", "time_s"):
            np.testing.assert_array_equal(x[4][key], y[4][key], err_msg=key)
        if "objective" in y[4]:
            ended += int(y[4]["_objective"].sum())
            np.testing.assert_array_equal(x[4]["_objective"], y[4]["_objective"])
            np.testing.assert_allclose(x[4]["objective"], y[4]["objective"], rtol=1e-12)
    assert ended >= n


def test_vector_env_contract() -> None:
    venv = gym.make_vec("DCMotorPID-v0", num_envs=3, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        venv.step(np.full((3, 3), np.nan))
    obs, _info = venv.reset(seed=0, options={"scenario": "trial3", "seed": 1})
    assert obs.shape == (3, 5) and venv.observation_space.contains(obs)
    assert all(s == dcmotor_env.Scenario.trial(3, seed=1) for s in venv.unwrapped.scenarios)


def test_per_env_scenarios_option() -> None:
    scs = [
        dcmotor_env.Scenario.trial(1),
        dcmotor_env.Scenario.trial(2),
        dcmotor_env.Scenario(700, 100, 0.1, 1.5),
    ]
    venv = gym.make_vec("DCMotorPID-v0", num_envs=3, vectorization_mode="vector_entry_point")
    _, info = venv.reset(seed=0, options={"scenarios": [scs[0], scs[1].to_dict(), scs[2]]})
    assert venv.unwrapped.scenarios == scs
    np.testing.assert_allclose(info["setpoint_rpm"], [1500.0, 2000.0, 100.0])
    with pytest.raises(ValueError, match="num_envs"):
        venv.reset(options={"scenarios": scs[:2]})
    with pytest.raises(ValueError, match="combined"):
        venv.reset(options={"scenarios": scs, "duration_s": 1.0})


def test_step_before_reset_and_empty_reset_mask_are_clear() -> None:
    import gymnasium as gym

    from dcmotor_env.vector import DCMotorPIDVectorEnv

    v = DCMotorPIDVectorEnv(num_envs=3)
    with pytest.raises(gym.error.ResetNeeded, match="reset"):  # was a ZeroDivisionError
        v.step(np.zeros((3, 3)))
    with pytest.raises(gym.error.ResetNeeded, match="first reset"):
        v.reset(options={"reset_mask": np.array([True, False, False])})
    obs, _ = v.reset(seed=1)
    again, info = v.reset(options={"reset_mask": np.zeros(3, dtype=bool)})  # nothing to reset
    np.testing.assert_array_equal(obs, again)
    assert info["time_s"].shape == (3,)


def test_vector_episode_objective_is_eq21_of_the_segments_on_a_multi_segment_profile() -> None:
    """The vector env scores ended episodes from the kernel's accumulators in one call; on Trial 3 (five
    set-point segments) that is the mean of eq. 21 over the segments' metrics, as the single env gives."""
    from dcmotor_env import metrics as mt
    from dcmotor_env.actions import ActionMap
    from dcmotor_env.params import NOMINAL_GAINS

    n = 3
    venv = gym.make_vec("DCMotorPID-v0", num_envs=n, vectorization_mode="vector_entry_point")
    single = gym.make("DCMotorPID-v0")
    a = np.tile(ActionMap().to_action(np.asarray(NOMINAL_GAINS) * [1.0, 1.0, 0.5]), (n, 1))
    venv.reset(seed=0, options={"scenario": "trial3", "seed": 4})
    single.reset(seed=0, options={"scenario": "trial3", "seed": 4})
    for _ in range(500):
        *_, info = venv.step(a)
        *_, ref = single.step(a[0])
    assert info["_objective"].all()
    segs = info["metrics"][0]["segments"]
    assert len(segs) == 5
    np.testing.assert_allclose(info["objective"], ref["objective"], rtol=1e-12)
    np.testing.assert_allclose(info["objective"][0], mt.episode_objective(segs), rtol=1e-12)
