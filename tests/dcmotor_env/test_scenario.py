from __future__ import annotations

import json

import numpy as np
import pytest

import dcmotor_env
from dcmotor_env import Scenario
from dcmotor_env.env import DCMotorPIDEnv


def test_trials() -> None:
    t1, t2, t3 = Scenario.trial(1), Scenario.trial("trial2"), Scenario.trial(3, seed=7)
    assert (t1.omega0_rpm, t1.setpoint_at(0), t1.load_at(0), t1.duration_s) == (500, 1500, 0.2, 1.5)
    assert (t2.omega0_rpm, t2.setpoint_at(0), t2.load_at(0)) == (1000, 2000, 0.05)
    assert t3.duration_s == 5.0 and t3.n_steps == 500
    assert [t3.setpoint_at(t + 0.5) for t in range(5)] == [1500, 2000, 2500, 2100, 1700]
    loads = [x for _, x in t3.load_profile]
    assert [t for t, _ in t3.load_profile] == [0, 1, 2, 3, 4]
    assert all(0.05 <= x <= 0.5 for x in loads)
    assert Scenario.trial(3, seed=7) == t3 and Scenario.trial(3, seed=8) != t3


def test_fields_keep_the_form_they_were_given() -> None:
    sc = Scenario(500, 1500, 0.2)
    assert sc.setpoint_rpm == 1500.0 and sc.load_torque_nm == 0.2 and sc.duration_s == 1.5
    assert sc.setpoint_profile == ((0.0, 1500.0),)
    p = Scenario(500, [[0, 1500], [1, 2000]], 0.2, 2.0)
    assert p.setpoint_rpm == ((0.0, 1500.0), (1.0, 2000.0))
    assert p.to_dict()["setpoint_rpm"] == [[0.0, 1500.0], [1.0, 2000.0]]


def test_dict_round_trip_and_json() -> None:
    for sc in (Scenario.trial(1), Scenario.trial(3, seed=2), Scenario(700, [[0, 100], [0.5, 0]], 0.1, 1.0)):
        d = json.loads(json.dumps(sc.to_dict()))
        assert Scenario.from_dict(d) == sc
    assert Scenario.from_dict({"scenario": "trial3", "seed": 7}) == Scenario.trial(3, seed=7)
    d = {
        "omega0_rpm": 500,
        "setpoint_rpm": [[0, 1500], [1, 2000]],
        "load_torque_nm": [[0, 0.1], [1, 0.4]],
        "duration_s": 2.0,
    }
    sc = Scenario.from_dict(d)
    assert sc.setpoint_at(1.0) == 2000 and sc.load_at(0.99) == 0.1 and sc.n_substeps == 20000
    assert Scenario.from_dict({"omega0_rpm": 1, "setpoint_rpm": 2, "load_torque_nm": 0}).duration_s == 1.5


@pytest.mark.parametrize(
    ("d", "needle"),
    [
        ({"omega0_rpm": 1, "setpoint_rpm": 2, "load_torque_nm": 0, "speed": 3}, "unknown key"),
        ({"omega0_rpm": 1, "setpoint_rpm": 2}, "missing"),
        ({"omega0_rpm": float("nan"), "setpoint_rpm": 2, "load_torque_nm": 0}, "omega0_rpm"),
        ({"omega0_rpm": 1, "setpoint_rpm": 2, "load_torque_nm": 0, "duration_s": 0.015}, "duration_s"),
        ({"omega0_rpm": 1, "setpoint_rpm": 2, "load_torque_nm": 0, "duration_s": -1}, "duration_s"),
        ({"omega0_rpm": 1, "setpoint_rpm": [[0.1, 2]], "load_torque_nm": 0}, "start at t = 0"),
        ({"omega0_rpm": 1, "setpoint_rpm": [[0, 2], [0, 3]], "load_torque_nm": 0}, "strictly"),
        ({"omega0_rpm": 1, "setpoint_rpm": [[0, 2], [2, 3]], "load_torque_nm": 0}, "not before duration"),
        ({"omega0_rpm": 1, "setpoint_rpm": [[0, 2], [0.00005, 3]], "load_torque_nm": 0}, "grid"),
        ({"omega0_rpm": 1, "setpoint_rpm": [], "load_torque_nm": 0}, "setpoint_rpm"),
        ({"scenario": "trial9"}, "trial"),
        ({"scenario": "trial3", "seed": 1, "x": 2}, "unknown key"),
    ],
)
def test_bad_dicts_name_the_problem(d: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        Scenario.from_dict(d)


def test_sampler_ranges_and_seeding() -> None:
    rng = np.random.default_rng(0)
    scs = [Scenario.sample(rng) for _ in range(500)]
    w0 = np.array([s.omega0_rpm for s in scs])
    sp = np.array([s.setpoint_at(0) for s in scs])
    tl = np.array([s.load_at(0) for s in scs])
    assert w0.min() >= 500 and w0.max() <= 3000 and sp.min() >= 0 and sp.max() <= 3000
    assert tl.min() >= 0 and tl.max() <= 0.5
    assert Scenario.heldout(5, 3) == Scenario.heldout(10, 3)[:5]
    assert Scenario.heldout(5, 3) != Scenario.heldout(5, 4)


def test_heldout_in_a_setpoint_sub_range_keeps_the_other_draws() -> None:
    full, low = Scenario.heldout(50, 3), Scenario.heldout(50, 3, (0.0, 60.0))
    assert Scenario.heldout(50, 3, (0.0, 3000.0)) == full  # the paper's range: the same conditions
    sp = np.array([s.setpoint_at(0) for s in low])
    assert sp.min() >= 0 and sp.max() <= 60 and sp.max() > 40  # uniform over the sub-range
    # the same uniform draw, rescaled: omega0 and load unchanged, set-point = draw x 60 / 3000
    for a, b in zip(full, low, strict=True):
        assert (a.omega0_rpm, a.load_torque_nm) == (b.omega0_rpm, b.load_torque_nm)
        assert b.setpoint_at(0) == pytest.approx(a.setpoint_at(0) / 50.0, rel=1e-12)
    for bad, rule in (((60.0, 0.0), "lo < hi"), ((-1.0, 60.0), "0 <= lo"), ((0.0, 4000.0), "hi <= 3000"),
                      ((0.0,), "two numbers"), ((float("nan"), 60.0), "lo < hi"), ("06", "two numbers"),
                      ((True, 60.0), "two numbers"), (("0", "60"), "two numbers")):  # fmt: skip
        with pytest.raises(ValueError, match="setpoint_range_rpm") as e:
            Scenario.heldout(5, 3, bad)  # type: ignore[arg-type]
        assert rule in str(e.value)


def test_missing_keys_drawn_from_rng() -> None:
    sc = Scenario.from_dict({"setpoint_rpm": 1234.0}, rng=np.random.default_rng(1))
    assert sc.setpoint_at(0) == 1234.0 and 500 <= sc.omega0_rpm <= 3000


def test_numpy_scalars_are_numbers_and_bad_motor_params_are_named() -> None:
    from dcmotor_env import simulate

    s = Scenario(np.float32(500), np.float32(1500), np.float16(0.25))  # was refused as "not a number"
    assert s.setpoint_rpm == 1500.0 and s.load_torque_nm == 0.25
    with pytest.raises(ValueError, match=r"motor_params\[0\]"):
        simulate(["trial1"], np.array([[2.0, 10.0, 0.01]]), batch=True, motor_params=["x"])


@pytest.mark.parametrize("dt", [5e-5, 1e-4, 2e-4])
def test_trial1_lasts_1_5_s_at_any_dt_and_the_objective_agrees(dt: float) -> None:
    """Step counts follow the plant's dt_s and control_dt_s (they once assumed 1e-4 s and 0.01 s:
    dt = 5e-5 ended Trial 1 at 0.75 s, dt = 1e-3 ran it to 15 s)."""
    import gymnasium as gym

    from agents.fixed import FixedController
    from dcmotor_env import simulate
    from dcmotor_env.params import PlantConfig

    plant = PlantConfig(dt_s=dt)
    env = gym.make("DCMotorPID-v0", preset=plant)
    obs, info = env.reset(seed=0, options={"scenario": "trial1"})
    ctrl, steps, done = FixedController(), 0, False
    while not done:
        obs, _, term, trunc, info = env.step(ctrl.act(obs, info))
        steps, done = steps + 1, term or trunc
    assert steps == 150 and info["time_s"] == pytest.approx(1.5)
    sim = simulate(Scenario.trial(1), (2.05, 10.0, 0.009), preset=plant)
    assert sim.t_s[-1] == pytest.approx(1.5)
    # the PID is discretised at dt: the objective moves by well under a few percent (0.0318 at 1e-4)
    assert sim.objective == pytest.approx(0.03180, rel=0.02)
    assert info["objective"] == pytest.approx(sim.objective, rel=1e-6)


def test_a_duration_or_change_off_the_plants_grid_is_refused() -> None:
    from dcmotor_env import simulate
    from dcmotor_env.params import PlantConfig

    with pytest.raises(
        ValueError, match=r"duration_s = 1\.5: must be a whole number of the plant's control_dt_s = 0\.04"
    ):
        simulate(Scenario.trial(1), (2.05, 10.0, 0.009), preset=PlantConfig(control_dt_s=0.04))
    sc = Scenario(500.0, [[0.0, 1000.0], [0.0101, 1500.0]], 0.1, 1.5)
    with pytest.raises(
        ValueError, match=r"setpoint_rpm: change at t = 0\.0101 s is not on the plant's dt_s = 0\.0002"
    ):
        simulate(sc, (2.05, 10.0, 0.009), preset=PlantConfig(dt_s=2e-4))
    assert Scenario.trial(1).grid(PlantConfig(dt_s=1e-3, control_dt_s=0.03)) == (50, 1500)


def test_a_seed_that_would_draw_nothing_is_refused() -> None:
    import gymnasium as gym

    import dcmotor_env  # noqa: F401  # registers the env

    # each was accepted and ignored (red-team): Trials 1-2 have no random part, and a seed key in
    # reset's options does not seed the draws of the missing keys
    with pytest.raises(ValueError, match=r"seed = 5: only Trial 3 has a seed"):
        Scenario.from_dict({"scenario": "trial1", "seed": 5})
    with pytest.raises(ValueError, match=r"seed = 3 draws nothing here"):
        gym.make("DCMotorPID-v0").reset(seed=0, options={"seed": 3})
    with pytest.raises(ValueError, match=r"Scenario.seed = -3: must be an int >= 0"):
        Scenario(500.0, 1000.0, 0.1, seed=-3)
    t3 = Scenario.trial(3, seed=4)
    assert Scenario.from_dict(t3.to_dict()) == t3  # a named trial's record still round-trips


def test_speeds_past_the_divergence_limit_and_absurd_loads_are_refused() -> None:
    """A set-point of 1e308 rpm overflowed the learned controllers' float32 features and a load of 1e300 N m
    the initial current: both crashed a bench after its first controller had run. Now the load is refused
    by the Scenario and the speeds by every path into the kernel (env, vector env, simulate), by name."""
    with pytest.raises(ValueError, match=r"load_torque_nm = 1e\+300: \|T_L\| must be <= 1000"):
        Scenario(0.0, 100.0, 1e300)
    with pytest.raises(ValueError, match=r"load_torque_nm = -2000.0"):
        Scenario(0.0, 100.0, ((0.0, 0.1), (0.5, -2000.0)))
    assert Scenario(0.0, 100.0, -1000.0).load_torque_nm == -1000.0  # the bound itself is allowed
    for bad, field in (
        (Scenario(7e4, 100.0, 0.1), "omega0_rpm"),
        (Scenario(0.0, -6.1e4, 0.1), "setpoint_rpm"),
    ):
        with pytest.raises(ValueError, match=rf"{field} = .*omega_limit_rpm = 60000"):
            DCMotorPIDEnv().reset(options=bad.to_dict())
        with pytest.raises(ValueError, match=field):
            dcmotor_env.simulate(bad, (1.0, 1.0, 0.01))
    obs, _ = DCMotorPIDEnv(scenario=Scenario(0.0, 6e4, 0.1, duration_s=0.1)).reset()  # at the limit: runs
    assert np.all(np.isfinite(obs))
