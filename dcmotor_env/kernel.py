"""The one simulation kernel: B motors under the discrete PID law, advanced K substeps of dt.

This is the only copy of the plant and the control law in the package; the env, the vector env,
:func:`dcmotor_env.simulate`, the GA fitness and the benchmark all call :func:`advance`.

Per substep k (docs/model.md, "The discrete PID law as implemented"), with e in rad/s::

    y_k = w_k, or the encoder's count difference over the last substep, plus sensor noise
    e_k = sp(t_k) - y_k
    I_k = I_{k-1} + e_k dt                      (kept at I_{k-1} while the unclipped V is past the limit,
                                                 with anti-windup; I_{-1} = 0, or V_ss / Ki bumpless)
    D_k = a D_{k-1} + (1 - a) (d_k - d_{k-1}) / dt   (d = e, or -y on the measurement; D_0 = 0)
    V_k = clip(Kp e_k + Ki I_k + Kd D_k, current limit, then -Vmax, Vmax)
    x_{k+1} = Ad x_k + Bd (V_k, T_L(t_k))       (exact zero-order hold, with the shaft angle)

Set-point and load are piecewise-constant profiles given as (substep index, value) event lists per motor.
Each set-point segment gets its own metrics accumulator row (``dcmotor_env.metrics``), so metrics are
streamed in O(1) memory per motor and segment. Motors are processed in chunks: threads across chunks, the
substep loop outside and the motor loop inside, so the motor loop vectorises (SIMD).
"""

from __future__ import annotations

import hashlib
import math
import types
from pathlib import Path

import numba as nb
import numpy as np

from dcmotor_env import metrics as _metrics
from dcmotor_env.metrics import (
    A_DIV,
    A_WIN,
    NACC,
    acc_begin,
    acc_events,
    acc_objective,
    acc_peak,
    acc_rise_settle,
    acc_sums,
    acc_window,
)
from dcmotor_env.params import RPM_PER_RAD_S

# numba keys its on-disk cache by this file's timestamp only: the metrics functions it inlines (and NACC)
# could change under a stale cache. Their source's digest goes into each variant's name, so they cannot.
_METRICS_DIGEST = hashlib.sha256(Path(_metrics.__file__).read_bytes()).hexdigest()[:10]

# Float state per motor.
# X_SP and X_TL are the set-point [rad/s] and load in force from the current time on.
# The layout keeps (set-point, integral, derivative) adjacent: the PID features are one slice.
# X_EP is the derivative's previous input (e, or -y on the measurement); X_TH the shaft angle [rad], X_Q
# the encoder count at the previous substep, X_Y the speed the PID measured at the last substep [rad/s].
X_I, X_W, X_SP, X_INT, X_D, X_EP, X_V, X_DIV, X_TL, X_TH, X_Q, X_Y = range(12)
NX = 12
# Integer state per motor: global substep index, current set-point and load profile positions.
K_STEP, K_SP, K_TL = range(3)
NK = 3

CHUNK = 64
NEVER = np.iinfo(np.int64).max // 4


#: Metrics levels: nothing, the eq.-21 terms only (what the GA needs), everything in ``metrics``.
STATS_NONE, STATS_OBJECTIVE, STATS_FULL = 0, 1, 2


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


@nb.njit(cache=True, inline="always")
def _uniform(key: np.uint64, counter: np.uint64) -> float:
    """A uniform in [0, 1) from (key, counter) by splitmix64: counter-based, so the noise of substep k does
    not depend on how a run is split into calls or grouped into batches."""
    z = key + counter * _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@nb.njit(cache=True, inline="always")
def speed_noise(key: np.uint64, k: np.int64) -> float:
    """Standard normal sample for substep ``k`` of the motor with noise ``key`` (Box-Muller)."""
    c = np.uint64(k) * np.uint64(2)
    u1 = 1.0 - _uniform(key, c)
    u2 = _uniform(key, c + np.uint64(1))
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


def _make_kernel(level: int, parallel: bool, drive: bool = False, noisy: bool = False):  # type: ignore[no-untyped-def]
    """Compile one variant. ``level``, ``drive`` (current limit, derivative on the measurement, bumpless
    start, encoder) and ``noisy`` (sensor noise; implies ``drive``) are compile-time constants, so code a
    variant does not need is not in the motor loops at all (even untaken, it would keep them from
    vectorising)."""
    stats = level > STATS_NONE
    full = level == STATS_FULL
    drive = drive or noisy

    def _advance_impl(
        x: np.ndarray,  # (B, NX) float64, updated in place
        ks: np.ndarray,  # (B, NK) int64, updated in place
        coef: np.ndarray,  # (B, 12) ZOH coefficients (plant.COEF_NAMES)
        gains: np.ndarray,  # (B, 3) Kp, Ki, Kd held over this call
        sp_t: np.ndarray,  # (B, P) int64 substep where each set-point value starts; padded with NEVER
        sp_v: np.ndarray,  # (B, P) float64 set-point [rad/s]
        tl_t: np.ndarray,  # (B, Q) int64
        tl_v: np.ndarray,  # (B, Q) float64 load torque [N m]
        acc: np.ndarray,  # (B, P, NACC) metrics accumulators, or (B, 0, NACC) for none
        rec: np.ndarray,  # (3, B, R) recorded (w [rpm], i [A], V [V]), or (3, B, 0); all motors share k
        rec_every: int,
        n_sub: int,
        dt: float,
        vmax: float,
        anti_windup: bool,
        alpha: float,
        w_lim: float,
        noise_std: np.ndarray,  # (B,) speed-sensor noise [rad/s] (used by the noisy variant)
        noise_key: np.ndarray,  # (B,) uint64 noise keys
        imax: float,  # current limit [A] (inf: none); drive variants
        d_meas: bool,  # derivative on the measurement
        bumpless: bool,
        counts_per_rad: float,  # encoder counts per radian (0: the PID measures the true speed)
        ewm_c: float,  # weight per sample of the windowed steady-state error (0: not kept)
    ) -> None:
        n_b = x.shape[0]
        n_p = sp_t.shape[1]
        n_q = tl_t.shape[1]
        n_rec = rec.shape[2]
        record = n_rec > 0
        inv_dt = 1.0 / dt
        one_m_alpha = 1.0 - alpha
        enc = counts_per_rad > 0.0
        w_per_count = 1.0 / (counts_per_rad * dt) if enc else 0.0
        n_chunks = (n_b + CHUNK - 1) // CHUNK
        for c in nb.prange(n_chunks):
            b0 = c * CHUNK
            n_m = min(n_b, b0 + CHUNK) - b0
            # chunk-local structure of arrays: the motor loop below reads and writes these contiguously
            ci = np.empty(n_m)
            cw = np.empty(n_m)
            cint = np.empty(n_m)
            cep = np.empty(n_m)
            cd = np.empty(n_m)
            cv = np.empty(n_m)
            live = np.empty(n_m)  # 1.0 / 0.0: float flags vectorise better than bools
            kp = np.empty(n_m)
            ki = np.empty(n_m)
            kd = np.empty(n_m)
            sp = np.empty(n_m)
            tl = np.empty(n_m)
            a11 = np.empty(n_m)
            a12 = np.empty(n_m)
            a21 = np.empty(n_m)
            a22 = np.empty(n_m)
            bv1 = np.empty(n_m)
            bv2 = np.empty(n_m)
            f1 = np.empty(n_m)  # bt1 * T_L, constant between events
            f2 = np.empty(n_m)
            # substeps from the segment start to this run's first sample; integers held exactly in floats,
            # so sample times do not depend on how a run is split into calls
            tbase = np.empty(n_m)
            kk0 = np.empty(n_m, dtype=np.int64)  # global substep of this run's first substep
            nstd = np.empty(n_m)
            nkey = np.empty(n_m, dtype=np.uint64)
            cth = np.empty(n_m)
            cq = np.empty(n_m)
            cy = np.empty(n_m)
            t_i = np.empty(n_m)
            t_w = np.empty(n_m)
            t_v = np.empty(n_m)
            f3 = np.empty(n_m)
            inv_bv1 = np.empty(n_m)
            la = np.empty((NACC, n_m))
            for m in range(n_m):
                b = b0 + m
                ci[m] = x[b, X_I]
                cw[m] = x[b, X_W]
                cint[m] = x[b, X_INT]
                cep[m] = x[b, X_EP]
                cd[m] = x[b, X_D]
                cv[m] = x[b, X_V]
                live[m] = 1.0 if x[b, X_DIV] == 0.0 else 0.0
                kp[m] = gains[b, 0]
                ki[m] = gains[b, 1]
                kd[m] = gains[b, 2]
                a11[m] = coef[b, 0]
                a12[m] = coef[b, 1]
                a21[m] = coef[b, 2]
                a22[m] = coef[b, 3]
                bv1[m] = coef[b, 4]
                bv2[m] = coef[b, 5]
                cy[m] = x[b, X_Y]
                if drive:
                    cth[m] = x[b, X_TH]
                    cq[m] = x[b, X_Q]
                    t_i[m] = coef[b, 8]
                    t_w[m] = coef[b, 9]
                    t_v[m] = coef[b, 10]
                    inv_bv1[m] = 1.0 / coef[b, 4]
                if stats:
                    p = ks[b, K_SP]
                    for r in range(NACC):
                        la[r, m] = acc[b, p, r]
            done = 0
            while True:
                # Events: advance profile pointers (a new set-point begins a metrics segment from the speed it
                # inherits); cut the run at the chunk's next event.
                run = n_sub - done
                for m in range(n_m):
                    b = b0 + m
                    k = ks[b, K_STEP]
                    p = ks[b, K_SP]
                    while p + 1 < n_p and sp_t[b, p + 1] <= k:
                        if stats:
                            for r in range(NACC):
                                acc[b, p, r] = la[r, m]
                        p += 1
                        if stats:
                            acc_begin(la, m, sp_v[b, p] * RPM_PER_RAD_S, cw[m] * RPM_PER_RAD_S, k * dt)
                            la[A_DIV, m] = 1.0 - live[m]  # divergence carries over
                            la[A_WIN, m] = ewm_c
                    ks[b, K_SP] = p
                    if p + 1 < n_p:
                        run = min(run, sp_t[b, p + 1] - k)
                    q = ks[b, K_TL]
                    while q + 1 < n_q and tl_t[b, q + 1] <= k:
                        q += 1
                    ks[b, K_TL] = q
                    if q + 1 < n_q:
                        run = min(run, tl_t[b, q + 1] - k)
                    sp[m] = sp_v[b, p]
                    tl[m] = tl_v[b, q]
                    f1[m] = coef[b, 6] * tl[m]
                    f2[m] = coef[b, 7] * tl[m]
                    if drive:
                        f3[m] = coef[b, 11] * tl[m]
                    tbase[m] = float(k - sp_t[b, p] + 1)
                    kk0[m] = k
                    if noisy:
                        nstd[m] = noise_std[b]
                        nkey[m] = noise_key[b]
                    if drive and bumpless and k == 0 and ki[m] > 0.0:
                        # bumpless: the integral starts where Ki I holds the steady voltage (X_V at reset)
                        cint[m] = cv[m] / ki[m]
                if done >= n_sub:
                    break
                k_rec = ks[b0, K_STEP]
                for j in range(run):
                    # Branch-free body (selects only), so that the loop over motors vectorises.
                    for m in range(n_m):
                        w = cw[m]
                        cur = ci[m]
                        i_old = cint[m]
                        if drive:
                            # the drive's law: the PID sees the speed through its sensor (the motor does
                            # not), its derivative may act on the measurement, the current regulator caps V
                            y = cy[m]  # measured at t_k (by the previous substep, or at reset)
                            e = sp[m] - y
                            din = -y if d_meas else e
                            dp = cep[m]  # at k = 0 this is din itself (set at reset): D_0 = 0
                            dd = alpha * cd[m] + one_m_alpha * (din - dp) * inv_dt
                            pd = kp[m] * e + kd[m] * dd
                            integ = i_old + e * dt
                            vu = pd + ki[m] * integ
                            # the voltages that put i at +-imax at the end of this substep
                            base = a11[m] * cur + a12[m] * w + f1[m]
                            v_lo = (-imax - base) * inv_bv1[m]
                            v_hi = (imax - base) * inv_bv1[m]
                            v = min(max(min(max(vu, v_lo), v_hi), -vmax), vmax)
                            frozen_i = anti_windup & (v != vu)
                            integ = i_old if frozen_i else integ
                            vu = pd + ki[m] * integ
                            v = min(max(min(max(vu, v_lo), v_hi), -vmax), vmax)
                            th_n = cth[m] + t_i[m] * cur + t_w[m] * w + t_v[m] * v + f3[m]
                        else:
                            e = sp[m] - w
                            din = e
                            dd = alpha * cd[m] + one_m_alpha * (e - cep[m]) * inv_dt
                            pd = kp[m] * e + kd[m] * dd
                            integ = i_old + e * dt
                            vu = pd + ki[m] * integ
                            frozen_i = anti_windup & (abs(vu) > vmax)
                            integ = i_old if frozen_i else integ
                            vu = pd + ki[m] * integ
                            v = min(max(vu, -vmax), vmax)
                        i_n = a11[m] * cur + a12[m] * w + bv1[m] * v + f1[m]
                        w_n = a21[m] * cur + a22[m] * w + bv2[m] * v + f2[m]
                        # a non-finite value fails these comparisons too
                        ok = (live[m] > 0.0) & (abs(w_n) < w_lim) & (abs(i_n) < 1e12)
                        if drive:
                            # the measurement at t_{k+1}: counts over this substep, plus noise
                            qn = np.floor(th_n * counts_per_rad)
                            y_n = (qn - cq[m]) * w_per_count if enc else w_n
                            if noisy:
                                y_n = y_n + nstd[m] * speed_noise(nkey[m], kk0[m] + j + 1)
                            cth[m] = th_n if ok else cth[m]
                            cq[m] = qn if ok else cq[m]
                            cy[m] = y_n if ok else cy[m]
                        else:
                            cy[m] = w_n if ok else w
                        ci[m] = i_n if ok else cur
                        cw[m] = w_n if ok else w
                        cint[m] = integ if ok else i_old
                        cep[m] = din if ok else cep[m]
                        cd[m] = dd if ok else cd[m]
                        cv[m] = v if ok else cv[m]
                        live[m] = 1.0 if ok else 0.0
                    if stats:
                        # metrics of the new sample, read back from the state (a frozen motor's row is left
                        # unchanged, so its stale state is never used)
                        fj = float(j)
                        if not full:
                            for m in range(n_m):
                                acc_objective(la, m, (tbase[m] + fj) * dt, cw[m] * RPM_PER_RAD_S, live[m])
                        if full:
                            for m in range(n_m):
                                acc_rise_settle(la, m, (tbase[m] + fj) * dt, cw[m] * RPM_PER_RAD_S, live[m])
                            for m in range(n_m):
                                acc_peak(la, m, (tbase[m] + fj) * dt, cw[m] * RPM_PER_RAD_S, live[m])
                            for m in range(n_m):
                                acc_events(la, m, (tbase[m] + fj) * dt, cw[m] * RPM_PER_RAD_S, live[m])
                            for m in range(n_m):
                                acc_sums(
                                    la,
                                    m,
                                    (tbase[m] + fj) * dt,
                                    dt,
                                    cw[m] * RPM_PER_RAD_S,
                                    cv[m],
                                    ci[m],
                                    live[m],
                                )
                        if ewm_c > 0.0:
                            for m in range(n_m):
                                acc_window(la, m, cw[m] * RPM_PER_RAD_S, live[m])
                        for m in range(n_m):
                            la[A_DIV, m] = 1.0 - live[m]
                    if record:
                        kg = k_rec + j + 1
                        if kg % rec_every == 0:
                            idx = kg // rec_every - 1
                            if idx < n_rec:
                                for m in range(n_m):
                                    rec[0, b0 + m, idx] = cw[m] * RPM_PER_RAD_S
                                    rec[1, b0 + m, idx] = ci[m]
                                    rec[2, b0 + m, idx] = cv[m]
                done += run
                for m in range(n_m):
                    ks[b0 + m, K_STEP] += run
            for m in range(n_m):
                b = b0 + m
                x[b, X_I] = ci[m]
                x[b, X_W] = cw[m]
                x[b, X_INT] = cint[m]
                x[b, X_EP] = cep[m]
                x[b, X_D] = cd[m]
                x[b, X_V] = cv[m]
                x[b, X_DIV] = 1.0 - live[m]
                x[b, X_SP] = sp[m]
                x[b, X_TL] = tl[m]
                x[b, X_Y] = cy[m]
                if drive:
                    x[b, X_TH] = cth[m]
                    x[b, X_Q] = cq[m]
                if stats:
                    p = ks[b, K_SP]
                    for r in range(NACC):
                        acc[b, p, r] = la[r, m]

    # Each variant gets its own name: numba's on-disk cache is keyed by the function's qualified name and
    # source line, so variants sharing one name would load each other's machine code.
    variant = "_noisy" if noisy else "_drive" if drive else ""
    name = f"advance_level{level}_{'parallel' if parallel else 'serial'}{variant}_{_METRICS_DIGEST}"
    impl = types.FunctionType(
        _advance_impl.__code__.replace(co_name=name, co_qualname=name),
        _advance_impl.__globals__,
        name,
        None,
        _advance_impl.__closure__,
    )
    impl.__qualname__ = name
    return nb.njit(cache=True, error_model="numpy", parallel=parallel)(impl)


_KERNELS = {
    (lv, par, dr, nz): _make_kernel(lv, par, dr, nz)
    for lv in (0, 1, 2)
    for par in (False, True)
    for dr, nz in ((False, False), (True, False), (True, True))
}
PARALLEL_MIN_MOTORS = 2 * CHUNK
_NO_NOISE = (np.zeros(4096), np.zeros(4096, dtype=np.uint64))


def advance(
    x: np.ndarray,
    ks: np.ndarray,
    coef: np.ndarray,
    gains: np.ndarray,
    sp_t: np.ndarray,
    sp_v: np.ndarray,
    tl_t: np.ndarray,
    tl_v: np.ndarray,
    acc: np.ndarray,
    rec: np.ndarray,
    rec_every: int,
    n_sub: int,
    dt: float,
    vmax: float,
    anti_windup: bool,
    alpha: float,
    w_lim: float,
    level: int = STATS_FULL,
    noise_std: np.ndarray | None = None,
    noise_key: np.ndarray | None = None,
    imax: float = math.inf,
    d_meas: bool = False,
    bumpless: bool = False,
    counts_per_rad: float = 0.0,
    ewm_c: float = 0.0,
) -> None:
    """Advance every motor ``n_sub`` substeps in place (see the module docstring for the arrays).

    Recording (``rec`` with R > 0) requires all motors to be at the same substep. ``imax``, ``d_meas``,
    ``bumpless`` and ``counts_per_rad`` are ``PlantConfig``'s drive features, ``ewm_c`` = dt / ess_window_s
    (0: off) its windowed steady-state error (``MotorBatch`` passes them).
    """
    if rec.shape[2] > 0 and x.shape[0] > 1 and np.any(ks[:, K_STEP] != ks[0, K_STEP]):
        raise ValueError("recording needs every motor of the batch at the same substep")
    noisy = noise_std is not None and bool(np.any(noise_std > 0.0))
    if noise_std is None or noise_key is None:
        noise_std, noise_key = _NO_NOISE[0][: x.shape[0]], _NO_NOISE[1][: x.shape[0]]
        if noise_std.shape[0] < x.shape[0]:
            noise_std, noise_key = np.zeros(x.shape[0]), np.zeros(x.shape[0], dtype=np.uint64)
    drive = noisy or math.isfinite(imax) or d_meas or bumpless or counts_per_rad > 0.0
    key = (level if acc.shape[1] > 0 else STATS_NONE, x.shape[0] >= PARALLEL_MIN_MOTORS, drive, noisy)
    fn = _KERNELS[key]
    fn(
        x,
        ks,
        coef,
        gains,
        sp_t,
        sp_v,
        tl_t,
        tl_v,
        acc,
        rec,
        rec_every,
        n_sub,
        dt,
        vmax,
        anti_windup,
        alpha,
        w_lim,
        noise_std,
        noise_key,
        float(imax),
        bool(d_meas),
        bool(bumpless),
        float(counts_per_rad),
        float(ewm_c),
    )


@nb.njit(cache=True)
def noise_samples(key: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Standard normal samples of substeps ``k`` for motors with noise keys ``key`` (the kernel's noise)."""
    out = np.empty(key.shape[0])
    for b in range(key.shape[0]):
        out[b] = speed_noise(key[b], k[b])
    return out


@nb.njit(cache=False)  # not cached: it inlines metrics.acc_begin (see _METRICS_DIGEST); compiles in < 1 s
def _init_acc(acc: np.ndarray, sp_v: np.ndarray, w_rpm: np.ndarray, ewm_c: float) -> None:
    tmp = np.zeros((NACC, 1))
    for b in range(acc.shape[0]):
        acc_begin(tmp, 0, sp_v[b, 0] * RPM_PER_RAD_S, w_rpm[b], 0.0)
        tmp[A_WIN, 0] = ewm_c
        for r in range(NACC):
            acc[b, 0, r] = tmp[r, 0]
        for p in range(1, acc.shape[1]):
            for r in range(NACC):
                acc[b, p, r] = 0.0


def initial_state(
    omega0_rad_s: np.ndarray,
    load0_nm: np.ndarray,
    sp0_rad_s: np.ndarray,
    kt: np.ndarray,
    b: np.ndarray,
    ra: np.ndarray | float = 0.0,
    ke: np.ndarray | float = 0.0,
    counts_per_rad: float = 0.0,
    dt: float = 1e-4,
    noise0_rad_s: np.ndarray | float = 0.0,
    d_meas: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Float and int state of motors in steady state at omega0 under the initial load; PID at rest.

    The integral starts at 0 (bumpless: the kernel sets it on the first substep, from the holding voltage
    ``X_V`` = Ra i0 + Ke omega0 and the first Ki) and the first derivative sample is 0 (no kick: the
    derivative's previous input is its first one). The shaft angle and its count start at 0;
    ``noise0_rad_s`` is the sensor noise of the measurement at t = 0 (the kernel draws the later ones).
    """
    n = omega0_rad_s.shape[0]
    x = np.zeros((n, NX))
    x[:, X_I] = (load0_nm + b * omega0_rad_s) / kt
    x[:, X_W] = omega0_rad_s
    x[:, X_SP] = sp0_rad_s
    x[:, X_TL] = load0_nm
    x[:, X_V] = ra * x[:, X_I] + ke * omega0_rad_s
    # the measurement at t = 0: the true speed, or the counts of the substep before (the angle is 0 now)
    prev = np.floor(-omega0_rad_s * dt * counts_per_rad)
    x[:, X_Y] = (-prev / (counts_per_rad * dt) if counts_per_rad > 0 else omega0_rad_s) + noise0_rad_s
    x[:, X_EP] = -x[:, X_Y] if d_meas else sp0_rad_s - x[:, X_Y]
    ks = np.zeros((n, NK), dtype=np.int64)
    return x, ks


def init_accumulators(
    acc: np.ndarray, sp_v: np.ndarray, omega0_rad_s: np.ndarray, ewm_c: float = 0.0
) -> None:
    """Begin segment 0 of every motor's accumulators (the step from omega0 to the first set-point)."""
    _init_acc(acc, sp_v, omega0_rad_s * RPM_PER_RAD_S, float(ewm_c))


def diverged(x: np.ndarray) -> np.ndarray:
    return x[:, X_DIV] != 0.0


__all__ = ["NEVER", "NK", "NX", "advance", "diverged", "init_accumulators", "initial_state"]
