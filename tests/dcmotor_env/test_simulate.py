from __future__ import annotations

import numpy as np
import pytest

from dcmotor_env import MotorParams, PlantConfig, Scenario, simulate

G = (2.05, 10.0, 0.009)


def test_shapes_and_time_grid(trial1: Scenario) -> None:
    r = simulate(trial1, G)
    assert r.t_s.shape == r.omega_rpm.shape == r.current_a.shape == r.voltage_v.shape == (15000,)
    assert r.t_s[0] == pytest.approx(1e-4) and r.t_s[-1] == pytest.approx(1.5)
    assert r.features.shape == (150, 3) and r.gains.shape == (150, 3)
    c = simulate(trial1, G, record="control")
    assert c.t_s.shape == (150,) and c.t_s[0] == pytest.approx(0.01)
    np.testing.assert_array_equal(c.omega_rpm, r.omega_rpm[99::100])
    np.testing.assert_array_equal(c.voltage_v, r.voltage_v[99::100])
    n = simulate(trial1, G, record="none")
    assert n.t_s.size == 0 and n.metrics == r.metrics
    assert simulate(trial1, G, record="none", features=False).metrics == r.metrics


def test_schedule_equals_constant(trial1: Scenario) -> None:
    r = simulate(trial1, G)
    s = simulate(trial1, np.tile(G, (150, 1)))
    np.testing.assert_array_equal(r.omega_rpm, s.omega_rpm)
    # a schedule changes gains exactly at the 0.01 s boundaries
    sched = np.tile(G, (150, 1))
    sched[50:, 0] = 1.0
    s2 = simulate(trial1, sched)
    np.testing.assert_array_equal(s2.omega_rpm[:5000], r.omega_rpm[:5000])
    assert s2.omega_rpm[5000] != r.omega_rpm[5000]


def test_batch_equals_individual_runs(trial1: Scenario) -> None:
    rng = np.random.default_rng(0)
    gains = np.column_stack([rng.uniform(0, 5, 200), rng.uniform(0, 10, 200), rng.uniform(0, 0.05, 200)])
    b = simulate(trial1, gains, batch=True, record="control")
    assert b.omega_rpm.shape == (200, 150) and b.objective.shape == (200,)
    for k in (0, 77, 199):
        one = simulate(trial1, gains[k], record="control")
        np.testing.assert_array_equal(b.omega_rpm[k], one.omega_rpm)
        assert b.objective[k] == one.objective
    scs = Scenario.heldout(3, 1)
    bs = simulate(scs, gains[:3], batch=True, record="none", features=False)
    for k in range(3):
        assert bs.objective[k] == simulate(scs[k], gains[k], record="none").objective


def test_features_are_the_pid_terms(trial1: Scenario) -> None:
    r = simulate(trial1, G)
    rad = np.pi / 30
    assert r.features[0] == pytest.approx([1000 * rad, 0.0, 0.0])
    # at decision c: e = sp - w(t_c), integral = sum of e_k dt so far, derivative = last backward difference
    e = (1500.0 - np.concatenate([[500.0], r.omega_rpm])) * rad
    c = 7
    k = 100 * c
    assert r.features[c, 0] == pytest.approx(e[k])
    assert r.features[c, 1] == pytest.approx(np.sum(e[:k]) * 1e-4, rel=1e-9)
    assert r.features[c, 2] == pytest.approx((e[k - 1] - e[k - 2]) / 1e-4, rel=1e-9)


def test_integral_action_removes_steady_state_error() -> None:
    for sp in (0.0, 800.0, 2900.0):
        r = simulate(Scenario(2000.0, sp, 0.4, 1.5), (1.5, 10.0, 0.0))
        assert abs(r.omega_rpm[-1] - sp) < 2.0


def test_voltage_limit_and_anti_windup(trial1: Scenario) -> None:
    r = simulate(trial1, G, preset=PlantConfig(name="clip-aw", voltage_limit_v=24.0, anti_windup=True))
    assert np.max(np.abs(r.voltage_v)) <= 24.0
    assert r.metrics["peak_voltage_v"] == pytest.approx(24.0)
    no_aw = PlantConfig(name="clip-only", voltage_limit_v=24.0)
    w = simulate(trial1, G, preset=no_aw)
    # without anti-windup the integral keeps growing while saturated: it overshoots more
    assert w.metrics["overshoot_pct"] > r.metrics["overshoot_pct"]


def test_derivative_filter_softens_the_kick() -> None:
    sc = Scenario(1000.0, [[0.0, 1000.0], [0.1, 1500.0]], 0.1, 0.2)
    raw = simulate(sc, (1.0, 5.0, 0.01))
    filt = simulate(sc, (1.0, 5.0, 0.01), preset=PlantConfig(name="f", derivative_filter_tau_s=1e-3))
    assert np.max(np.abs(filt.voltage_v)) < 0.2 * np.max(np.abs(raw.voltage_v))
    # ...but the law has no kick at t = 0: the first voltage is Kp e0 + Ki e0 dt, without a Kd term
    t1 = simulate(Scenario.trial(1), (1.0, 5.0, 0.01))
    e0 = 1000.0 * np.pi / 30
    assert t1.voltage_v[0] == pytest.approx(1.0 * e0 + 5.0 * e0 * 1e-4, rel=1e-12)


def test_per_motor_parameters(trial1: Scenario) -> None:
    ps = [MotorParams(), MotorParams().scaled(j=1.2)]
    b = simulate(trial1, np.tile(G, (2, 1)), batch=True, motor_params=ps, record="control")
    assert b.omega_rpm[0, 3] != b.omega_rpm[1, 3]
    heavy = simulate(trial1, G, preset=PlantConfig(name="heavy", motor=ps[1]), record="control")
    np.testing.assert_allclose(b.omega_rpm[1], heavy.omega_rpm, rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    ("gains", "batch", "needle"),
    [
        ((1, 2), False, "shape"),
        (np.ones((10, 3)), False, "n_steps"),
        ((1, np.nan, 0), False, "finite"),
        (np.ones((3,)), True, "batch"),
    ],
)
def test_bad_gains(trial1: Scenario, gains, batch: bool, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        simulate(trial1, gains, batch=batch)


def test_bad_record_and_preset(trial1: Scenario) -> None:
    with pytest.raises(ValueError, match="record"):
        simulate(trial1, G, record="all")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="preset"):
        simulate(trial1, G, preset="fast")


def test_scenario_forms(trial1: Scenario) -> None:
    a = simulate(trial1, G, record="none").objective
    assert simulate("trial1", G, record="none").objective == a
    assert simulate({"scenario": "trial1"}, G, record="none").objective == a
    assert simulate(trial1.to_dict(), G, record="none").objective == a
