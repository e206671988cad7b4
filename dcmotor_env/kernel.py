"""The one simulation kernel: B motors under the discrete PID law, advanced K substeps of dt.

This is the only copy of the control law and of the motor loop in the package; the env, the vector env,
:func:`dcmotor_env.simulate`, the GA fitness and the benchmark all call :func:`advance` (through
``MotorBatch``). The plant is a seam: an object (``dcmotor_env.motor.DCMotor``, or another plant type of
``motor.plant_types()`` such as ``dcmotor_env.two_mass.TwoMassDrive``) with its per-motor coefficient
records, its drive options record, its columns of the state and the numba functions of its substep
(``kernel_parts``), which each compiled variant inlines; the compiled function takes the state, the
gains, the plant's two records, the law's record (``law_record``), the profiles and the outputs. This
module is the one reader of the state's layout (the read-outs at the end; the plant's columns through the
plant).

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
substep loop outside and the motor loops inside, so they vectorise (SIMD).
"""

from __future__ import annotations

import hashlib
import sys
import types
from pathlib import Path
from typing import Any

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
from dcmotor_env.motor import noise_samples, plant_types, speed_noise
from dcmotor_env.params import RPM_PER_RAD_S, PlantConfig

# numba keys its on-disk cache by this file's timestamp only: the metrics functions it inlines (and NACC)
# and the plant's substep could change under a stale cache. Their sources' digests go into each variant's
# name, so they cannot.
_METRICS_DIGEST = hashlib.sha256(Path(_metrics.__file__).read_bytes()).hexdigest()[:10]

# This module is the one reader of the kernel's state layout; everything else uses the read-outs below
# (``MotorBatch`` turns them into named properties).
# Float state per motor: the control law's columns, then the plant's (``plant.state_names``) from X_PLANT.
# X_SP and X_TL are the set-point [rad/s] and load in force from the current time on.
# The layout keeps (set-point, integral, derivative) adjacent: the PID features are one slice.
# X_EP is the derivative's previous input (e, or -y on the measurement); X_V the voltage applied over the
# last substep (at reset, the one holding the initial state); X_DIV 1 once the motor has diverged.
X_SP, X_INT, X_D, X_EP, X_V, X_DIV, X_TL = range(7)
X_PLANT = 7
# Integer state per motor: global substep index, current set-point and load profile positions.
K_STEP, K_SP, K_TL = range(3)
NK = 3

CHUNK = 64
NEVER = np.iinfo(np.int64).max // 4


#: Metrics levels: nothing, the eq.-21 terms only (what the GA needs), everything in ``metrics``.
STATS_NONE, STATS_OBJECTIVE, STATS_FULL = 0, 1, 2

#: The control law's settings (one record per batch; ``law_record``).
LAW_DTYPE = np.dtype(
    [
        ("dt", np.float64),
        ("inv_dt", np.float64),
        ("alpha", np.float64),  # the derivative filter's weight of the previous value
        ("one_m_alpha", np.float64),
        ("anti_windup", np.bool_),
        ("d_meas", np.bool_),  # the derivative acts on the measurement
        ("bumpless", np.bool_),
        ("ewm_c", np.float64),  # weight per sample of the windowed steady-state error (0: not kept)
    ]
)


def law_record(config: PlantConfig) -> np.ndarray:
    """(1,) ``LAW_DTYPE``: the discrete PID law of ``config``."""
    law = np.zeros(1, dtype=LAW_DTYPE)
    r = law[0]
    r["dt"] = config.dt_s
    r["inv_dt"] = 1.0 / config.dt_s
    r["alpha"] = config.derivative_alpha
    r["one_m_alpha"] = 1.0 - config.derivative_alpha
    r["anti_windup"] = config.anti_windup
    r["d_meas"] = config.derivative_on == "measurement"
    r["bumpless"] = config.bumpless_start
    r["ewm_c"] = config.dt_s / config.ess_window_s if config.ess_window_s > 0.0 else 0.0
    return law


def law_has_drive_features(law: np.ndarray) -> bool:
    """Whether the law needs the drive's form (derivative on the measurement, bumpless start)."""
    return bool(law[0]["d_meas"]) or bool(law[0]["bumpless"])


# The plant's kernel functions (``plant_type.kernel_parts(variant)``) as the compiled variant sees them:
# each variant's own globals bind these names (the placeholders here are for the linters only).
_p_options: Any = None
_p_alloc: Any = None
_p_load: Any = None
_p_store: Any = None
_p_set_load: Any = None
_p_speed: Any = None
_p_current: Any = None
_p_measured: Any = None
_p_actuate: Any = None
_p_saturated: Any = None
_p_step: Any = None


def _make_kernel(plant_type: Any, variant: str, level: int, parallel: bool):  # type: ignore[no-untyped-def]
    """Compile one variant of the kernel for ``plant_type`` (e.g. ``DCMotor``), whose
    ``kernel_parts(variant)`` are inlined into the motor loops. ``level`` and ``variant`` are compile-time
    constants, so code a variant does not need is not in the motor loops at all (even untaken, it would keep
    them from vectorising). Any variant but the plant's first (``"ideal"``) runs the law in the drive's
    form: the PID sees the plant's measurement, its derivative may act on it, bumpless start; its motor loop
    is split in three (law, plant substep, law commit) so that each is small enough to vectorise."""
    stats = level > STATS_NONE
    full = level == STATS_FULL
    drive = variant != plant_type.variants[0]
    parts = plant_type.kernel_parts(variant)

    def _advance_impl(
        x: np.ndarray,  # (B, X_PLANT + plant NS) float64, updated in place
        ks: np.ndarray,  # (B, NK) int64, updated in place
        gains: np.ndarray,  # (B, 3) Kp, Ki, Kd held over this call
        motors: np.ndarray,  # (B,) the plant's per-motor records
        plant_opts: np.ndarray,  # (1,) the plant's options record
        law_opts: np.ndarray,  # (1,) LAW_DTYPE
        sp_t: np.ndarray,  # (B, P) int64 substep where each set-point value starts; padded with NEVER
        sp_v: np.ndarray,  # (B, P) float64 set-point [rad/s]
        tl_t: np.ndarray,  # (B, Q) int64
        tl_v: np.ndarray,  # (B, Q) float64 load torque [N m]
        acc: np.ndarray,  # (B, P, NACC) metrics accumulators, or (B, 0, NACC) for none
        rec: np.ndarray,  # (3, B, R) recorded (w [rpm], i [A], V [V]), or (3, B, 0); all motors share k
        rec_every: int,
        n_sub: int,
    ) -> None:
        lw = law_opts[0]
        dt = lw.dt
        inv_dt = lw.inv_dt
        alpha = lw.alpha
        one_m_alpha = lw.one_m_alpha
        anti_windup = lw.anti_windup
        d_meas = lw.d_meas
        bumpless = lw.bumpless
        ewm_c = lw.ewm_c
        po = _p_options(plant_opts)  # (the plant's, injected below)
        n_b = x.shape[0]
        n_p = sp_t.shape[1]
        n_q = tl_t.shape[1]
        n_rec = rec.shape[2]
        record = n_rec > 0
        n_chunks = (n_b + CHUNK - 1) // CHUNK
        for c in nb.prange(n_chunks):
            b0 = c * CHUNK
            n_m = min(n_b, b0 + CHUNK) - b0
            # chunk-local structure of arrays: the motor loops below read and write these contiguously. The
            # law's are rows of one array of the chunk's fixed width (as the plant's), so that LLVM sees them
            # a constant distance apart and the loops need no runtime alias checks to vectorise.
            ch = _p_alloc(CHUNK)  # the plant's state and coefficients
            lf = np.empty((15, CHUNK))
            cint = lf[0]
            cep = lf[1]
            cd = lf[2]
            cv = lf[3]
            live = lf[4]  # 1.0 / 0.0: float flags vectorise better than bools
            kp = lf[5]
            ki = lf[6]
            kd = lf[7]
            sp = lf[8]
            tl = lf[9]
            # substeps from the segment start to this run's first sample; integers held exactly in floats,
            # so sample times do not depend on how a run is split into calls
            tbase = lf[10]
            kk0 = np.empty(CHUNK, dtype=np.int64)  # global substep of this run's first substep
            # the law's new values within a substep, before the plant says whether the motor is still live
            t_v = lf[11]
            t_int = lf[12]
            t_din = lf[13]
            t_dd = lf[14]
            la = np.empty((NACC, CHUNK))
            for m in range(n_m):
                b = b0 + m
                cint[m] = x[b, X_INT]
                cep[m] = x[b, X_EP]
                cd[m] = x[b, X_D]
                cv[m] = x[b, X_V]
                live[m] = 1.0 if x[b, X_DIV] == 0.0 else 0.0
                kp[m] = gains[b, 0]
                ki[m] = gains[b, 1]
                kd[m] = gains[b, 2]
                _p_load(ch, motors, x, b, m, X_PLANT)
                if stats:
                    p = ks[b, K_SP]
                    for r in range(NACC):
                        la[r, m] = acc[b, p, r]
            cw = _p_speed(ch)  # the true speed and the current, for the metrics and records
            ci = _p_current(ch)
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
                    _p_set_load(ch, motors, b, m, tl[m])
                    tbase[m] = float(k - sp_t[b, p] + 1)
                    kk0[m] = k
                    if drive and bumpless and k == 0 and ki[m] > 0.0:
                        # bumpless: the integral starts where Ki I holds the steady voltage (X_V at reset)
                        cint[m] = cv[m] / ki[m]
                if done >= n_sub:
                    break
                k_rec = ks[b0, K_STEP]
                for j in range(run):
                    # Branch-free bodies (selects only), so that the loops over motors vectorise.
                    if drive:
                        # the drive's law: the PID sees the speed through the plant's sensor (the motor
                        # does not), its derivative may act on the measurement, the drive caps V
                        for m in range(n_m):
                            y = _p_measured(ch, m)  # measured at t_k
                            e = sp[m] - y
                            din = -y if d_meas else e
                            dp = cep[m]  # at k = 0 this is din itself (set at reset): D_0 = 0
                            dd = alpha * cd[m] + one_m_alpha * (din - dp) * inv_dt
                            pd = kp[m] * e + kd[m] * dd
                            i_old = cint[m]
                            integ = i_old + e * dt
                            vu = pd + ki[m] * integ
                            v = _p_actuate(ch, m, vu, po)
                            frozen_i = anti_windup & _p_saturated(v, vu, po)
                            integ = i_old if frozen_i else integ
                            vu = pd + ki[m] * integ
                            t_v[m] = _p_actuate(ch, m, vu, po)
                            t_int[m] = integ
                            t_din[m] = din
                            t_dd[m] = dd
                        for m in range(n_m):
                            ok = _p_step(ch, m, t_v[m], live[m] > 0.0, kk0[m] + j + 1, po)
                            live[m] = 1.0 if ok else 0.0
                        for m in range(n_m):
                            # a branch, not selects of loaded values: LLVM turns those into a select of
                            # addresses, which keeps the loop from vectorising (this one uses masked stores)
                            if live[m] > 0.0:
                                cint[m] = t_int[m]
                                cep[m] = t_din[m]
                                cd[m] = t_dd[m]
                                cv[m] = t_v[m]
                    else:
                        for m in range(n_m):
                            e = sp[m] - _p_measured(ch, m)
                            i_old = cint[m]
                            dd = alpha * cd[m] + one_m_alpha * (e - cep[m]) * inv_dt
                            pd = kp[m] * e + kd[m] * dd
                            integ = i_old + e * dt
                            vu = pd + ki[m] * integ
                            v = _p_actuate(ch, m, vu, po)
                            frozen_i = anti_windup & _p_saturated(v, vu, po)
                            integ = i_old if frozen_i else integ
                            vu = pd + ki[m] * integ
                            v = _p_actuate(ch, m, vu, po)
                            ok = _p_step(ch, m, v, live[m] > 0.0, kk0[m] + j + 1, po)
                            cint[m] = integ if ok else i_old
                            cep[m] = e if ok else cep[m]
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
                x[b, X_INT] = cint[m]
                x[b, X_EP] = cep[m]
                x[b, X_D] = cd[m]
                x[b, X_V] = cv[m]
                x[b, X_DIV] = 1.0 - live[m]
                x[b, X_SP] = sp[m]
                x[b, X_TL] = tl[m]
                _p_store(ch, x, b, m, X_PLANT)
                if stats:
                    p = ks[b, K_SP]
                    for r in range(NACC):
                        acc[b, p, r] = la[r, m]

    # Each variant gets its own name: numba's on-disk cache is keyed by the function's qualified name and
    # source line, so variants sharing one name would load each other's machine code.
    # the plant's digest: of each module whose numba code it inlines (``plant_type.sources``)
    plant_digest = "_".join(
        hashlib.sha256(Path(sys.modules[m].__file__).read_bytes()).hexdigest()[:10]  # type: ignore[arg-type]
        for m in plant_type.sources
    )
    name = (
        f"advance_{plant_type.kind.replace('-', '_')}_{variant}_level{level}"
        f"_{'parallel' if parallel else 'serial'}_{plant_digest}_{_METRICS_DIGEST}"
    )
    # the plant's functions are globals of this variant only (not closure cells: numba's cache index would
    # pickle them)
    glb = dict(_advance_impl.__globals__)
    glb.update({f"_p_{k}": f for k, f in vars(parts).items()})
    impl = types.FunctionType(
        _advance_impl.__code__.replace(co_name=name, co_qualname=name),
        glb,
        name,
        None,
        _advance_impl.__closure__,
    )
    impl.__qualname__ = name
    return nb.njit(cache=True, error_model="numpy", parallel=parallel)(impl)


#: Compiled on first use (numba compiles a variant on its first call and caches it on disk).
_KERNELS = {
    (pt.kind, vr, lv, par): _make_kernel(pt, vr, lv, par)
    for pt in plant_types()
    for vr in pt.variants
    for lv in (0, 1, 2)
    for par in (False, True)
}
PARALLEL_MIN_MOTORS = 2 * CHUNK


def select(plant: Any, law: np.ndarray, level: int, n: int) -> Any:
    """The compiled variant that ``advance`` runs for ``n`` motors of ``plant`` under ``law`` at metrics
    ``level`` (``STATS_NONE`` when the accumulators are empty); a batch may look it up once."""
    variant = plant.variant(law_has_drive_features(law))
    return _KERNELS[(plant.kind, variant, level, n >= PARALLEL_MIN_MOTORS)]


def advance(
    plant: Any,
    law: np.ndarray,
    x: np.ndarray,
    ks: np.ndarray,
    gains: np.ndarray,
    sp_t: np.ndarray,
    sp_v: np.ndarray,
    tl_t: np.ndarray,
    tl_v: np.ndarray,
    acc: np.ndarray,
    rec: np.ndarray,
    rec_every: int,
    n_sub: int,
    level: int = STATS_FULL,
    kernel: Any = None,
) -> None:
    """Advance every motor of ``plant`` (e.g. a ``DCMotor``) ``n_sub`` substeps in place under the PID law
    ``law`` (``law_record``); see the module docstring for the arrays. ``kernel``: ``select``'s answer for
    these arguments, if the caller keeps it.

    Recording (``rec`` with R > 0) requires all motors to be at the same substep.
    """
    if rec.shape[2] > 0 and x.shape[0] > 1 and np.any(ks[:, K_STEP] != ks[0, K_STEP]):
        raise ValueError("recording needs every motor of the batch at the same substep")
    if kernel is None:
        kernel = select(plant, law, level if acc.shape[1] > 0 else STATS_NONE, x.shape[0])
    kernel(x, ks, gains, plant.motors, plant.drive, law, sp_t, sp_v, tl_t, tl_v, acc, rec, rec_every, n_sub)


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


def state_width(plant: Any) -> int:
    """Float state columns per motor of ``plant``'s kernel state."""
    return X_PLANT + len(plant.state_names)


def initial_state(
    plant: Any,
    ids: np.ndarray,
    omega0_rad_s: np.ndarray,
    load0_nm: np.ndarray,
    sp0_rad_s: np.ndarray,
    d_meas: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Float and int state of motors ``ids`` of ``plant`` in steady state at omega0 under the initial load;
    PID at rest.

    The integral starts at 0 (bumpless: the kernel sets it on the first substep, from the holding voltage
    ``X_V`` and the first Ki) and the first derivative sample is 0 (no kick: the derivative's previous input
    is its first one). The plant's state is its steady state (``plant.initial_state``).
    """
    n = omega0_rad_s.shape[0]
    x = np.zeros((n, state_width(plant)))
    x[:, X_SP] = sp0_rad_s
    x[:, X_TL] = load0_nm
    x[:, X_V] = plant.initial_state(ids, omega0_rad_s, load0_nm, x[:, X_PLANT:])
    y = plant.measured_speed_rad_s(x[:, X_PLANT:])
    x[:, X_EP] = -y if d_meas else sp0_rad_s - y
    ks = np.zeros((n, NK), dtype=np.int64)
    return x, ks


def init_accumulators(
    acc: np.ndarray, sp_v: np.ndarray, omega0_rad_s: np.ndarray, ewm_c: float = 0.0
) -> None:
    """Begin segment 0 of every motor's accumulators (the step from omega0 to the first set-point)."""
    _init_acc(acc, sp_v, omega0_rad_s * RPM_PER_RAD_S, float(ewm_c))


# -- read-outs of the state (the layout is this module's) ----------------------------------------------
def plant_state(x: np.ndarray) -> np.ndarray:
    """The plant's columns of state rows ``x`` (a view; read with the plant's accessors)."""
    return x[:, X_PLANT:]


def setpoint(x: np.ndarray) -> np.ndarray:
    """Set-point in force from the current time on [rad/s]."""
    return x[:, X_SP]


def load(x: np.ndarray) -> np.ndarray:
    """Load torque in force [N m]."""
    return x[:, X_TL]


def voltage(x: np.ndarray) -> np.ndarray:
    """Voltage applied over the last substep [V]."""
    return x[:, X_V]


def diverged(x: np.ndarray) -> np.ndarray:
    return x[:, X_DIV] != 0.0


def row_values(x: np.ndarray, b: int, plant: Any) -> dict[str, float]:
    """Motor ``b``'s quantities as Python floats: ``setpoint`` [rad/s], ``load`` [N m], ``voltage`` [V]
    and the plant's (``plant.row_values``: e.g. ``speed``, ``measured_speed``, ``current``)."""
    r = x[b].tolist()
    return {"setpoint": r[X_SP], "load": r[X_TL], "voltage": r[X_V], **plant.row_values(r[X_PLANT:])}


def pid_state(x: np.ndarray) -> np.ndarray:
    """(n, 3) copy of (set-point [rad/s], the PID integral [rad], the PID derivative [rad/s^2])."""
    return x[:, X_SP : X_D + 1].copy()


def step_index(ks: np.ndarray) -> np.ndarray:
    """Global substep index of each motor."""
    return ks[:, K_STEP]


def segment_index(ks: np.ndarray) -> np.ndarray:
    """Index of the set-point segment each motor is in."""
    return ks[:, K_SP]


__all__ = [
    "NEVER",
    "NK",
    "advance",
    "diverged",
    "init_accumulators",
    "initial_state",
    "law_record",
    "noise_samples",
    "speed_noise",
    "state_width",
]
