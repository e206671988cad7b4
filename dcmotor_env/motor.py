"""The DC motor as a plant of the kernel: its coefficients, its state layout, its substep.

A plant is one object (:class:`DCMotor`) that the kernel (``dcmotor_env.kernel``) is specialised on. It owns

* the per-motor coefficient records (``MOTOR_DTYPE``: the exact zero-order-hold coefficients by name, the
  motor constants and the speed sensor's noise) and one record of the drive's options (``DRIVE_DTYPE``);
* its slice of the kernel's state (``STATE_NAMES``: armature current, speed, shaft angle, encoder count,
  measured speed), with the steady state a run starts from and named read-outs (``speed_rad_s``,
  ``current_a``, ``measured_speed_rad_s``, ``load_estimate_nm``); nothing outside this module indexes it;
* the numba functions of one substep (:func:`kernel_parts`), which the kernel inlines into its motor loops:
  the drive's voltage (supply and current limits), the exact ZOH step with the shaft angle, the encoder and
  sensor noise, and the divergence test.

A second plant type is another module with the same interface (``make_plant`` picks it from the config);
the kernel, ``MotorBatch``, the envs and the controllers read the plant through it only.
"""

from __future__ import annotations

import math
from collections import namedtuple
from collections.abc import Sequence
from types import SimpleNamespace

import numba as nb
import numpy as np

from dcmotor_env.params import RAD_S_PER_RPM, MotorParams, PlantConfig
from dcmotor_env.plant import COEF_NAMES, zoh_coefficients

#: One motor's record: the ZOH coefficients (``plant.COEF_NAMES``), its constants, its sensor noise.
MOTOR_DTYPE = np.dtype(
    [(n, np.float64) for n in COEF_NAMES]
    + [("kt", np.float64), ("b", np.float64), ("ra", np.float64), ("ke", np.float64)]
    + [("noise_std", np.float64), ("noise_key", np.uint64)]
)
#: The drive around the motors (one record per batch): supply and current limits, encoder, divergence.
DRIVE_DTYPE = np.dtype(
    [
        ("vmax", np.float64),  # supply limit [V] (inf: none)
        ("imax", np.float64),  # current limit [A] (inf: none)
        ("counts_per_rad", np.float64),  # encoder counts per radian (0: the PID measures the true speed)
        ("w_per_count", np.float64),  # 1 / (counts_per_rad dt), 0 without an encoder
        ("w_lim", np.float64),  # |w| at or beyond this [rad/s] (or a non-finite state) is divergence
    ]
)

#: The plant's columns of the kernel state, in order (the kernel places them after the control law's).
STATE_NAMES = ("current", "speed", "angle", "count", "measured_speed")
S_I, S_W, S_TH, S_Q, S_Y = range(len(STATE_NAMES))
NS = len(STATE_NAMES)

#: Kernel variants of this plant: the ideal amplifier (the paper), the drive (limits, encoder, and any of
#: the control law's drive features), the drive with sensor noise.
VARIANTS = ("ideal", "drive", "noisy")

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


@nb.njit(cache=True)
def noise_samples(key: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Standard normal samples of substeps ``k`` for motors with noise keys ``key`` (the kernel's noise)."""
    out = np.empty(key.shape[0])
    for b in range(key.shape[0]):
        out[b] = speed_noise(key[b], k[b])
    return out


# -- the kernel's side: one chunk of motors ------------------------------------------------------------
#: Chunk-local structure of arrays of the plant, ``(f, nkey)``: the rows of ``f`` (NF, width) are these:
#: state (ci .. cy), coefficients (a11 .. t_v, inv_bv1), the load's constant inputs between events
#: (f1 .. f3) and the sensor noise (nstd); ``nkey`` the noise keys. One 2-d array of a fixed width (the
#: kernel's chunk), not one array per field: its rows are then a constant distance apart, so LLVM sees that
#: the motor loops' stores cannot alias its loads without a runtime check per pair of arrays (with ~20
#: arrays there were too many, and the drive's loop did not vectorise). (Not a namedtuple: numba 0.68's
#: parfors share a namedtuple made in a prange body between threads.)
CHUNK_FIELDS = ("ci", "cw", "cth", "cq", "cy", "a11", "a12", "a21", "a22", "bv1", "bv2", "t_i", "t_w", "t_v",
                "inv_bv1", "f1", "f2", "f3", "nstd")  # fmt: skip
(CI, CW, CTH, CQ, CY, A11, A12, A21, A22, BV1, BV2, T_I, T_W, T_V, INV_BV1, F1, F2, F3, NSTD) = range(
    len(CHUNK_FIELDS)
)
NF = len(CHUNK_FIELDS)
#: ``DRIVE_DTYPE``'s fields as plain scalars, read once per kernel call.
DriveOpts = namedtuple("DriveOpts", "vmax imax counts_per_rad w_per_count w_lim")


def kernel_parts(variant: str) -> SimpleNamespace:
    """The numba functions the kernel inlines for ``variant`` (``VARIANTS``); each works on motor ``m`` of a
    chunk (``CHUNK_FIELDS``). ``drive`` and ``noisy`` are compile-time constants, so a variant carries no
    code it does not need (even untaken, it would keep the motor loops from vectorising)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant = {variant!r}: must be one of {VARIANTS}")
    noisy = variant == "noisy"
    drive = variant != "ideal"

    @nb.njit(inline="always")
    def options(drive_rec):  # type: ignore[no-untyped-def]
        d = drive_rec[0]
        return DriveOpts(d.vmax, d.imax, d.counts_per_rad, d.w_per_count, d.w_lim)

    @nb.njit(inline="always")
    def alloc(width):  # type: ignore[no-untyped-def]
        """A chunk of up to ``width`` motors (a compile-time constant: the kernel's chunk)."""
        return (np.empty((NF, width)), np.empty(width, dtype=np.uint64))

    @nb.njit(inline="always")
    def load(ch, motors, x, b, m, c0):  # type: ignore[no-untyped-def]
        mo = motors[b]
        ch[0][CI, m] = x[b, c0 + S_I]
        ch[0][CW, m] = x[b, c0 + S_W]
        ch[0][CY, m] = x[b, c0 + S_Y]
        ch[0][A11, m] = mo.a11
        ch[0][A12, m] = mo.a12
        ch[0][A21, m] = mo.a21
        ch[0][A22, m] = mo.a22
        ch[0][BV1, m] = mo.bv1
        ch[0][BV2, m] = mo.bv2
        if drive:
            ch[0][CTH, m] = x[b, c0 + S_TH]
            ch[0][CQ, m] = x[b, c0 + S_Q]
            ch[0][T_I, m] = mo.th_i
            ch[0][T_W, m] = mo.th_w
            ch[0][T_V, m] = mo.th_v
            ch[0][INV_BV1, m] = 1.0 / mo.bv1
        if noisy:
            ch[0][NSTD, m] = mo.noise_std
            ch[1][m] = mo.noise_key

    @nb.njit(inline="always")
    def store(ch, x, b, m, c0):  # type: ignore[no-untyped-def]
        x[b, c0 + S_I] = ch[0][CI, m]
        x[b, c0 + S_W] = ch[0][CW, m]
        x[b, c0 + S_Y] = ch[0][CY, m]
        if drive:
            x[b, c0 + S_TH] = ch[0][CTH, m]
            x[b, c0 + S_Q] = ch[0][CQ, m]

    @nb.njit(inline="always")
    def set_load(ch, motors, b, m, tl):  # type: ignore[no-untyped-def]
        """The load torque ``tl`` [N m] in force until the next event: its constant inputs."""
        mo = motors[b]
        ch[0][F1, m] = mo.bt1 * tl
        ch[0][F2, m] = mo.bt2 * tl
        if drive:
            ch[0][F3, m] = mo.th_t * tl

    @nb.njit(inline="always")
    def speed(ch):  # type: ignore[no-untyped-def]
        """The chunk's true speeds [rad/s] (for the metrics and the records)."""
        return ch[0][CW]

    @nb.njit(inline="always")
    def current(ch):  # type: ignore[no-untyped-def]
        return ch[0][CI]

    @nb.njit(inline="always")
    def measured(ch, m):  # type: ignore[no-untyped-def]
        """The speed the PID sees at t_k [rad/s]: the true one (ideal), or the sensor's."""
        return ch[0][CY, m] if drive else ch[0][CW, m]

    @nb.njit(inline="always")
    def actuate(ch, m, vu, o):  # type: ignore[no-untyped-def]
        """The voltage the drive applies for the PID's ``vu``: the current regulator's cap (the voltages
        that put i at +-imax at the end of this substep), then the supply."""
        if drive:
            base = ch[0][A11, m] * ch[0][CI, m] + ch[0][A12, m] * ch[0][CW, m] + ch[0][F1, m]
            v_lo = (-o.imax - base) * ch[0][INV_BV1, m]
            v_hi = (o.imax - base) * ch[0][INV_BV1, m]
            return min(max(min(max(vu, v_lo), v_hi), -o.vmax), o.vmax)
        return min(max(vu, -o.vmax), o.vmax)

    @nb.njit(inline="always")
    def saturated(v, vu, o):  # type: ignore[no-untyped-def]
        """Whether the drive did not apply ``vu`` (``v = actuate(vu)``): the anti-windup's test."""
        if drive:
            return v != vu
        return abs(vu) > o.vmax

    @nb.njit(inline="always")
    def step(ch, m, v, live, k_next, o):  # type: ignore[no-untyped-def]
        """One substep of ``v`` [V] from t_k: the state at t_{k+1}, kept only if the motor was ``live`` and
        has not diverged (returned); the measurement at t_{k+1}."""
        w = ch[0][CW, m]
        cur = ch[0][CI, m]
        if drive:
            th_n = ch[0][CTH, m] + ch[0][T_I, m] * cur + ch[0][T_W, m] * w + ch[0][T_V, m] * v + ch[0][F3, m]
        i_n = ch[0][A11, m] * cur + ch[0][A12, m] * w + ch[0][BV1, m] * v + ch[0][F1, m]
        w_n = ch[0][A21, m] * cur + ch[0][A22, m] * w + ch[0][BV2, m] * v + ch[0][F2, m]
        # a non-finite value fails these comparisons too
        ok = live & (abs(w_n) < o.w_lim) & (abs(i_n) < 1e12)
        if drive:
            # the measurement at t_{k+1}: counts over this substep, plus noise
            qn = np.floor(th_n * o.counts_per_rad)
            y_n = (qn - ch[0][CQ, m]) * o.w_per_count if o.counts_per_rad > 0.0 else w_n
            if noisy:
                y_n = y_n + ch[0][NSTD, m] * speed_noise(ch[1][m], k_next)
            ch[0][CTH, m] = th_n if ok else ch[0][CTH, m]
            ch[0][CQ, m] = qn if ok else ch[0][CQ, m]
            ch[0][CY, m] = y_n if ok else ch[0][CY, m]
        else:
            ch[0][CY, m] = w_n if ok else w
        ch[0][CI, m] = i_n if ok else cur
        ch[0][CW, m] = w_n if ok else w
        return ok

    return SimpleNamespace(
        options=options,
        alloc=alloc,
        load=load,
        store=store,
        set_load=set_load,
        speed=speed,
        current=current,
        measured=measured,
        actuate=actuate,
        saturated=saturated,
        step=step,
    )


# -- the Python side -----------------------------------------------------------------------------------
class DCMotor:
    """``n`` DC motors of one ``PlantConfig`` (``motor_params`` may differ per motor): the records the kernel
    reads and the read-outs of the plant's state rows (``STATE_NAMES``)."""

    kind = "dc"
    state_names = STATE_NAMES
    variants = VARIANTS
    kernel_parts = staticmethod(kernel_parts)

    def __init__(self, config: PlantConfig, n: int) -> None:
        self.config = config
        self.n = n
        self.dt = config.dt_s
        self.motors = np.zeros(n, dtype=MOTOR_DTYPE)
        self.set_params(np.arange(n), [config.motor] * n)
        self.motors["noise_std"] = config.speed_noise_std_rpm * RAD_S_PER_RPM
        self.counts_per_rad = config.encoder_counts_per_rev / (2.0 * np.pi)
        self.noisy = config.speed_noise_std_rpm > 0.0
        self.drive = np.zeros(1, dtype=DRIVE_DTYPE)
        d = self.drive[0]
        d["vmax"] = config.vmax
        d["imax"] = config.imax
        d["counts_per_rad"] = self.counts_per_rad
        d["w_per_count"] = 1.0 / (self.counts_per_rad * config.dt_s) if self.counts_per_rad > 0.0 else 0.0
        d["w_lim"] = config.omega_limit_rpm * RAD_S_PER_RPM

    def variant(self, law_drive: bool) -> str:
        """The kernel variant (``VARIANTS``): the ideal plant only under the paper's law (``law_drive``
        False: no drive feature of the control law either)."""
        if self.noisy:
            return "noisy"
        c = self.config
        if law_drive or math.isfinite(c.imax) or self.counts_per_rad > 0.0:
            return "drive"
        return "ideal"

    def set_params(self, ids: np.ndarray | Sequence[int], params: Sequence[MotorParams]) -> None:
        """Give motors ``ids`` the constants ``params`` (their ZOH coefficients on this plant's dt)."""
        ids = np.asarray(ids, dtype=np.int64)
        if len(set(params)) == 1:  # one motor for all (the usual case): one record, broadcast
            rows = np.asarray([self._record(params[0])])
        else:
            rows = np.asarray([self._record(p) for p in params])
        for i, name in enumerate((*COEF_NAMES, "kt", "b", "ra", "ke")):
            self.motors[name][ids] = rows[:, i]

    def _record(self, p: MotorParams) -> tuple[float, ...]:
        return (*(float(c) for c in zoh_coefficients(p, self.dt)), p.kt, p.b, p.ra, p.ke)

    def set_noise_keys(self, ids: np.ndarray, keys: np.ndarray) -> None:
        self.motors["noise_key"][ids] = np.asarray(keys, dtype=np.uint64)

    def noise_keys(self, ids: np.ndarray) -> np.ndarray:
        return self.motors["noise_key"][ids]

    def take(self, rows: np.ndarray) -> DCMotor:
        """A plant of motors ``rows`` of this one."""
        out = object.__new__(DCMotor)
        out.__dict__.update(self.__dict__)
        out.motors = self.motors[rows]
        out.n = len(rows)
        return out

    def initial_state(
        self, ids: np.ndarray, omega0_rad_s: np.ndarray, load0_nm: np.ndarray, out: np.ndarray
    ) -> np.ndarray:
        """Fill ``out`` (len(ids), NS) with motors ``ids`` in steady state at omega0 under the initial load
        (the shaft angle and its count at 0; the measurement at t = 0 with its noise); return the voltage
        that holds that state."""
        mo = self.motors[ids]
        kt, b, ra, ke = mo["kt"], mo["b"], mo["ra"], mo["ke"]
        out[:] = 0.0
        out[:, S_I] = (load0_nm + b * omega0_rad_s) / kt
        out[:, S_W] = omega0_rad_s
        noise0 = (
            mo["noise_std"] * noise_samples(mo["noise_key"], np.zeros(ids.size, dtype=np.int64))
            if self.noisy
            else 0.0
        )
        # the measurement at t = 0: the true speed, or the counts of the substep before (the angle is 0 now)
        cpr, dt = self.counts_per_rad, self.dt
        prev = np.floor(-omega0_rad_s * dt * cpr)
        out[:, S_Y] = (-prev / (cpr * dt) if cpr > 0 else omega0_rad_s) + noise0
        return ra * out[:, S_I] + ke * omega0_rad_s

    # read-outs of state rows (n, NS)
    @staticmethod
    def speed_rad_s(s: np.ndarray) -> np.ndarray:
        return s[:, S_W]

    @staticmethod
    def measured_speed_rad_s(s: np.ndarray) -> np.ndarray:
        """What the PID measured at the last substep (the true speed unless the plant has a sensor)."""
        return s[:, S_Y]

    @staticmethod
    def current_a(s: np.ndarray) -> np.ndarray:
        return s[:, S_I]

    @staticmethod
    def angle_rad(s: np.ndarray) -> np.ndarray:
        return s[:, S_TH]

    @staticmethod
    def row_values(r: list[float]) -> dict[str, float]:
        """One motor's state row (a list) by name: ``speed``, ``measured_speed`` [rad/s], ``current`` [A]."""
        return {"speed": r[S_W], "measured_speed": r[S_Y], "current": r[S_I]}


def load_estimate_nm(config: PlantConfig, omega_rpm: np.ndarray, current_a: np.ndarray) -> np.ndarray:
    """The load torque that would hold speed ``omega_rpm`` at ``current_a`` on ``config``'s motor in steady
    state, ``Kt i - b w`` (what the gain table reads a condition's load from)."""
    m = config.motor
    return m.kt * current_a - m.b * omega_rpm * RAD_S_PER_RPM


def make_plant(config: PlantConfig, n: int) -> DCMotor:
    """The plant of ``n`` motors of ``config`` (the DC motor: the one plant type so far)."""
    return DCMotor(config, n)


__all__ = ["DCMotor", "load_estimate_nm", "make_plant", "noise_samples", "speed_noise"]
