"""The ZOH plant against closed forms, python-control and scipy's solve_ivp."""

from __future__ import annotations

import control
import numpy as np
import pytest

from dcmotor_env import MotorParams, PlantConfig, Scenario, kernel, simulate
from dcmotor_env.batch import MotorBatch
from dcmotor_env.metrics import DIVERGENCE_PENALTY
from dcmotor_env.params import PRESETS
from dcmotor_env.plant import continuous_matrices, discrete_matrices
from tests.reference import RPM, closed_loop, options_of


def test_open_loop_eigenvalues_match_physics_notes() -> None:
    a, _ = continuous_matrices(MotorParams())
    ev = np.sort_complex(np.linalg.eigvals(a))
    assert ev.real == pytest.approx([-56.75, -56.75], abs=0.01)
    assert abs(ev.imag[0]) == pytest.approx(112.8, abs=0.1)


def test_zoh_matches_python_control_c2d() -> None:
    p = MotorParams()
    a, b = continuous_matrices(p)
    sysd = control.c2d(control.ss(a, b, np.eye(2), np.zeros((2, 2))), 1e-4, method="zoh")
    ad, bd = discrete_matrices(p, 1e-4)
    np.testing.assert_allclose(ad, sysd.A, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(bd, sysd.B, rtol=1e-12, atol=1e-15)


def test_closed_form_steady_state_with_load() -> None:
    # Kp only, a constant V would be needed: use Ki to drive w to the set-point, then compare V with the
    # closed form V = Ra (T_L + b w)/Kt + Ke w.
    p = MotorParams()
    sc = Scenario(500.0, 1500.0, 0.3, 1.5)
    r = simulate(sc, (1.0, 10.0, 0.0))
    w = 1500.0 / RPM
    assert r.omega_rpm[-1] == pytest.approx(1500.0, abs=0.5)
    assert r.voltage_v[-1] == pytest.approx(p.steady_voltage_v(w, 0.3), rel=1e-3)
    assert r.current_a[-1] == pytest.approx(p.steady_current_a(w, 0.3), rel=1e-3)
    # and the speed formula for the voltage it holds
    assert p.steady_speed_rad_s(r.voltage_v[-1], 0.3) * RPM == pytest.approx(r.omega_rpm[-1], rel=1e-3)


def test_initial_state_is_steady() -> None:
    # With zero gains the motor gets 0 V; its first sample must follow from the steady current exactly.
    sc = Scenario(1000.0, 1000.0, 0.1, 0.01)
    r = simulate(sc, (0.0, 0.0, 0.0))
    p = MotorParams()
    w0 = 1000.0 / RPM
    i0 = (0.1 + p.b * w0) / p.kt
    ad, bd = discrete_matrices(p, 1e-4)
    x1 = ad @ np.array([i0, w0]) + bd @ np.array([0.0, 0.1])
    assert r.current_a[0] == pytest.approx(x1[0], rel=1e-12)
    assert r.omega_rpm[0] == pytest.approx(x1[1] * RPM, rel=1e-12)


CLIP = PlantConfig(name="clip", voltage_limit_v=24.0, anti_windup=True)


def reference_of(plant: PlantConfig) -> dict:
    """The reference's options for a plant config (the reference shares no code with the kernel)."""
    return options_of(plant)


@pytest.mark.parametrize(
    ("plant", "gains", "w0", "sp", "tl"),
    [
        (PlantConfig(), (2.05, 10.0, 0.009), 500.0, 1500.0, 0.2),
        (PlantConfig(), (10.0, 10.0, 0.0), 500.0, 2000.0, 0.05),
        (CLIP, (2.05, 10.0, 0.009), 500.0, 1500.0, 0.2),
        (CLIP, (5.0, 10.0, 0.02), 500.0, 300.0, 0.4),
        # the realistic drive: current limit (binding on the 0 -> 3000 rpm step), derivative on the
        # filtered measurement, bumpless start, 18-bit encoder
        (PRESETS["realistic"], (2.05, 10.0, 0.009), 500.0, 1500.0, 0.2),
        (PRESETS["realistic"], (10.0, 10.0, 0.02), 0.0, 3000.0, 0.5),
        (PRESETS["realistic"], (3.0, 10.0, 0.005), 2500.0, 1000.0, 0.3),
        # each feature alone
        (PlantConfig(name="i", current_limit_a=30.0), (5.0, 10.0, 0.01), 500.0, 2500.0, 0.2),
        (
            PlantConfig(name="i-aw", current_limit_a=30.0, anti_windup=True),
            (5.0, 10.0, 0.0),
            500.0,
            2500.0,
            0.2,
        ),
        (PlantConfig(name="dm", derivative_on="measurement"), (2.05, 10.0, 0.009), 500.0, 1500.0, 0.2),
        (PlantConfig(name="f", derivative_filter_tau_s=2e-3), (2.05, 10.0, 0.03), 500.0, 1500.0, 0.2),
        (PlantConfig(name="bl", bumpless_start=True), (2.05, 10.0, 0.009), 2500.0, 1000.0, 0.3),
        (PlantConfig(name="enc", encoder_counts_per_rev=4096), (1.0, 5.0, 0.0), 500.0, 1500.0, 0.2),
    ],
    ids=lambda x: x.name if isinstance(x, PlantConfig) else None,
)
def test_closed_loop_matches_solve_ivp(
    plant: PlantConfig, gains: tuple, w0: float, sp: float, tl: float
) -> None:
    sc = Scenario(w0, sp, tl, 0.03)
    r = simulate(sc, gains, preset=plant)
    w, i, v, _ = closed_loop(w0, sp, tl, gains, sc.n_substeps, **reference_of(plant))
    err_w = np.max(np.abs(r.omega_rpm - w))
    assert err_w < 1e-6 * max(1.0, np.max(np.abs(w)))
    np.testing.assert_allclose(r.current_a, i, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(r.voltage_v, v, rtol=1e-6, atol=1e-6)


def test_sensor_noise_matches_solve_ivp() -> None:
    # The reference gets the kernel's noise samples (the generator is tested in test_noise.py); the law
    # that uses them (encoder count, then noise, then the derivative on the measurement) is its own.
    plant = PRESETS["realistic"].replace(speed_noise_std_rpm=10.0)
    sc = Scenario(500.0, 1500.0, 0.2, 0.02)
    r = simulate(sc, (2.05, 10.0, 0.009), preset=plant, noise_seed=5)
    key = np.random.SeedSequence(5, spawn_key=(0,)).generate_state(1, np.uint64)[0]
    noise = [10.0 / RPM * kernel.speed_noise(key, k) for k in range(sc.n_substeps)]
    w, _i, v, _ = closed_loop(
        500.0, 1500.0, 0.2, (2.05, 10.0, 0.009), sc.n_substeps, **reference_of(plant), noise_rad_s=noise
    )
    np.testing.assert_allclose(r.omega_rpm, w, rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(r.voltage_v, v, rtol=1e-6, atol=1e-6)


def test_current_limit_holds_at_every_sample_and_inside_substeps() -> None:
    # 0 -> 3000 rpm against 0.5 N m asks for far more than 80 A: the drive holds the limit exactly at the
    # samples, and the exact solution between samples passes it by at most 1e-4 relative.
    plant = PRESETS["realistic"]
    sc = Scenario(0.0, 3000.0, 0.5, 0.05)
    r = simulate(sc, (10.0, 10.0, 0.02), preset=plant)
    assert np.max(np.abs(r.current_a)) == pytest.approx(80.0, rel=1e-12)
    assert np.sum(np.isclose(np.abs(r.current_a), 80.0, rtol=1e-9)) > 20  # it binds for a while
    peak: list[float] = []
    closed_loop(0.0, 3000.0, 0.5, (10.0, 10.0, 0.02), 200, **reference_of(plant), peak_current=peak)
    assert max(peak) <= 80.0 * (1 + 1e-4)
    # without the limit the same loop draws more (the 24 V supply is then what bounds it)
    free = simulate(sc, (10.0, 10.0, 0.02), preset=plant.replace(current_limit_a=None))
    assert np.max(np.abs(free.current_a)) > 95.0


def test_bumpless_start_holds_omega0_exactly() -> None:
    # Zero error at t = 0 (set-point = omega0): Ki I starts at the holding voltage, so V(0) = V_ss and the
    # motor stays at omega0; without it the PID drops V to 0 and the speed sags.
    p = MotorParams()
    w0 = 2000.0 / RPM
    v_ss = p.steady_voltage_v(w0, 0.3)
    plant = PlantConfig(name="bl", bumpless_start=True)
    r = simulate(Scenario(2000.0, 2000.0, 0.3, 0.2), (2.05, 10.0, 0.009), preset=plant)
    assert r.voltage_v[0] == pytest.approx(v_ss, rel=1e-12)
    assert np.max(np.abs(r.omega_rpm - 2000.0)) < 1e-9
    assert np.max(np.abs(r.voltage_v - v_ss)) < 1e-9
    cold = simulate(Scenario(2000.0, 2000.0, 0.3, 0.2), (2.05, 10.0, 0.009))
    assert cold.voltage_v[0] == pytest.approx(0.0, abs=1e-12) and np.min(cold.omega_rpm) < 1990.0
    # and on a downward step it removes the undershoot that winding the integral back up costs
    down = Scenario(2692.6, 2320.5, 0.061, 1.5)
    g = (3.40, 10.0, 0.0054)
    assert simulate(down, g, preset=plant).objective < 0.2 * simulate(down, g).objective


def test_derivative_on_measurement_has_no_setpoint_kick() -> None:
    # Trial 3's set-point steps: on the error, Kd * 500 rpm / dt alone is 4712 V at t = 1 s; on the
    # measurement the derivative sees only the speed, which cannot jump.
    sc = Scenario.trial(3)
    g = (2.05, 10.0, 0.009)
    on_e = simulate(sc, g, record="substep")
    on_y = simulate(sc, g, preset=PlantConfig(name="dm", derivative_on="measurement"))
    k = 10000  # the substep at t = 1 s
    assert on_e.voltage_v[k] > 4000.0
    kick_free = on_y.voltage_v[k] - on_y.voltage_v[k - 1]
    # the jump is the proportional and integral part only: (Kp + Ki dt) * 500 rpm
    assert abs(kick_free) == pytest.approx((2.05 + 10.0 * 1e-4) * 500.0 / RPM, rel=0.05)
    # while the set-point is constant the two forms are the same law (Trial 1: one step at t = 0)
    a = simulate("trial1", g)
    b = simulate("trial1", g, preset=PlantConfig(name="dm", derivative_on="measurement"))
    np.testing.assert_allclose(a.omega_rpm, b.omega_rpm, rtol=1e-12, atol=1e-9)


def test_derivative_filter_step_response_is_first_order() -> None:
    # A unit ramp of the derivative's input gives a unit step of its slope; the filtered derivative then
    # follows the discrete first-order response 1 - a^k (a = tau / (tau + dt)), i.e. 1 - exp(-t / tau)
    # up to O(dt / tau).
    tau, dt = 1e-3, 1e-4
    plant = PlantConfig(name="f", derivative_filter_tau_s=tau)
    mb = MotorBatch(plant, 1)
    # measure D with Kp = Ki = 0 and a tiny Kd on a coasting motor whose error grows ~linearly
    mb.reset([Scenario(1000.0, 1000.0, 0.5, 0.01)])
    d = []
    for _ in range(40):
        mb.advance(np.array([[0.0, 0.0, 0.0]]), 1)
        d.append(mb.features()[0, 2])
    d = np.array(d)
    # reference: filter the backward difference of the same error sequence
    w = MotorBatch(PlantConfig(), 1)
    w.reset([Scenario(1000.0, 1000.0, 0.5, 0.01)])
    raw = []
    for _ in range(40):
        w.advance(np.array([[0.0, 0.0, 0.0]]), 1)
        raw.append(w.features()[0, 2])
    a = tau / (tau + dt)
    expect, prev = [], 0.0
    for r_k in raw:
        prev = a * prev + (1 - a) * r_k
        expect.append(prev)
    np.testing.assert_allclose(d, expect, rtol=1e-9, atol=1e-9)
    # for a constant raw derivative the response is exactly 1 - a^(k+1) of it
    c = 123.0
    resp = [(1 - a) * sum(a**j for j in range(k + 1)) * c for k in range(40)]
    np.testing.assert_allclose(resp, [c * (1 - a ** (k + 1)) for k in range(40)], rtol=1e-12)
    assert 1 - a**10 == pytest.approx(1 - np.exp(-10 * dt / tau), abs=0.05)


def test_encoder_quantises_the_measured_speed() -> None:
    # At a steady 1500 rpm, a 4096-count encoder counted every 1e-4 s reads multiples of
    # 60 / (4096 dt) = 146.5 rpm, whose mean over whole counts is the true speed.
    # (a bumpless start with a negligible Ki holds the motor at its steady voltage)
    plant = PlantConfig(name="enc", encoder_counts_per_rev=4096, bumpless_start=True)
    mb = MotorBatch(plant, 1)
    mb.reset([Scenario(1500.0, 1500.0, 0.0, 0.2)])
    ys = []
    for _ in range(2000):
        mb.advance(np.array([[0.0, 1e-9, 0.0]]), 1)
        ys.append(mb.measured_omega_rad_s[0] * RPM)
    step = 60.0 / (4096 * 1e-4)
    ys = np.array(ys)
    assert np.allclose(ys / step, np.round(ys / step), atol=1e-9)
    assert set(np.round(ys / step).astype(int)) <= {10, 11}  # 1500 / 146.5 = 10.24
    assert abs(mb.omega_rad_s[0] * RPM - 1500.0) < 1e-6
    # counts are whole, so the mean over 2000 samples is the true speed within 2 counts / 2000 samples
    assert np.mean(ys) == pytest.approx(1500.0, abs=2 * step / 2000)


def test_open_loop_and_energy_balance_against_solve_ivp() -> None:
    # Open loop: a constant 12 V from rest-at-1000-rpm (Kp=Ki=Kd=0 gives 0 V; use the reference to check
    # the ZOH motor under a load step with the kernel's zero-voltage coast-down too).
    sc = Scenario(2000.0, [[0.0, 0.0]], [[0.0, 0.1], [0.02, 0.4]], 0.05)
    r = simulate(sc, (0.0, 0.0, 0.0))
    w, _i, _v, _ = closed_loop(
        2000.0, 0.0, lambda t: 0.1 if t < 0.02 - 1e-12 else 0.4, (0, 0, 0), sc.n_substeps
    )
    np.testing.assert_allclose(r.omega_rpm, w, rtol=1e-8, atol=1e-6)
    # Energy: input = copper + viscous + load work + change of stored energy (reference, closed loop)
    p = MotorParams()
    sc2 = Scenario(500.0, 1500.0, 0.2, 0.1)
    r2 = simulate(sc2, (2.05, 10.0, 0.009))
    w2, i2, _, (e_in, e_r, e_b, e_l) = closed_loop(500.0, 1500.0, 0.2, (2.05, 10.0, 0.009), sc2.n_substeps)
    w0, i0 = 500.0 / RPM, (0.2 + p.b * 500.0 / RPM) / p.kt
    stored = 0.5 * p.la * (i2[-1] ** 2 - i0**2) + 0.5 * p.j * ((w2[-1] / RPM) ** 2 - w0**2)
    assert e_in == pytest.approx(e_r + e_b + e_l + stored, rel=1e-8)
    # the kernel's streamed electrical energy (sum of V i dt) agrees with the exact integral
    assert r2.metrics["energy_j"] == pytest.approx(e_in, rel=2e-2)


def test_forward_euler_would_be_unstable_where_zoh_is_not() -> None:
    # docs/model.md, "Exact zero-order-hold integration, and why": Kp <= 2.93 is the Euler limit
    # (Ki = Kd = 0), Kp <= 5.95 with the exact motor.
    p = MotorParams()
    a, b = continuous_matrices(p)
    dt = 1e-4
    ad, bd = discrete_matrices(p, dt)

    def radius(kp: float, euler: bool) -> float:
        A = np.eye(2) + a * dt if euler else ad
        B = b[:, 0] * dt if euler else bd[:, 0]
        # V_k = -kp w_k (+ constant): closed loop x+ = (A - B kp [0, 1]) x
        return float(max(abs(np.linalg.eigvals(A - np.outer(B, [0.0, kp])))))

    assert radius(2.8, euler=True) < 1.0 < radius(3.1, euler=True)
    assert radius(5.9, euler=False) < 1.0 < radius(6.0, euler=False)
    # and the kernel itself settles at Kp = 5.5 but diverges at Kp = 10 (no limit), with a finite penalty
    sc = Scenario(1000.0, 1100.0, 0.0, 0.5)
    ok = simulate(sc, (5.5, 0.0, 0.0), record="none")
    assert not ok.diverged and abs(ok.omega_rpm.size) == 0
    big = simulate(sc, (10.0, 0.0, 0.0))
    assert big.diverged and big.objective == DIVERGENCE_PENALTY
    assert (
        np.all(np.isfinite(big.omega_rpm)) and np.max(np.abs(big.omega_rpm)) < PlantConfig().omega_limit_rpm
    )


def test_the_stable_gain_box_holds_under_any_switching() -> None:
    """docs/model.md, "A box of stable gains": gains switched every 0.01 s between the corners of
    Kp in [0, 10], Ki in [0, 10], Kd in [1e-3, 0.05] never diverge; widen Kd either way and they do."""
    from dcmotor_env.actions import ActionMap
    from dcmotor_env.params import GainBounds

    scs = Scenario.heldout(48, 5)
    n = scs[0].grid(PRESETS["paper"])[0]
    corners = np.sign(np.random.default_rng(0).uniform(-1, 1, (len(scs), n, 3)))

    def diverged(low: tuple[float, ...], high: tuple[float, ...]) -> int:
        g = ActionMap(GainBounds(low, high)).to_gains(corners)
        r = simulate(scs, g, "paper", batch=True, record="none", stats="objective")
        return int(np.sum(np.asarray(r.objective) >= DIVERGENCE_PENALTY))

    assert diverged((0, 0, 1e-3), (10, 10, 0.05)) == 0
    assert diverged((0, 0, 1e-4), (10, 10, 0.05)) > 0  # Kp 10 needs some derivative
    assert diverged((0, 0, 1e-3), (10, 10, 0.055)) > 0  # above the derivative's limit (0.0527)


@pytest.mark.parametrize(
    "plant",
    [
        PRESETS["paper"],
        PlantConfig(name="filtered", derivative_filter_tau_s=1e-3, derivative_on="measurement"),
        # 2^44 counts per revolution: a quantum of 4e-9 rad/s, far below what is checked here
        PlantConfig(name="encoder", derivative_filter_tau_s=1e-3, encoder_counts_per_rev=2**44),
    ],
    ids=["paper", "filtered", "encoder"],
)
def test_closed_loop_matrix_is_the_kernels_pid_loop(plant: PlantConfig) -> None:
    """The linearised closed loop of constant gains against the kernel: by Cayley-Hamilton the kernel's
    speed satisfies the recurrence of the matrix's characteristic polynomial (times z - 1 for the constant
    set-point and load), to rounding (and the encoder's quantum), and 1 % more Kd or Kp breaks it. The
    Schur-Cohn test (``closed_loop_stable``) agrees with the eigenvalues on 20,000 gain sets, with Ki = 0
    (the integral is then out of the loop: its own pole at z = 1 does not count) and around the
    derivative's edge."""
    from dcmotor_env.plant import closed_loop_matrix, closed_loop_radius, closed_loop_stable

    sc = Scenario(1500.0, 1450.0, 0.3, 0.5)
    tried = 0
    for g in ([3.456, 10.0, 0.05243], [2.0, 10.0, 0.009], [1.0, 0.0, 0.01], [6.74, 7.57, 0.0446]):
        r = simulate(sc, tuple(g), plant)
        if r.diverged:
            continue
        w = r.omega_rpm[100:]

        def residual(gains: np.ndarray, w: np.ndarray = w) -> float:
            p = np.convolve(np.poly(closed_loop_matrix(plant, gains)), [1.0, -1.0])
            return float(np.abs(np.convolve(w, p, mode="valid")).max() / np.abs(np.diff(w)).max())

        gg = np.array(g)
        assert residual(gg) < 2e-8, g
        assert min(residual(gg * [1.0, 1.0, 1.01]), residual(gg * [1.01, 1.0, 1.0])) > 10 * residual(gg)
        tried += 1
    assert tried >= 2
    rng = np.random.default_rng(1)
    g = np.column_stack([rng.uniform(0, 10, 20000), rng.uniform(0, 10, 20000), rng.uniform(0, 0.5, 20000)])
    g[::2, 2] /= 8.0
    g[::7, 1] = 0.0
    rho = closed_loop_radius(plant, g)
    assert 0.1 < np.mean(rho < 1.0) < 0.9 and np.sum(np.abs(rho - 1.0) < 1e-4) > 10
    np.testing.assert_array_equal(closed_loop_stable(plant, g), rho < 1.0)
    # a negligible Ki (searches reach 1e-16 near Ki's lower bound) is judged as Ki = 0, not by rounding;
    # from KI_NEGLIGIBLE up the integral's pole is resolved and the two tests still agree
    g0 = g[::7]
    for ki in (1e-300, 1e-12, 1e-6):
        tiny = g0.copy()
        tiny[:, 1] = ki
        np.testing.assert_array_equal(closed_loop_stable(plant, tiny), closed_loop_stable(plant, g0))
        np.testing.assert_array_equal(closed_loop_radius(plant, tiny), closed_loop_radius(plant, g0))
    for ki in (2e-4, 1e-2):
        small = g0.copy()
        small[:, 1] = ki
        np.testing.assert_array_equal(
            closed_loop_stable(plant, small), closed_loop_radius(plant, small) < 1.0
        )


def test_an_unstable_loop_grows_by_its_radius_before_it_diverges() -> None:
    """The paper motor at (3.456, 10, 0.05243), just past the derivative's edge: radius 1.000235 per
    substep, so its ripple grows about 10x per second, and 1.5 s is not enough to reach the speed limit."""
    from dcmotor_env.plant import closed_loop_radius, closed_loop_stable

    g = np.array([3.456, 10.0, 0.05243])
    rho = float(closed_loop_radius(PRESETS["paper"], g))
    assert rho == pytest.approx(1.000235, abs=2e-6) and not closed_loop_stable(PRESETS["paper"], g)
    r = simulate(Scenario(1500.0, 1450.0, 0.3, 3.0), tuple(g))
    ripple = np.abs(np.diff(r.omega_rpm, 2))  # the growing pair has a period of 4 substeps
    assert not r.diverged
    assert ripple[20000:21000].max() / ripple[10000:11000].max() == pytest.approx(rho**10000, rel=0.05)
    assert not simulate(Scenario(1500.0, 1450.0, 0.3, 1.5), tuple(g)).diverged
