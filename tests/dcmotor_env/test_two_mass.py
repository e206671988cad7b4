"""The two-mass drive (``dcmotor_env.two_mass``) against scipy's solve_ivp, the rigid DC motor it tends to,
closed forms, and the public API.

A cold numba cache compiles each new kernel variant in a few seconds, so the file compiles three and
shares them: the drive (``PLANT``; ``ENCODER``'s options are values of the drive's and the law's records,
not another variant) at the full metrics level and at the GA's objective level, and the ideal amplifier
(``FREE``) without metrics.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.integrate import solve_ivp

import dcmotor_env
from dcmotor_env import MotorParams, PlantConfig, Scenario, simulate
from dcmotor_env import kernel as kn
from dcmotor_env.batch import MotorBatch
from dcmotor_env.bounds import time_optimal
from dcmotor_env.motor import load_estimate_nm
from dcmotor_env.plant import closed_loop_matrix, closed_loop_radius, closed_loop_stable, unstable_count
from dcmotor_env.plant import discrete_matrices as dc_discrete_matrices
from dcmotor_env.two_mass import (
    TwoMassDrive,
    TwoMassParams,
    continuous_matrices,
    discrete_matrices,
    zoh_coefficients,
)

RPM = 60.0 / (2.0 * math.pi)
DT = 1e-4
#: the drive of the brief: +-24 V, 80 A, anti-windup (kernel variant "drive")
PLANT = PlantConfig(
    name="two-mass", motor=TwoMassParams(), voltage_limit_v=24.0, current_limit_a=80.0, anti_windup=True
)
#: the same drive with a 16-bit encoder, the derivative filtered on the measurement and a bumpless start
#: (the same variant: these are fields of the drive's and the law's records)
ENCODER = PLANT.replace(
    name="two-mass-enc",
    encoder_counts_per_rev=2**16,
    derivative_on="measurement",
    derivative_filter_tau_s=5e-4,
    bumpless_start=True,
)
#: the ideal amplifier (no limit: the kernel's "ideal" variant, whose linear loop the stability test judges)
FREE = PlantConfig(name="two-mass-free", motor=TwoMassParams())
G = (2.05, 10.0, 0.009)


# -- the independent reference: the ODE, integrated by solve_ivp -------------------------------------
def rhs(p: TwoMassParams, v: float, tl: float) -> Callable[[float, np.ndarray], np.ndarray]:
    """The continuous ODE, state (i, w_m, w_L, phi, theta_m), written from the module docstring."""

    def f(_t: float, x: np.ndarray) -> np.ndarray:
        i, wm, wl, ph = x[0], x[1], x[2], x[3]
        ts = p.k_shaft * ph + p.c_shaft * (wm - wl)  # the shaft's torque
        return np.array(
            [
                (v - p.ra * i - p.ke * wm) / p.la,
                (p.kt * i - p.b * wm - ts) / p.j,
                (ts - p.b_load * wl - tl) / p.j_load,
                wm - wl,
                wm,
            ]
        )

    return f


def ode_step(p: TwoMassParams, v: float, tl: float, x: np.ndarray, dt: float = DT) -> np.ndarray:
    sol = solve_ivp(rhs(p, v, tl), (0.0, dt), x, method="DOP853", rtol=1e-12, atol=1e-12)
    return sol.y[:, -1]


def steady(p: TwoMassParams, w: float, tl: float) -> np.ndarray:
    """(i, w_m, w_L, phi, theta_m = 0) in steady state: both speeds w, the shaft carrying T_L + b_L w."""
    return np.array([(tl + (p.b + p.b_load) * w) / p.kt, w, w, (tl + p.b_load * w) / p.k_shaft, 0.0])


#: one substep of a plant: (voltage, load, state) -> the state after it (state[0] the current, state[1] the
#: measured motor speed, state[4] the motor angle if there is an encoder)
Step = Callable[[float, float, np.ndarray], np.ndarray]


def ode_plant(p: TwoMassParams) -> Step:
    return lambda v, tl, x: ode_step(p, v, tl, x)


def reference_loop(
    plant: PlantConfig,
    step: Step,
    x0: np.ndarray,
    sp: Callable[[float], float],
    tl: Callable[[float], float],
    n: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The drive's discrete PID law (docs/model.md, "The discrete PID law as implemented") with gains
    ``G``, in plain Python, on ``step`` from the steady state ``x0``: the states after each substep
    (n, len(x0)), the voltages held (n,) and the measured speeds after each substep (n,). The current
    regulator's cap (the voltages that end the substep at +-imax) comes from the plant itself: the end
    current is affine in the voltage held, so two steps give it."""
    p = plant.motor
    kp, ki, kd = G
    dt = plant.dt_s
    a = plant.derivative_alpha
    x = x0
    v_hold = p.ra * x[0] + p.ke * x[1]
    integ = v_hold / ki if plant.bumpless_start else 0.0
    per_count = 2.0 * math.pi / plant.encoder_counts_per_rev if plant.encoder_counts_per_rev else 0.0
    # the measurement at t = 0: the true speed, or the counts of the substep before (the angle is 0 now)
    y = -math.floor(-x[1] * dt / per_count) * per_count / dt if per_count else x[1]
    count_prev = 0.0
    d_prev = None
    dfilt = 0.0
    xs, vs, ys = np.empty((n, x0.size)), np.empty(n), np.empty(n)
    for k in range(n):
        t = k * dt
        e = sp(t) / RPM - y
        d_in = -y if plant.derivative_on == "measurement" else e
        raw = 0.0 if d_prev is None else (d_in - d_prev) / dt
        dfilt = a * dfilt + (1.0 - a) * raw
        d_prev = d_in
        load = tl(t)
        i_at_0 = step(0.0, load, x)[0]
        i_per_v = step(1.0, load, x)[0] - i_at_0

        def limited(u: float, i_at_0: float = i_at_0, i_per_v: float = i_per_v) -> float:
            u = min(max(u, (-plant.imax - i_at_0) / i_per_v), (plant.imax - i_at_0) / i_per_v)
            return min(max(u, -plant.vmax), plant.vmax)

        cand = integ + e * dt
        v_raw = kp * e + ki * cand + kd * dfilt
        v = limited(v_raw)
        if plant.anti_windup and v != v_raw:
            cand = integ
            v = limited(kp * e + ki * cand + kd * dfilt)
        integ = cand
        x = step(v, load, x)
        if per_count:
            count = math.floor(x[4] / per_count)
            y = (count - count_prev) * per_count / dt
            count_prev = count
        else:
            y = x[1]
        xs[k], vs[k], ys[k] = x, v, y
    return xs, vs, ys


def kernel_loop(plant: PlantConfig, sc: Scenario, gains: tuple[float, float, float]) -> np.ndarray:
    """The kernel's run of ``sc``, one substep per call: (n, 6) as ``reference_loop``'s."""
    mb = MotorBatch(plant, 1)
    mb.reset([sc])
    m = mb.model
    assert isinstance(m, TwoMassDrive)
    out = np.empty((sc.n_substeps, 6))
    for k in range(sc.n_substeps):
        mb.advance(np.array([gains]), 1)
        s = kn.plant_state(mb.x)
        out[k] = (
            m.current_a(s)[0],
            m.speed_rad_s(s)[0],
            m.load_speed_rad_s(s)[0],
            m.twist_rad(s)[0],
            mb.voltage_v[0],
            m.measured_speed_rad_s(s)[0],
        )
    return out


# -- parameters ----------------------------------------------------------------------------------------
def test_defaults_are_the_shipped_motor_with_a_resonant_load() -> None:
    p = TwoMassParams()
    m = MotorParams()
    assert (p.ra, p.la, p.ke, p.kt, p.j, p.b) == (m.ra, m.la, m.ke, m.kt, m.j, m.b)
    assert 50.0 < p.resonance_hz < 300.0 and p.antiresonance_hz < p.resonance_hz
    # the formula against the mechanism's own eigenvalues: undamped, frictionless, the current held
    a, _ = continuous_matrices(TwoMassParams(b=0.0, b_load=0.0, c_shaft=0.0))
    ev = np.linalg.eigvals(a[1:, 1:])  # (w_m, w_L, phi)
    assert np.max(np.abs(ev.imag)) / (2 * math.pi) == pytest.approx(p.resonance_hz, rel=1e-12)
    a_held, _ = continuous_matrices(TwoMassParams(b_load=0.0, c_shaft=0.0))
    ev = np.linalg.eigvals(a_held[2:, 2:])  # the motor held still: the load on the shaft alone
    assert np.max(np.abs(ev.imag)) / (2 * math.pi) == pytest.approx(p.antiresonance_hz, rel=1e-12)
    assert p.rigid() == MotorParams(j=m.j + p.j_load, b=m.b + p.b_load)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"k_shaft": 0.0}, "TwoMassParams.k_shaft = 0.0: must be > 0"),
        ({"j_load": -1e-4}, "TwoMassParams.j_load = -0.0001: must be > 0"),
        ({"b_load": -1.0}, "TwoMassParams.b_load = -1.0: must be >= 0"),
        ({"c_shaft": math.nan}, "TwoMassParams.c_shaft = nan: must be a finite real number"),
        ({"ra": "0.1"}, "TwoMassParams.ra = '0.1': must be a real number"),
    ],
)
def test_bad_values_get_the_one_line_error(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=f"^{message.replace('.', '[.]').replace('(', '[(]')}$"):
        TwoMassParams(**kwargs)


def test_scaled_and_its_refusals() -> None:
    p = TwoMassParams().scaled(j_load=2.0, k_shaft=0.5)
    assert (p.j_load, p.k_shaft, p.j) == (2e-4, 7.5, 5e-5)
    with pytest.raises(ValueError, match=r"TwoMassParams.scaled: unknown key\(s\) \['spring'\]"):
        TwoMassParams().scaled(spring=2.0)
    with pytest.raises(ValueError, match=r"TwoMassParams\.scaled\.k_shaft = -1\.0: must be > 0"):
        TwoMassParams().scaled(k_shaft=-1.0)


def test_to_dict_from_dict_round_trip_records_the_kind() -> None:
    d = PLANT.to_dict()
    assert d["motor"]["kind"] == "two-mass" and d["motor"]["k_shaft"] == 15.0
    back = PlantConfig.from_dict(d)
    assert back == PLANT and isinstance(back.motor, TwoMassParams)
    assert "kind" not in PlantConfig().to_dict()["motor"]  # the DC motor's record is unchanged
    with pytest.raises(ValueError, match=r"TwoMassParams: unknown key\(s\) \['spring'\]"):
        PlantConfig.from_dict({**d, "motor": {**d["motor"], "spring": 1.0}})
    with pytest.raises(ValueError, match=r"TwoMassParams\.k_shaft = -1: must be > 0"):
        PlantConfig.from_dict({**d, "motor": {**d["motor"], "k_shaft": -1}})


# -- the discretisation against solve_ivp --------------------------------------------------------------
def test_zoh_matches_solve_ivp_under_voltage_and_load_steps() -> None:
    # Open loop, from rest: 2000 substeps of a random piecewise-constant voltage (held 1-50 substeps) and
    # load; the exact ZOH recursion, with the motor angle, against the ODE integrated interval by interval.
    p = TwoMassParams()
    rng = np.random.default_rng(7)
    n = 2000
    holds = np.repeat(rng.uniform(-24.0, 24.0, n), rng.integers(1, 50, n))[:n]
    loads = np.repeat(rng.uniform(-0.5, 0.5, n), rng.integers(1, 200, n))[:n]
    ad, bd = discrete_matrices(p, DT)
    c = zoh_coefficients(p, DT)
    th_x, th_v, th_t = c[24:28], c[28], c[29]
    x = np.zeros(4)
    th = 0.0
    xr = np.zeros(5)
    err = np.zeros(5)
    scale = np.zeros(5)
    for k in range(n):
        u = np.array([holds[k], loads[k]])
        th = th + th_x @ x + th_v * u[0] + th_t * u[1]
        x = ad @ x + bd @ u
        xr = ode_step(p, u[0], u[1], xr)
        err = np.maximum(err, np.abs(np.append(x, th) - xr))
        scale = np.maximum(scale, np.abs(xr))
    # i, w_m, w_L, phi, theta_m: within 1e-11 of each one's range over the run (measured: 2e-14)
    assert np.all(err < 1e-11 * scale), (err, scale)


def test_stiff_shaft_tends_to_the_rigid_dc_motor() -> None:
    # The kernel's two-mass drive on ever stiffer shafts (the shaft mode's damping ratio held at 0.1)
    # against the DC motor of inertia J + J_L and friction b + b_L: the same PID law on the DC plant's own
    # exact ZOH (``dcmotor_env.plant.discrete_matrices``). The motor speed's gap closes.
    sc = Scenario(500.0, 1500.0, [[0.0, 0.2], [0.05, 0.4]], 0.1)
    p = TwoMassParams()
    dc = p.rigid()
    ad, bd = dc_discrete_matrices(dc, DT)
    x0 = np.array([dc.steady_current_a(500.0 / RPM, 0.2), 500.0 / RPM])
    xs, _, _ = reference_loop(
        PLANT, lambda v, tl, x: ad @ x + bd @ np.array([v, tl]), x0, sc.setpoint_at, sc.load_at, sc.n_substeps
    )
    j_r = p.j * p.j_load / (p.j + p.j_load)
    gaps = []
    for k in (1e3, 1e5, 1e7):
        stiff = TwoMassParams(k_shaft=k, c_shaft=0.2 * math.sqrt(k * j_r))
        r = simulate(sc, G, preset=PLANT.replace(motor=stiff))
        gaps.append(float(np.max(np.abs(r.omega_rpm - xs[:, 1] * RPM))))
        np.testing.assert_allclose(r.current_a, xs[:, 0], rtol=0, atol=100 * gaps[-1])
    assert gaps[-1] < 1e-3  # rpm, on a 1000 rpm step (measured: 2.9, 0.10, 1.7e-4 rpm)
    assert gaps[0] > 10 * gaps[1] > 100 * gaps[2]  # at least 10x closer per 100x stiffer


# -- the kernel against solve_ivp and closed forms -----------------------------------------------------
@pytest.mark.parametrize("plant", [PLANT, ENCODER], ids=lambda p: p.name)
def test_closed_loop_matches_solve_ivp_sample_by_sample(plant: PlantConfig) -> None:
    # A step that drives the current into its limit and the voltage into the supply's, a load step, then
    # a set-point step down: the kernel (one substep per call, every state) against the same PID law on
    # the ODE integrated by solve_ivp.
    sc = Scenario(500.0, [[0.0, 1500.0], [0.03, 1200.0]], [[0.0, 0.2], [0.02, 0.5]], 0.04)
    got = kernel_loop(plant, sc, G)
    p = plant.motor
    assert isinstance(p, TwoMassParams)
    xs, vs, ys = reference_loop(
        plant, ode_plant(p), steady(p, 500.0 / RPM, 0.2), sc.setpoint_at, sc.load_at, 400
    )
    ref = np.column_stack([xs[:, :4], vs, ys])
    assert np.isclose(np.max(np.abs(ref[:, 0])), 80.0, rtol=1e-9)  # the current limit bound
    scale = np.max(np.abs(ref), axis=0)
    err = np.max(np.abs(got - ref), axis=0)
    # (i, w_m, w_L, phi, V, y): within 1e-10 of each one's range (measured: 2e-13 for V, 1e-14 for the
    # states); the encoder's counts are the same
    assert np.all(err < 1e-10 * scale), err / scale
    # and simulate's traces are the kernel's
    r = simulate(sc, G, preset=plant)
    np.testing.assert_array_equal(r.omega_rpm, got[:, 1] * RPM)
    np.testing.assert_array_equal(r.current_a, got[:, 0])


def test_initial_state_is_the_steady_state_and_holds() -> None:
    # Bumpless at zero error: the PID outputs the holding voltage, and every state stays put (a fixed
    # point of the discrete plant: both speeds omega0, twist (T_L + b_L w) / k, i = (T_L + (b + b_L) w) / Kt).
    plant = PLANT.replace(bumpless_start=True)
    p = TwoMassParams()
    mb = MotorBatch(plant, 1)
    mb.reset([Scenario(2000.0, 2000.0, 0.3, 0.2)])
    w = 2000.0 / RPM
    s0 = kn.plant_state(mb.x).copy()
    m = mb.model
    assert isinstance(m, TwoMassDrive)
    assert m.current_a(s0)[0] == pytest.approx(p.steady_current_a(w, 0.3), rel=1e-15)
    assert m.load_speed_rad_s(s0)[0] == m.speed_rad_s(s0)[0] == w
    assert m.twist_rad(s0)[0] == pytest.approx(p.steady_twist_rad(w, 0.3), rel=1e-15)
    assert mb.voltage_v[0] == pytest.approx(p.steady_voltage_v(w, 0.3), rel=1e-15)
    # the gain table's load estimate is exact in steady state
    assert load_estimate_nm(plant, mb.omega_rad_s * RPM, mb.current_a)[0] == pytest.approx(0.3, rel=1e-12)
    mb.advance(np.array([G]), 2000)
    s1 = kn.plant_state(mb.x)
    for read in (m.current_a, m.speed_rad_s, m.load_speed_rad_s, m.twist_rad):
        assert read(s1)[0] == pytest.approx(read(s0)[0], rel=1e-10)
    assert mb.row_values(0)["twist"] == m.twist_rad(s1)[0]


def test_closed_loop_settles_on_the_closed_form_steady_state() -> None:
    p = TwoMassParams()
    # the integral settles the error with a time constant of about 0.2 s (the slowest closed-loop pole)
    r = simulate(Scenario(500.0, 1500.0, 0.3, 1.5), G, preset=PLANT)
    w = 1500.0 / RPM
    assert r.omega_rpm[-1] == pytest.approx(1500.0, abs=0.5)
    assert r.voltage_v[-1] == pytest.approx(p.steady_voltage_v(w, 0.3), rel=1e-3)
    assert r.current_a[-1] == pytest.approx(p.steady_current_a(w, 0.3), rel=1e-3)
    assert p.steady_speed_rad_s(r.voltage_v[-1], 0.3) * RPM == pytest.approx(r.omega_rpm[-1], rel=1e-4)


def test_closed_loop_matrix_is_the_kernels_linear_loop() -> None:
    # Without limits (the ideal amplifier: the kernel's "ideal" variant) the kernel's motor speed is the
    # linearised closed loop iterated from the start's deviation from the set-point's equilibrium; so the
    # stability test judges the loop the kernel runs.
    p = TwoMassParams()
    sp, w0, tl = 1500.0 / RPM, 1000.0 / RPM, 0.2
    sc = Scenario(w0 * RPM, sp * RPM, tl, 0.05)
    mb = MotorBatch(FREE, 1, stats="none")
    assert mb.model.variant(kn.law_has_drive_features(mb.law)) == "ideal"
    mb.reset([sc])
    rec = np.zeros((3, 1, sc.n_substeps))
    mb.advance(np.array([G]), sc.n_substeps, rec)
    m = closed_loop_matrix(FREE, np.array(G))
    assert m.shape == (8, 8)  # (i, w_m, w_L, phi, y, integral, previous derivative input, D)
    x = np.array(
        [
            p.steady_current_a(w0, tl) - p.steady_current_a(sp, tl),
            w0 - sp,
            w0 - sp,
            p.steady_twist_rad(w0, tl) - p.steady_twist_rad(sp, tl),
            0.0,
            -p.steady_voltage_v(sp, tl) / G[1],  # the integral holding the set-point's voltage
            sp - w0,  # the derivative's previous input: the first error (no kick)
            0.0,
        ]
    )
    ws = np.empty(sc.n_substeps)
    for k in range(sc.n_substeps):
        x = m @ x
        ws[k] = sp + x[1]
    assert np.max(np.abs(rec[2])) > 24.0  # beyond the drive's supply: only the ideal amplifier is linear
    np.testing.assert_allclose(rec[0, 0], ws * RPM, rtol=0, atol=1e-9)  # measured: 1e-12


def test_stability_test_agrees_with_40_digit_eigenvalues() -> None:
    # A soft shaft, against the spectral radius in 40-digit arithmetic: small integral gains (a pole within
    # 1e-6 of z = 1 beside the shaft's and the rigid mode's: the Schur-Cohn recursion on the rounded
    # characteristic polynomial misjudged 4 of these 30), and the 5 gains nearest the edge either side.
    mpmath = pytest.importorskip("mpmath")
    mpmath.mp.dps = 40
    plant = PlantConfig(name="soft", motor=TwoMassParams(k_shaft=5.0))
    rng = np.random.default_rng(0)
    slow = np.column_stack(
        [10 ** rng.uniform(-3, 0, 30), 10 ** rng.uniform(-4, -3.3, 30), 10 ** rng.uniform(-3.5, -1.3, 30)]
    )
    box = np.column_stack([rng.uniform(0, 10, 5000), rng.uniform(0, 10, 5000), rng.uniform(0, 0.1, 5000)])
    r = closed_loop_radius(plant, box)
    edge = box[
        np.concatenate(
            [np.argsort(np.where(r < 1, 1 - r, 1.0))[:5], np.argsort(np.where(r > 1, r - 1, 1.0))[:5]]
        )
    ]
    gains = np.concatenate([slow, edge])
    st = closed_loop_stable(plant, gains)
    for g, s in zip(gains, st, strict=True):
        ev = mpmath.eig(mpmath.matrix(closed_loop_matrix(plant, g).tolist()), left=False, right=False)
        assert bool(s) == (max(abs(e) for e in ev) < 1), g
    assert 0 < unstable_count(plant, gains) < len(gains)
    assert unstable_count(PLANT, gains) is None  # with limits the test does not apply


# -- the public API --------------------------------------------------------------------------------------
def test_env_passes_check_env_and_vector_env_steps() -> None:
    env = gym.make("DCMotorPID-v0", preset=PLANT)
    check_env(env.unwrapped)
    env.reset(seed=0, options={"omega0_rpm": 500.0, "setpoint_rpm": 1500.0, "load_torque_nm": 0.2})
    _, reward, terminated, _, info = env.step(env.unwrapped.gains_to_action(G, np.float64))
    assert np.isfinite(reward) and not terminated and 500.0 < info["omega_rpm"] < 1600.0
    venv = gym.make_vec("DCMotorPID-v0", num_envs=3, vectorization_mode="vector_entry_point", preset=PLANT)
    venv.reset(seed=0)
    _, rewards, *_ = venv.step(venv.action_space.sample())
    assert np.all(np.isfinite(rewards))


def test_evaluate_and_the_ga_run_on_it() -> None:
    from agents import ga
    from agents.fixed import FixedController

    scs = [Scenario(500.0, 1500.0, 0.2, 0.1), Scenario(1500.0, 800.0, 0.4, 0.1)]
    runs = dcmotor_env.evaluate([("fixed", FixedController(G))], scs, PLANT)
    assert [r.objective for r in runs] == pytest.approx(
        [simulate(s, G, preset=PLANT).objective for s in scs], rel=1e-12
    )
    cfg = ga.GAConfig(population=6, generations=2)
    res = ga.tune(scs[0], PLANT, config=cfg, seed=0)
    assert np.isfinite(res.objective) and res.objective == pytest.approx(
        simulate(scs[0], res.gains, preset=PLANT).objective, rel=1e-9
    )
    many = ga.tune_many(
        scs,
        [np.random.SeedSequence(s) for s in (1, 2)],
        PLANT,
        config=dataclasses.replace(cfg, engine="vectorized"),
    )
    assert len(many) == 2 and all(np.isfinite(m.objective) for m in many)
    assert ga.labeller(PLANT) is ga.DRIVE_LABELLER
    assert time_optimal(scs[0], PLANT) is None  # the LP models the DC motor only


def test_a_plant_refuses_another_types_params() -> None:
    mb = MotorBatch(PLANT, 1)
    with pytest.raises(ValueError, match="must be a TwoMassParams on a 'two-mass' plant"):
        mb.reset([Scenario(500.0, 1500.0, 0.2, 0.01)], motor_params=[MotorParams()])
