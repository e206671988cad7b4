from __future__ import annotations

import pickle
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dcmotor_env
from dcmotor_env import Scenario, simulate
from dcmotor_env import metrics as mt
from dcmotor_env.env import DCMotorPIDEnv

PRESETS = ("paper", "realistic")


@pytest.mark.parametrize("preset", PRESETS)
def test_gymnasium_and_sb3_checkers_silent(preset: str) -> None:
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make("DCMotorPID-v0", preset=preset).unwrapped)
        check_env(gym.make("DCMotorPID-v0", preset=preset, render_mode="rgb_array").unwrapped)
        sb3_check_env(DCMotorPIDEnv(preset=preset), warn=True)
        # the passive checker wraps gym.make envs: a whole episode raises no warning
        env = gym.make("DCMotorPID-v0", preset=preset)
        env.reset(seed=0)
        done = False
        while not done:
            _, _, te, tr, _ = env.step(env.action_space.sample())
            done = te or tr


def test_make_without_prior_import() -> None:
    code = (
        "import gymnasium as gym; e = gym.make('dcmotor_env:DCMotorPID-v0'); e.reset(seed=0); "
        "print(e.unwrapped.__class__.__name__)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "DCMotorPIDEnv"


def test_unknown_make_keyword_raises() -> None:
    with pytest.raises(TypeError):
        gym.make("DCMotorPID-v0", presett="paper")
    with pytest.raises(ValueError, match="preset"):
        gym.make("DCMotorPID-v0", preset="fast")
    with pytest.raises(ValueError, match="render_mode"), pytest.warns(UserWarning):
        gym.make("DCMotorPID-v0", render_mode="ansi")


def run_episode(env: gym.Env, seed: int, actions: np.ndarray, options: dict | None = None):
    obs, info = env.reset(seed=seed, options=options)
    out = [obs]
    rewards = []
    for a in actions:
        obs, r, te, tr, info = env.step(a)
        out.append(obs)
        rewards.append(r)
        if te or tr:
            break
    return np.array(out), np.array(rewards), info


def test_same_seed_bit_identical() -> None:
    acts = np.random.default_rng(0).uniform(-1, 1, (150, 3)).astype(np.float32)
    e1, e2 = gym.make("DCMotorPID-v0"), gym.make("DCMotorPID-v0")
    o1, r1, i1 = run_episode(e1, 42, acts)
    o2, r2, i2 = run_episode(e2, 42, acts)
    assert o1.tobytes() == o2.tobytes() and r1.tobytes() == r2.tobytes()
    assert i1["objective"] == i2["objective"]
    o3, _, _ = run_episode(e1, 43, acts)
    assert o3.tobytes() != o1.tobytes()


def test_pickle_round_trip() -> None:
    env = gym.make("DCMotorPID-v0", preset="realistic")
    env.reset(seed=3)
    a = np.array([0.2, 0.9, -0.6], dtype=np.float32)
    for _ in range(20):
        env.step(a)
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(40):
        x = env.step(a)
        y = clone.step(a)
        assert x[0].tobytes() == y[0].tobytes() and x[1] == y[1]


def test_action_contract() -> None:
    env = DCMotorPIDEnv()
    env.reset(seed=0)
    for bad in ([np.nan, 0, 0], [np.inf, 0, 0], [0, 0], [[0, 0, 0]], "abc"):
        with pytest.raises(ValueError):
            env.step(bad)
    # out-of-box actions are clipped (Gymnasium's convention)
    e1, e2 = DCMotorPIDEnv(), DCMotorPIDEnv()
    e1.reset(seed=1)
    e2.reset(seed=1)
    x1 = e1.step(np.array([5.0, -7.0, 1.5]))
    x2 = e2.step(np.array([1.0, -1.0, 1.0]))
    assert x1[0].tobytes() == x2[0].tobytes()
    np.testing.assert_array_equal(x1[4]["gains"], [10.0, 0.0, 10.0])


def test_action_map_round_trip_and_bounds() -> None:
    env = DCMotorPIDEnv()
    np.testing.assert_allclose(env.action_to_gains([-1, -1, -1]), [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(env.action_to_gains([1, 1, 1]), [10, 10, 10])
    g = np.array([2.05, 10.0, 0.009])
    np.testing.assert_allclose(env.action_to_gains(env.gains_to_action(g)), g, rtol=1e-6)
    a = np.linspace(-1, 1, 11)
    kd = [env.action_to_gains([0, 0, x])[2] for x in a]
    assert np.all(np.diff(kd) > 0)
    lin = DCMotorPIDEnv(action_map="linear", gain_bounds=((0, 0, 0), (5, 5, 0.1)))
    np.testing.assert_allclose(lin.action_to_gains([0, 0, 0]), [2.5, 2.5, 0.05])
    with pytest.raises(ValueError, match="kind"):
        DCMotorPIDEnv(action_map="cubic")


def test_residual_action_map_is_centred_on_the_fixed_pid() -> None:
    """action 0 = (2.05, 10, 0.009); d decades either way, clipped to the box; round trip; and random
    actions are mostly stable (the point of it for RL), unlike the default map's box."""
    env = DCMotorPIDEnv(action_map="residual", action_decades=(1, 1, 1))
    np.testing.assert_allclose(env.action_to_gains([0, 0, 0]), [2.05, 10.0, 0.009])
    np.testing.assert_allclose(env.action_to_gains([1, -1, 1]), [10.0, 1.0, 0.09])  # Kp 20.5 clipped
    np.testing.assert_allclose(env.action_to_gains([-1, 0, -1]), [0.205, 10.0, 0.0009])
    g = np.array([1.3, 4.0, 0.02])
    np.testing.assert_allclose(env.action_to_gains(env.gains_to_action(g)), g, rtol=1e-6)
    assert env.gains_to_action([0.0, 0.0, 0.0]).tolist() == [-1.0, -1.0, -1.0]
    rng = np.random.default_rng(0)
    shares = []
    for e in (env, DCMotorPIDEnv()):
        r = simulate("trial1", e.action_to_gains(rng.uniform(-1, 1, (200, 3))), batch=True, record="none",
                     features=False)  # fmt: skip
        shares.append(float(np.mean(~r.diverged)))
    assert shares[0] >= 0.8 and shares[0] > shares[1] + 0.3, shares  # 0.87 against 0.46


def test_stable_share_of_random_actions() -> None:
    # the bar: >= 10 % of uniformly random constant actions keep Trial 1 stable (paper preset)
    env = DCMotorPIDEnv()
    rng = np.random.default_rng(0)
    gains = env.action_to_gains(rng.uniform(-1, 1, (400, 3)))
    r = simulate("trial1", gains, batch=True, record="none", features=False)
    settled = np.array([np.isfinite(m["settling_time_s"]) for m in r.metrics])
    share = float(np.mean(~r.diverged & settled))
    assert share >= 0.10, share


def test_episode_length_truncation_and_info() -> None:
    env = gym.make("DCMotorPID-v0")
    g = env.unwrapped.gains_to_action((2.05, 10.0, 0.009))
    for opts, steps in (({"scenario": "trial1"}, 150), ({"scenario": "trial3", "seed": 7}, 500)):
        _, info = env.reset(seed=0, options=opts)
        assert info["time_s"] == 0.0
        n = 0
        while True:
            _obs, _r, te, tr, info = env.step(g)
            n += 1
            for key in ("time_s", "omega_rpm", "setpoint_rpm", "voltage_v", "current_a", "gains"):
                assert key in info
            if te or tr:
                break
            assert "metrics" not in info
        assert n == steps and tr and not te
        assert info["time_s"] == pytest.approx(steps * 0.01)
        sim = simulate(Scenario.from_dict(opts), env.unwrapped.action_to_gains(g))
        assert info["objective"] == pytest.approx(sim.objective, rel=1e-9)
        assert info["metrics"]["rise_time_s"] == pytest.approx(sim.metrics["rise_time_s"])
    with pytest.raises(RuntimeError, match="reset"):
        env.step(g)


def test_return_is_monotone_in_the_objective() -> None:
    env = gym.make("DCMotorPID-v0")
    rets, objs = [], []
    for gains in ((2.05, 10.0, 0.009), (0.5, 2.0, 0.0), (4.0, 10.0, 0.03), (0.1, 0.1, 0.0)):
        a = env.unwrapped.gains_to_action(gains)
        env.reset(options={"scenario": "trial1"})
        ret = 0.0
        while True:
            _obs, r, te, tr, info = env.step(a)
            ret += r
            if te or tr:
                break
        rets.append(ret)
        objs.append(info["objective"])
        j0 = 1000.0 + 100 * 1000 / 1500  # |e0| + |overshoot at t=0|, times 0
        assert ret == pytest.approx(np.log1p(j0) - np.log1p(info["objective"]), abs=1e-9)
    order = np.argsort(objs)
    assert np.all(np.diff(np.array(rets)[order]) < 0)


@pytest.mark.parametrize("scale", [1e-3, 0.5])
def test_reward_j_scale_gives_the_documented_return(scale: float) -> None:
    """Return = log(1 + J0/s) - log(1 + J/s); with s = 1e-3 a 2x better objective is worth about log 2
    on an upward step (J ~ 0.01) as on a downward one (J ~ 1), unlike the default s = 1."""
    env = gym.make("DCMotorPID-v0", reward_j_scale=scale)
    a = env.unwrapped.gains_to_action((2.05, 10.0, 0.009))
    env.reset(options={"scenario": "trial1"})
    ret, done = 0.0, False
    while not done:
        _obs, r, te, tr, info = env.step(a)
        ret, done = ret + r, te or tr
    j0 = 1000.0 + 100 * 1000 / 1500
    assert ret == pytest.approx(np.log1p(j0 / scale) - np.log1p(info["objective"] / scale), abs=1e-9)
    with pytest.raises(ValueError, match="reward_j_scale = 0"):
        gym.make("DCMotorPID-v0", reward_j_scale=0)


def test_divergence_terminates_with_finite_penalty() -> None:
    env = gym.make("DCMotorPID-v0")
    env.reset(seed=0, options={"scenario": "trial1"})
    a = env.unwrapped.gains_to_action((10.0, 10.0, 10.0))
    for k in range(150):  # noqa: B007 (k is read after the loop)
        obs, r, te, tr, info = env.step(a)
        assert np.all(np.isfinite(obs)) and np.isfinite(r)
        if te:
            break
    assert te and not tr and k < 10
    assert info["objective"] == mt.DIVERGENCE_PENALTY and info["metrics"]["diverged"]


def test_reset_options_contract() -> None:
    env = gym.make("DCMotorPID-v0")
    with pytest.raises(ValueError, match="unknown key"):
        env.reset(options={"omega0": 3})
    with pytest.raises(ValueError, match="load_torque_nm"):
        env.reset(options={"load_torque_nm": "heavy"})
    _obs, info = env.reset(seed=5, options={"setpoint_rpm": 2222.0})
    assert info["setpoint_rpm"] == pytest.approx(2222.0)
    sc = env.unwrapped.scenario
    assert 500 <= sc.omega0_rpm <= 3000
    fixed = gym.make("DCMotorPID-v0", scenario="trial2")
    fixed.reset(seed=1)
    assert fixed.unwrapped.scenario == Scenario.trial(2)


@pytest.mark.parametrize("preset", PRESETS)
def test_no_nan_over_3e4_random_steps(preset: str) -> None:
    # random actions diverge within a few steps (issue 33): 3e4 steps are thousands of episodes
    env = gym.make("DCMotorPID-v0", preset=preset)
    env.action_space.seed(0)
    env.reset(seed=0)
    bad = 0
    for _ in range(30_000):
        obs, r, te, tr, info = env.step(env.action_space.sample())
        bad += (not np.all(np.isfinite(obs))) + (not np.isfinite(r))
        if te or tr:
            assert np.isfinite(info["objective"])
            env.reset()
    assert bad == 0


def test_render_rgb_array() -> None:
    env = gym.make("DCMotorPID-v0", render_mode="rgb_array")
    env.reset(seed=0, options={"scenario": "trial1"})
    for _ in range(30):
        env.step(env.unwrapped.gains_to_action((2.0, 10.0, 0.01)))
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.std() > 5  # something was drawn


def test_env_registered_on_import() -> None:
    assert dcmotor_env.ENV_ID in gym.registry
    spec = gym.spec("DCMotorPID-v0")
    assert spec.max_episode_steps is None and spec.vector_entry_point is not None


def test_the_agent_sees_the_measured_speed_not_the_true_one() -> None:
    # A drive with an encoder and sensor noise: the observation's error and speed, info["features"] and
    # info["measured_omega_rpm"] are what the PID measured; info["omega_rpm"] is the true speed.
    from dcmotor_env.params import PRESETS, RPM_PER_RAD_S

    plant = PRESETS["realistic"].replace(speed_noise_std_rpm=10.0)
    env = gym.make("DCMotorPID-v0", preset=plant)
    _, info = env.reset(seed=3, options={"scenario": "trial1"})
    for _ in range(3):
        obs, _, _, _, info = env.step(np.zeros(3, dtype=np.float32))
    y, w = info["measured_omega_rpm"], info["omega_rpm"]
    assert 0.0 < abs(y - w) < 60.0  # noisy and quantised, but a reading of the same speed
    e = info["features"][0]
    assert e == pytest.approx((info["setpoint_rpm"] - y) / RPM_PER_RAD_S, rel=1e-12)
    assert obs[3] == pytest.approx(np.arcsinh(y / RPM_PER_RAD_S / 100.0), rel=1e-6)
    # without a sensor model the two are the same number
    _, info = gym.make("DCMotorPID-v0").reset(seed=3)
    assert info["measured_omega_rpm"] == info["omega_rpm"]


def test_gains_to_action_in_float64_applies_the_stated_gains_exactly() -> None:
    """env.gains_to_action returned only float32: Kp = 2.05 became 2.0499998 (9 % of J on the realistic
    Trial 1) for a user stating gains, though the env maps a float64 action in float64."""
    from dcmotor_env.vector import DCMotorPIDVectorEnv

    g = np.array([2.05, 10.0, 0.009])
    for env in (DCMotorPIDEnv(), DCMotorPIDEnv(action_map="residual", action_decades=(1, 1, 1))):
        a32 = env.gains_to_action(g)
        assert a32.dtype == np.float32 and env.action_space.contains(a32)  # the space's dtype by default
        a64 = env.gains_to_action(g, dtype=np.float64)
        assert a64.dtype == np.float64
        np.testing.assert_allclose(env.action_to_gains(a64), g, rtol=1e-13)
        env.reset(seed=0, options={"scenario": "trial1"})
        _, _, _, _, info = env.step(a64)
        np.testing.assert_allclose(info["gains"], g, rtol=1e-13)
        for bad in (int, None, "x"):
            with pytest.raises(ValueError, match=f"dtype = {bad!r}: must be a floating dtype"):
                env.gains_to_action(g, dtype=bad)
    assert (
        abs(DCMotorPIDEnv().action_to_gains(np.float32(DCMotorPIDEnv().gains_to_action(g)))[0] - 2.05) > 1e-8
    )
    venv = DCMotorPIDVectorEnv(2)
    np.testing.assert_allclose(venv.action_to_gains(venv.gains_to_action(g, dtype=np.float64)), g, rtol=1e-13)
