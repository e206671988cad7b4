"""Metrics against closed-form responses, the paper's Table 1 formulas, and the kernel's streamed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dcmotor_env import Scenario, simulate
from dcmotor_env import metrics as mt

DT = 1e-4
T = np.arange(1, 15001) * DT  # 1.5 s sampled like the simulator


def first_order(y0: float, sp: float, tau: float) -> np.ndarray:
    return sp + (y0 - sp) * np.exp(-T / tau)


def second_order(sp: float, zeta: float, wn: float) -> np.ndarray:
    wd = wn * math.sqrt(1 - zeta**2)
    phi = math.acos(zeta)
    return sp * (1 - np.exp(-zeta * wn * T) / math.sqrt(1 - zeta**2) * np.sin(wd * T + phi))


def test_table1_formulas() -> None:
    # docs/paper.md, "Table 1" (and docs/metrics.md): Mp = -0.7775 % gives zeta = 0.8397 (with |Mp|),
    # tp = 0.2461 s gives wn = 23.50
    z1 = mt.damping_ratio(-0.7775)
    assert z1 == pytest.approx(0.8397, abs=5e-5)
    assert mt.natural_frequency(z1, 0.2461) == pytest.approx(23.5038, abs=1e-3)
    z2 = mt.damping_ratio(-0.7642)
    assert z2 == pytest.approx(0.8405, abs=5e-5)
    assert mt.natural_frequency(z2, 0.2724) == pytest.approx(21.2879, abs=1e-3)
    assert mt.damping_ratio(0.0) == 1.0
    assert mt.natural_frequency(1.0, 0.1) == math.inf
    assert mt.natural_frequency(0.5, 0.0) == math.inf


@pytest.mark.parametrize(("zeta", "wn"), [(0.3, 60.0), (0.5, 40.0), (0.7, 100.0)])
def test_second_order_closed_form(zeta: float, wn: float) -> None:
    sp = 1500.0
    m = mt.step_metrics(T, second_order(sp, zeta, wn), sp, 0.0)
    wd = wn * math.sqrt(1 - zeta**2)
    mp = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert m["overshoot_pct"] == pytest.approx(mp, abs=1e-4)
    assert m["peak_time_s"] == pytest.approx(math.pi / wd, abs=DT)
    # eq. 16-17 invert the closed form exactly: they recover the system's zeta and wn
    assert m["damping_ratio"] == pytest.approx(zeta, abs=1e-5)
    assert m["natural_frequency_rad_s"] == pytest.approx(wn, rel=2e-3)
    assert m["down_time_s"] < m["peak_time_s"]
    assert m["steady_state_error_rpm"] == pytest.approx(0.0, abs=1e-6)


def test_first_order_closed_form_upward() -> None:
    tau, sp = 0.05, 1000.0
    y = first_order(0.0, sp, tau)
    m = mt.step_metrics(T, y, sp, 0.0)
    tt = T[-1]
    assert m["rise_time_s"] == pytest.approx(tau * math.log(10), abs=DT)
    assert m["settling_time_s"] == pytest.approx(tau * math.log(50), abs=DT)
    assert m["rise_time_10_90_s"] == pytest.approx(tau * math.log(9), abs=2 * DT)
    assert m["settling_time_step_s"] == pytest.approx(tau * math.log(50), abs=DT)
    assert m["overshoot_pct"] == pytest.approx(-100 * math.exp(-tt / tau), abs=1e-9)
    assert m["overshoot_step_pct"] == 0.0
    assert m["down_time_s"] == math.inf
    assert m["peak_time_s"] == pytest.approx(tt)
    # integrals (rectangle rule at 1e-4 s): IAE = sp tau (1 - e^-T/tau) ...
    assert m["iae"] == pytest.approx(sp * tau * (1 - math.exp(-tt / tau)), rel=2e-3)
    assert m["ise"] == pytest.approx(sp**2 * tau / 2, rel=4e-3)
    assert m["itae"] == pytest.approx(sp * tau**2, rel=2e-3)


def test_downward_step_is_defined() -> None:
    tau = 0.1
    m = mt.step_metrics(T, first_order(2000.0, 1000.0, tau), 1000.0, 2000.0)
    assert m["rise_time_s"] == pytest.approx(tau * math.log(10), abs=DT)
    assert m["settling_time_s"] == pytest.approx(tau * math.log(50), abs=DT)
    assert m["rise_time_10_90_s"] == pytest.approx(tau * math.log(9), abs=2 * DT)
    assert m["overshoot_pct"] < 0 and m["down_time_s"] == math.inf
    # an undershoot below the new set-point is the downward step's overshoot
    y = 1000.0 + 1000.0 * np.exp(-T / tau) * np.cos(40 * T)
    m2 = mt.step_metrics(T, y, 1000.0, 2000.0)
    assert m2["overshoot_pct"] > 0 and m2["down_time_s"] < m2["peak_time_s"]
    assert m2["overshoot_pct"] == pytest.approx(-(y.min() - 1000.0) / 1000.0 * 100)


def test_zero_setpoint_and_zero_step_are_defined() -> None:
    tau = 0.02
    m = mt.step_metrics(T, first_order(1000.0, 0.0, tau), 0.0, 1000.0)
    assert m["rise_time_s"] == pytest.approx(tau * math.log(10), abs=DT)
    flat = mt.step_metrics(T, np.zeros_like(T), 0.0, 0.0)
    for k in mt.METRIC_KEYS:
        assert not math.isnan(flat[k]), k
    assert flat["rise_time_s"] == 0.0 and flat["settling_time_s"] == 0.0
    assert math.isfinite(mt.objective(flat))


def test_never_reaching_and_nan_give_finite_objective() -> None:
    m = mt.step_metrics(T, np.full_like(T, 500.0), 1500.0, 500.0)
    assert m["rise_time_s"] == math.inf and m["settling_time_s"] == math.inf and m["down_time_s"] == math.inf
    assert m["overshoot_pct"] == pytest.approx(-100 * 1000 / 1500)
    j = mt.objective(m)
    assert j == pytest.approx(2 * mt.UNDEFINED_TERM_PENALTY + 100 * 1000 / 1500 + 1000.0)
    y = first_order(500.0, 1500.0, 0.01)
    y[100:] = np.nan
    bad = mt.step_metrics(T, y, 1500.0, 500.0)
    assert bad["diverged"] and mt.objective(bad) == mt.DIVERGENCE_PENALTY
    for k in mt.METRIC_KEYS:
        assert not math.isnan(bad[k]), k


def test_objective_is_eq21() -> None:
    m = {"rise_time_s": 0.01, "settling_time_s": 0.03, "overshoot_pct": -2.0, "steady_state_error_rpm": 5.0}
    assert mt.objective(m) == pytest.approx(0.01 + 0.03 + 2.0 + 5.0)
    assert mt.objective(m, (2, 3, 0.5, 0.1)) == pytest.approx(0.02 + 0.09 + 1.0 + 0.5)
    with pytest.raises(ValueError, match="weights"):
        mt.objective(m, (1, 1, 1))
    with pytest.raises(ValueError, match="weights"):
        mt.objective(m, (1, 1, -1, 1))


def test_step_metrics_input_contract() -> None:
    with pytest.raises(ValueError, match="same length"):
        mt.step_metrics(T, T[:-1], 1.0, 0.0)
    with pytest.raises(ValueError, match="increasing"):
        mt.step_metrics(T[::-1], T, 1.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        mt.step_metrics(T, T, float("nan"), 0.0)


def _close(a: dict, b: dict) -> None:
    for k in (*mt.METRIC_KEYS, "energy_j", "peak_voltage_v", "peak_current_a", "diverged"):
        x, y = a[k], b[k]
        if isinstance(x, float) and math.isinf(x):
            assert x == y, k
        else:
            assert x == pytest.approx(y, rel=1e-9, abs=1e-9), k


@pytest.mark.parametrize("seed", range(6))
def test_kernel_streamed_metrics_equal_trace_metrics(seed: int) -> None:
    rng = np.random.default_rng(seed)
    sc = Scenario.sample(rng)
    gains = np.array([rng.uniform(0, 4), rng.uniform(0, 10), rng.uniform(0, 0.03)])
    for preset in ("paper", "realistic"):
        r = simulate(sc, gains, preset=preset)
        ref = mt.step_metrics(
            r.t_s,
            r.omega_rpm,
            sc.setpoint_at(0),
            sc.omega0_rpm,
            voltage_v=r.voltage_v,
            current_a=r.current_a,
            ess_window_s=r.plant.ess_window_s,
        )
        _close(r.metrics, ref)
        assert r.objective == pytest.approx(mt.objective(ref), rel=1e-12)


def test_profile_metrics_segment_by_segment() -> None:
    sc = Scenario.trial(3, seed=7)
    r = simulate(sc, (2.0, 10.0, 0.005), preset="realistic")
    segs = mt.segment_metrics(
        r.t_s,
        r.omega_rpm,
        sc.setpoint_profile,
        sc.omega0_rpm,
        ess_window_s=r.plant.ess_window_s,
        voltage_v=r.voltage_v,
        current_a=r.current_a,
    )
    assert len(segs) == len(r.segments) == 5
    for a, b in zip(r.segments, segs, strict=True):
        _close(a, b)
    # each segment starts from the speed it inherits
    assert segs[1]["omega0_rpm"] == pytest.approx(r.omega_rpm[9999])
    assert r.objective == pytest.approx(mt.episode_objective(segs), rel=1e-12)
    agg = r.metrics
    assert agg["rise_time_s"] == pytest.approx(np.mean([s["rise_time_s"] for s in segs]))
    assert len(agg["segments"]) == 5


def test_window_error_is_the_exponentially_weighted_mean() -> None:
    # The realistic preset's eq. 21 takes the error as the mean of |e_k| with weights (1 - c)^(n-1-k)
    # (c = dt / tau), the closed form of the streamed recursion; the paper preset keeps the last sample.
    sc = Scenario(500.0, 1500.0, 0.2, 0.3)
    r = simulate(sc, (2.05, 10.0, 0.009), preset="realistic")
    c = 1e-4 / 0.05
    a = np.abs(r.omega_rpm - 1500.0)
    n = a.size
    wts = (1 - c) ** (n - 1 - np.arange(n))
    closed = float(np.sum(wts * a) / np.sum(wts))
    assert r.metrics["steady_state_error_window_rpm"] == pytest.approx(closed, rel=1e-9)
    m = r.metrics
    expect = m["rise_time_s"] + m["settling_time_s"] + abs(m["overshoot_pct"]) + closed
    assert r.objective == pytest.approx(expect, rel=1e-9)
    paper = simulate(sc, (2.05, 10.0, 0.009))
    assert "steady_state_error_window_rpm" not in paper.metrics
    pm = paper.metrics
    last = pm["rise_time_s"] + pm["settling_time_s"] + abs(pm["overshoot_pct"]) + pm["steady_state_error_rpm"]
    assert paper.objective == pytest.approx(last, rel=1e-12)


def test_window_error_of_short_and_one_sample_segments() -> None:
    # Regression: a one-sample segment once lost its window (the trace path had no sample spacing) and
    # fell back to the last-sample error, while the kernel used the window; and the window was an
    # unnormalised sum, scoring a constant error e as e (1 - exp(-T / tau)) on a short segment.
    sc = Scenario(500.0, [[0.0, 1500.0], [0.1, 1600.0], [0.1001, 1500.0]], 0.2, 0.15)
    r = simulate(sc, (2.05, 10.0, 0.009), preset="realistic")
    segs = mt.segment_metrics(
        r.t_s, r.omega_rpm, sc.setpoint_profile, sc.omega0_rpm, ess_window_s=r.plant.ess_window_s
    )
    assert all("steady_state_error_window_rpm" in s for s in segs)
    one = segs[1]  # the 1e-4 s segment: its one sample's error is its window mean
    assert one["steady_state_error_window_rpm"] == pytest.approx(abs(r.omega_rpm[1000] - 1600.0), rel=1e-12)
    assert r.objective == pytest.approx(mt.episode_objective(segs), rel=1e-12)
    assert mt.aggregate(segs)["steady_state_error_window_rpm"] >= 0.0
    with pytest.raises(ValueError, match="sample_dt_s"):
        mt.step_metrics([0.1], [1500.0], 1500.0, 500.0, ess_window_s=0.05)


def test_extremes_are_over_the_samples_after_the_start() -> None:
    # docs/metrics.md: the times count the initial state as a sample, the overshoot does not; a zero step
    # that sags under its load never gets back to its set-point, so its Mp is below 0 (red-team asked)
    r = simulate(Scenario(1000.0, 1000.0, 0.1, 0.3), (2.05, 10.0, 0.009))  # every substep
    m = r.metrics
    assert isinstance(m, dict)
    w = np.asarray(r.omega_rpm)  # the samples after the start (the initial state is not in the trace)
    assert m["settling_time_s"] == 0.0 and m["rise_time_s"] == 0.0  # inside both bands from the start
    assert m["overshoot_pct"] == pytest.approx((w - 1000.0).max() / 1000.0 * 100.0, rel=1e-9)
    assert m["overshoot_pct"] < 0.0 and m["peak_time_s"] > 0.0
