"""The time-optimal bound (dcmotor_env.bounds) against what is known independently: the drive's limits, an
independent integrator, an independent LP (states eliminated) for minimality, a physical lower bound on
the transfer time, and a PID that respects the same limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
from scipy.integrate import solve_ivp

from dcmotor_env import Scenario, simulate
from dcmotor_env import metrics as mt
from dcmotor_env.bounds import TimeOptimal, time_optimal, time_optimal_objectives
from dcmotor_env.params import PRESETS, RAD_S_PER_RPM, RPM_PER_RAD_S, MotorParams, PlantConfig

REAL = PRESETS["realistic"]
P = REAL.motor
VMAX, IMAX = 24.0, 80.0
PID = (0.3, 9.9, 0.001)
#: an up step and a down step, the loads at both ends of 0.1-0.4 N m
STEPS = [(1000.0, 2000.0, 0.1), (1000.0, 2000.0, 0.4), (2900.0, 300.0, 0.1), (2900.0, 300.0, 0.4)]


@pytest.fixture(scope="module")
def optima() -> dict[tuple[float, float, float], TimeOptimal]:
    out = {}
    for case in STEPS:
        r = time_optimal(Scenario(*case), REAL)
        assert r is not None
        out[case] = r
    return out


def n_transfer(r: TimeOptimal) -> int:
    return round(r.transfer_time_s / r.dt_s)


def steady(p: MotorParams, rpm: float, load: float) -> np.ndarray:
    return np.array([(load + p.b * rpm * RAD_S_PER_RPM) / p.kt, rpm * RAD_S_PER_RPM])


@pytest.mark.parametrize("case", STEPS)
def test_trajectory_respects_every_constraint_and_ends_held_at_the_set_point(
    optima: dict[tuple[float, float, float], TimeOptimal], case: tuple[float, float, float]
) -> None:
    w0, sp, load = case
    r = optima[case]
    n = n_transfer(r)
    assert r.t_s.shape == r.omega_rpm.shape == r.current_a.shape == r.voltage_v.shape == (15000,)
    np.testing.assert_allclose(r.t_s, (np.arange(15000) + 1) * 1e-4, rtol=1e-12)
    assert np.max(np.abs(r.voltage_v)) <= VMAX + 1e-9
    assert np.max(np.abs(r.current_a)) <= IMAX + 1e-6
    assert np.all(r.omega_rpm >= min(w0, sp) - 1e-6) and np.all(r.omega_rpm <= max(w0, sp) + 1e-6)
    # from the end of the transfer on: the set-point's steady state, held by its voltage
    i_ss, v_ss = P.steady_current_a(sp * RAD_S_PER_RPM, load), P.steady_voltage_v(sp * RAD_S_PER_RPM, load)
    np.testing.assert_allclose(r.omega_rpm[n - 1 :], sp, atol=1e-6, rtol=0)
    np.testing.assert_allclose(r.current_a[n - 1 :], i_ss, atol=1e-6, rtol=0)
    np.testing.assert_allclose(r.voltage_v[n:], v_ss, rtol=1e-12)
    assert abs(r.omega_rpm[n - 2] - sp) > 1e-3  # not there one interval earlier
    assert r.metrics["overshoot_pct"] <= 1e-9


@pytest.mark.parametrize("case", STEPS)
def test_independent_integrator_reproduces_the_speed(
    optima: dict[tuple[float, float, float], TimeOptimal], case: tuple[float, float, float]
) -> None:
    """solve_ivp of the continuous model, interval by interval with the LP's voltages: the same samples,
    and no overshoot between the samples either."""
    w0, sp, load = case
    r = optima[case]
    n = n_transfer(r) + 50  # the transfer and some of the hold
    x = steady(P, w0, load)
    got = np.empty(n)
    between = []
    for k in range(n):
        v = float(r.voltage_v[k])

        def f(_t: float, y: np.ndarray, v: float = v) -> list[float]:
            return [(v - P.ra * y[0] - P.ke * y[1]) / P.la, (P.kt * y[0] - load - P.b * y[1]) / P.j]

        s = solve_ivp(f, (0.0, r.dt_s), x, method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True)
        x = s.y[:, -1]
        got[k] = x[1] * RPM_PER_RAD_S
        between.append(s.sol(np.linspace(0.0, r.dt_s, 9))[1] * RPM_PER_RAD_S)
    assert np.max(np.abs(got - r.omega_rpm[:n])) < 1e-6
    w = np.concatenate(between)
    assert np.all(w >= min(w0, sp) - 1e-6) and np.all(w <= max(w0, sp) + 1e-6)


def eliminated_lp_feasible(case: tuple[float, float, float], n: int) -> bool:
    """An independent LP: Ad, Bd from expm here, the states eliminated (x_k affine in the voltages)."""
    w0, sp, load = case
    a = np.array([[-P.ra / P.la, -P.ke / P.la], [P.kt / P.j, -P.b / P.j]])
    m = np.zeros((4, 4))
    m[:2, :2], m[0, 2], m[1, 3] = a, 1.0 / P.la, -1.0 / P.j
    e = scipy.linalg.expm(m * REAL.dt_s)
    ad, bv, bt = e[:2, :2], e[:2, 2], e[:2, 3]
    free = np.empty((n + 1, 2))  # the states with V = 0
    free[0] = steady(P, w0, load)
    impulse = np.empty((n, 2))  # Ad^j bv
    g = bv.copy()
    for j in range(n):
        free[j + 1] = ad @ free[j] + bt * load
        impulse[j] = g
        g = ad @ g
    lag = np.arange(n)[:, None] - np.arange(n)[None, :]  # row k: x_{k+1}; column m: V_m
    gmat = np.where((lag >= 0)[..., None], impulse[np.clip(lag, 0, None)], 0.0)
    gi, gw = gmat[..., 0], gmat[..., 1]
    fi, fw = free[1:, 0], free[1:, 1]
    lo, hi = sorted((w0 * RAD_S_PER_RPM, sp * RAD_S_PER_RPM))
    a_ub = np.vstack([gi, -gi, gw, -gw])
    b_ub = np.concatenate([IMAX - fi, IMAX + fi, hi - fw, fw - lo])
    target = steady(P, sp, load)
    res = scipy.optimize.linprog(
        np.zeros(n),
        A_ub=a_ub,
        b_ub=b_ub,
        A_eq=np.vstack([gi[-1], gw[-1]]),
        b_eq=target - free[-1],
        bounds=(-VMAX, VMAX),
        method="highs",
    )
    assert res.status in (0, 2), res.message
    return bool(res.status == 0)


@pytest.mark.parametrize("case", [STEPS[0], STEPS[3]])
def test_the_number_of_intervals_is_minimal(
    optima: dict[tuple[float, float, float], TimeOptimal], case: tuple[float, float, float]
) -> None:
    n = n_transfer(optima[case])
    assert eliminated_lp_feasible(case, n)
    assert not eliminated_lp_feasible(case, n - 1)


def transfer_time_lower_bound(case: tuple[float, float, float]) -> float:
    """A physical bound for a step between speeds >= 0 under a load >= 0. With s = sign of the step, the
    speed between w0 and sp: s J dw/dt = s (Kt i - T_L - b w) <= Kt s (i - i0), i0 = (T_L + b w0) / Kt the
    initial current; s La di/dt = s (V - Ra i - Ke w) <= V_max + Ra I_max - s Ke w0 =: La r. So s (i - i0)
    <= min(c, r t), c = I_max - s i0, and J |dw| <= Kt * integral of min(c, r t): solved for the time.
    I_max gets 0.1 % for the current between the samples, where the limit is not enforced (it bulges by
    < 1e-3 A)."""
    w0, sp, load = case
    s = 1.0 if sp >= w0 else -1.0
    imax = IMAX * 1.001
    i0 = (load + P.b * w0 * RAD_S_PER_RPM) / P.kt
    c = imax - s * i0
    r = (VMAX + P.ra * imax - s * P.ke * w0 * RAD_S_PER_RPM) / P.la
    e = P.j * abs(sp - w0) * RAD_S_PER_RPM / P.kt  # [A s]: the current-time area the step needs
    t_ramp = c / r
    if e <= r * t_ramp**2 / 2:
        return math.sqrt(2.0 * e / r)
    return t_ramp + (e - r * t_ramp**2 / 2) / c


@pytest.mark.parametrize("case", STEPS)
def test_transfer_time_between_physics_and_an_admissible_pid(
    optima: dict[tuple[float, float, float], TimeOptimal], case: tuple[float, float, float]
) -> None:
    r = optima[case]
    assert r.transfer_time_s >= transfer_time_lower_bound(case)
    pid = simulate(Scenario(*case), PID, preset="realistic", stats="full")
    m = pid.metrics
    assert isinstance(m, dict) and not pid.diverged
    # the PID respects the same drive limits. Not theorems (eq. 21 is not what the bound minimises, and a
    # response may enter a band before the bound is exactly on the set-point), but what a reference must
    # show against a PID that rises without overshoot: exactly there before it settles, rise no later,
    # a lower eq. 21
    assert r.transfer_time_s <= m["settling_time_s"]
    assert r.metrics["rise_time_s"] <= m["rise_time_s"]
    assert r.objective <= pid.objective


def test_metrics_and_objective_are_those_of_the_trace() -> None:
    sc = Scenario(1000.0, 2000.0, 0.1)
    r = time_optimal(sc, REAL, weights=(1.0, 2.0, 0.5, 3.0))
    assert r is not None
    m = mt.step_metrics(
        r.t_s, r.omega_rpm, 2000.0, 1000.0, voltage_v=r.voltage_v, current_a=r.current_a, ess_window_s=0.05
    )
    assert m == r.metrics
    assert r.objective == mt.objective(m, (1.0, 2.0, 0.5, 3.0))
    assert r.transfer_times_s == (r.transfer_time_s,)
    with pytest.raises(ValueError):
        r.omega_rpm[0] = 0.0  # read-only


def test_undefined_cases_return_none() -> None:
    assert time_optimal(Scenario(1000.0, 2000.0, 0.1), "paper") is None  # no supply limit
    assert time_optimal(Scenario(1000.0, 6000.0, 0.1), REAL) is None  # V_ss = 24.3 V > 24 V
    assert time_optimal(Scenario(1000.0, 2000.0, 3.2), REAL) is None  # i_ss = 86 A > 80 A
    assert time_optimal(Scenario(500.0, 3000.0, 0.5, duration_s=0.01), REAL) is None  # needs 12.3 ms
    # a load change where the set-point does not change
    assert time_optimal(Scenario(1000.0, 2000.0, [[0.0, 0.1], [0.5, 0.3]]), REAL) is None
    got = time_optimal_objectives([Scenario(1000.0, 2000.0, 0.1), Scenario(1000.0, 6000.0, 0.1)], REAL)
    r = time_optimal(Scenario(1000.0, 2000.0, 0.1), REAL)
    assert r is not None
    assert got[0] == r.objective and math.isnan(got[1])


def test_a_step_to_the_initial_speed_takes_no_time() -> None:
    r = time_optimal(Scenario(1500.0, 1500.0, 0.2), REAL)
    assert r is not None
    assert r.transfer_time_s == 0.0
    const = np.full(r.t_s.size, 1500.0)
    m = mt.step_metrics(r.t_s, const, 1500.0, 1500.0, ess_window_s=0.05)
    np.testing.assert_allclose(r.omega_rpm, 1500.0, rtol=1e-12)
    assert r.objective == pytest.approx(mt.objective(m), abs=1e-9)
    assert r.objective == pytest.approx(0.0, abs=1e-9)


def test_down_and_up_steps_mirror_the_limits(optima: dict[tuple[float, float, float], TimeOptimal]) -> None:
    up, down = optima[STEPS[0]], optima[STEPS[2]]
    assert np.all(np.diff(up.omega_rpm[: n_transfer(up)]) >= -1e-9)  # monotone: it never turns back
    assert np.all(np.diff(down.omega_rpm[: n_transfer(down)]) <= 1e-9)
    assert np.max(up.voltage_v) == pytest.approx(VMAX) and np.min(down.voltage_v) == pytest.approx(-VMAX)
    for r in (up, down):  # in the bands before it is exactly there
        assert r.metrics["rise_time_s"] <= r.metrics["settling_time_s"] <= r.transfer_time_s


def test_a_profile_is_bounded_segment_by_segment() -> None:
    sc = Scenario.trial(3)
    r = time_optimal(sc, REAL)
    assert r is not None
    assert len(r.transfer_times_s) == 5 and r.transfer_time_s == pytest.approx(sum(r.transfer_times_s))
    # the first segment is the step from omega0 under the first load
    load0 = sc.load_at(0.0)
    first = time_optimal(Scenario(500.0, 1500.0, load0, duration_s=1.0), REAL)
    assert first is not None and r.transfer_times_s[0] == first.transfer_time_s
    np.testing.assert_allclose(r.omega_rpm[:10000], first.omega_rpm, atol=1e-9)
    segs = mt.segment_metrics(
        r.t_s,
        r.omega_rpm,
        sc.setpoint_profile,
        sc.omega0_rpm,
        0.05,
        voltage_v=r.voltage_v,
        current_a=r.current_a,
    )
    assert r.objective == pytest.approx(mt.episode_objective(segs), rel=1e-12)
    assert r.metrics["segments"] == segs
    # every segment's transfer stays between the previous set-point and its own, and ends held on it
    prev = 500.0
    for k, ((t0, sp), tk) in enumerate(zip(sc.setpoint_profile, r.transfer_times_s, strict=True)):
        seg = slice(round(t0 / 1e-4), round(t0 / 1e-4) + 10000)
        w = r.omega_rpm[seg]
        assert np.all(w >= min(prev, sp) - 1e-6) and np.all(w <= max(prev, sp) + 1e-6), k
        np.testing.assert_allclose(w[round(tk / 1e-4) - 1 :], sp, atol=1e-6, rtol=0)
        prev = sp
    assert np.max(np.abs(r.current_a)) <= IMAX + 1e-6 and np.max(np.abs(r.voltage_v)) <= VMAX + 1e-9


def test_a_coarser_voltage_grid() -> None:
    r = time_optimal(Scenario(1000.0, 2000.0, 0.1), REAL, dt_s=1e-3)
    assert r is not None and r.t_s.size == 1500 and r.dt_s == 1e-3
    # coarser voltages, but the limits checked at fewer samples: no order to the 1e-4 s grid's 7.1 ms
    fine = time_optimal(Scenario(1000.0, 2000.0, 0.1), REAL)
    assert fine is not None and abs(r.transfer_time_s - fine.transfer_time_s) <= 1e-3
    assert r.transfer_time_s / 1e-3 == pytest.approx(round(r.transfer_time_s / 1e-3), abs=1e-9)
    with pytest.raises(ValueError, match="dt_s"):
        time_optimal(Scenario(1000.0, 2000.0, 0.1), REAL, dt_s=7e-4)


def test_a_supply_limit_alone_bounds_too() -> None:
    """Without the current limit the transfer can only be as fast or faster; from standstill to 3000 rpm
    the realistic drive's 80 A binds, so it is faster there, with the current beyond 80 A."""
    volt_only = PlantConfig(name="volt-only", voltage_limit_v=VMAX)
    sc = Scenario(0.0, 3000.0, 0.0)
    free, capped = time_optimal(sc, volt_only), time_optimal(sc, REAL)
    assert free is not None and capped is not None
    assert free.transfer_time_s < capped.transfer_time_s
    assert np.max(np.abs(free.current_a)) > IMAX and np.max(np.abs(free.voltage_v)) <= VMAX + 1e-9
