"""Property-based tests (hypothesis): whatever a user passes as a scenario dict, reset options, an action
or ``simulate`` arguments, the package either works (finite observations, rewards and objectives) or
raises ValueError/TypeError naming what was wrong. Never NaN, never another exception type."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import dcmotor_env  # noqa: F401  (registers the env)
from dcmotor_env import Scenario, simulate

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

junk = st.one_of(
    st.none(),
    st.booleans(),
    st.text(max_size=4),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(10**12), 10**12),
    st.lists(st.integers(), max_size=3),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)
number = st.one_of(
    st.floats(-5000, 5000),
    st.integers(-5000, 5000),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -0.0]),
)
times = st.sampled_from([0.0, 0.01, 0.02, 0.0301, 0.05, 0.07, 0.1, -0.01, math.nan, 0.00005])
profile = st.lists(st.tuples(times, number), min_size=0, max_size=4).map(lambda p: [list(x) for x in p])
durations = st.one_of(st.sampled_from([0.01, 0.05, 0.1, 0.105, 0.0, -0.1, math.inf, math.nan, 1e9]), junk)
KEYS = ("omega0_rpm", "setpoint_rpm", "load_torque_nm", "duration_s")

scenario_dicts = st.fixed_dictionaries(
    {},
    optional={
        "omega0_rpm": st.one_of(number, junk),
        "setpoint_rpm": st.one_of(number, profile, junk),
        "load_torque_nm": st.one_of(st.floats(-1, 1), profile, junk),
        "duration_s": durations,
        "scenario": st.one_of(st.sampled_from(["trial1", "trial3", 2, 4, "x"]), junk),
        "seed": st.one_of(st.integers(-3, 3), junk),
        "bogus": junk,
    },
)

grid_times = st.sampled_from([0.01, 0.02, 0.03, 0.05, 0.08])
plausible_profile = st.lists(st.tuples(grid_times, st.floats(-100, 4000)), min_size=0, max_size=3).map(
    lambda p: [[0.0, 1000.0], *sorted({t: [t, x] for t, x in p}.values())]
)
#: mostly valid conditions (edge values included), so that the working path is exercised too
plausible_dicts = st.fixed_dictionaries(
    {
        "omega0_rpm": st.one_of(st.floats(-3000, 6000), st.sampled_from([0, -0.0, 1e5])),
        "setpoint_rpm": st.one_of(st.floats(-3000, 6000), plausible_profile),
        "load_torque_nm": st.one_of(
            st.floats(-0.5, 2.0), plausible_profile.map(lambda p: [[t, x / 1e4] for t, x in p])
        ),
    },
    optional={"duration_s": st.sampled_from([0.01, 0.05, 0.1, 0.1000000001])},
)
any_dicts = st.one_of(scenario_dicts, plausible_dicts)


def names_a_field(err: Exception, d: Any) -> bool:
    msg = str(err)
    fields = [str(k) for k in d] if isinstance(d, dict) else []
    return any(f in msg for f in [*fields, "scenario", "Scenario", "options", "reset_mask", "motor"])


@SETTINGS
@given(any_dicts)
def test_any_scenario_dict_parses_or_names_the_field(d: dict[str, Any]) -> None:
    try:
        sc = Scenario.from_dict(d)
    except (ValueError, TypeError) as e:
        assert names_a_field(e, d), f"{e!r} names no field of {d!r}"
        return
    assert math.isfinite(sc.omega0_rpm) and math.isfinite(sc.duration_s) and sc.duration_s > 0
    assert Scenario.from_dict(sc.to_dict()) == sc  # JSON form round-trips


def short(d: dict[str, Any]) -> dict[str, Any]:
    """Keep env episodes short (<= 0.1 s) so that many examples run in a second or two."""
    if isinstance(d.get("duration_s"), (int, float)) and d["duration_s"] > 0.1:
        d = {**d, "duration_s": 0.1}
    return d


@SETTINGS
@given(any_dicts.map(short), st.lists(st.lists(number, min_size=3, max_size=3), min_size=1, max_size=12))
def test_reset_options_and_actions_never_give_nan(d: dict[str, Any], actions: list[list[float]]) -> None:
    env = gym.make("DCMotorPID-v0", disable_env_checker=True)
    try:
        if "scenario" in d:  # the named trials are long: make the run short with explicit keys instead
            d = {k: v for k, v in d.items() if k not in ("scenario", "seed")}
        try:
            obs, info = env.reset(seed=0, options=d)
        except (ValueError, TypeError) as e:
            assert names_a_field(e, d), f"{e!r} names no field of {d!r}"
            return
        assert np.all(np.isfinite(obs))
        for a in actions:
            try:
                obs, reward, term, trunc, info = env.step(np.asarray(a, dtype=np.float64))
            except (ValueError, TypeError) as e:
                assert "action" in str(e), e
                continue
            assert np.all(np.isfinite(obs)) and math.isfinite(float(reward)), (a, obs, reward)
            if term or trunc:
                assert math.isfinite(info["objective"])
                break
    finally:
        env.close()


gains = st.one_of(
    st.lists(st.floats(-20, 20), min_size=3, max_size=3),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3),
    st.lists(st.floats(0, 10), min_size=0, max_size=5),
    junk,
)


@SETTINGS
@given(
    st.fixed_dictionaries(
        {
            "omega0_rpm": st.floats(0, 3000),
            "setpoint_rpm": st.one_of(st.floats(0, 3000), profile),
            "load_torque_nm": st.floats(0, 0.5),
            "duration_s": st.sampled_from([0.02, 0.05, 0.1]),
        }
    ),
    gains,
    st.one_of(st.sampled_from(["paper", "realistic", "nope"]), junk),
    st.one_of(st.just((1.0, 1.0, 1.0, 1.0)), st.lists(st.floats(allow_nan=True), max_size=5), junk),
    st.sampled_from(["substep", "control", "none", "all", 3]),
)
def test_simulate_arguments_work_or_name_the_argument(sc, g, preset, weights, record) -> None:
    try:
        res = simulate(sc, g, preset=preset, weights=weights, record=record)
    except (ValueError, TypeError) as e:
        msg = str(e)
        words = [
            "gains",
            "preset",
            "weights",
            "record",
            "setpoint",
            "load",
            "Scenario",
            "scenario",
            "duration",
        ]
        assert any(w in msg for w in words), f"{e!r} names no argument"
        return
    # unstable gains may diverge, but the objective is still a finite number (the divergence penalty)
    assert math.isfinite(res.objective)


@pytest.mark.parametrize("bad", [[0, 0, math.nan], [math.inf, 0, 0], "abc", [1, 2], None])
def test_bad_actions_are_value_errors_naming_the_action(bad: Any) -> None:
    env = gym.make("DCMotorPID-v0", disable_env_checker=True)
    env.reset(seed=0)
    with pytest.raises((ValueError, TypeError), match="action"):
        env.step(bad)
