"""The DC motor as a plant of the kernel: its coefficients, its state layout, its substep.

A plant is one object (:class:`DCMotor`) that the kernel (``dcmotor_env.kernel``) is specialised on. It owns

* the per-motor coefficient records (``MOTOR_DTYPE``: the exact zero-order-hold coefficients by name, the
  motor constants and the speed sensor's noise) and one record of the drive's options (``DRIVE_DTYPE``);
* its slice of the kernel's state (``STATE_NAMES``: armature current, speed, shaft angle, encoder count,
  measured speed), with the steady state a run starts from and named read-outs (``speed_rad_s``,
  ``current_a``, ``measured_speed_rad_s``, ``load_estimate_nm``); nothing outside this module indexes it;
* the numba functions of one substep (:func:`kernel_parts`), which the kernel inlines into its motor loops:
  the drive around the motor (:func:`drive_parts`: the voltage it applies under its supply and current
  limits, the encoder and sensor noise; the one copy, which every plant type uses) and the motor's own part
  (the exact ZOH step with the shaft angle, and the divergence test).

A second plant type is another module with the same interface (``make_plant`` picks it by
``PlantConfig.motor.kind`` among ``plant_types()``); the kernel, ``MotorBatch``, the envs and the controllers
read the plant through it only. The two-mass drive (``dcmotor_env.two_mass``: this motor driving a load
through an elastic shaft) is one; docs/plant-types.md says how to add another.
"""

from __future__ import annotations

import math
from collections import namedtuple
from collections.abc import Callable, Sequence
from types import SimpleNamespace
from typing import Any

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


# -- the kernel's side: the drive around any plant type's mechanism ------------------------------------
#: ``DRIVE_DTYPE``'s fields as plain scalars, read once per kernel call.
DriveOpts = namedtuple("DriveOpts", "vmax imax counts_per_rad w_per_count w_lim")
#: The rows of a plant type's chunk (its ``CHUNK_FIELDS``) that the drive uses by name: the armature
#: current and the motor speed (the mechanism's: the read-outs, the ideal measurement), the motor angle, its
#: count and the measurement (the encoder's, which the drive loads and stores), 1 / bv1 (the current
#: regulator's) and the sensor noise's std.
DRIVE_FIELDS = ("ci", "cw", "cth", "cq", "cy", "inv_bv1", "nstd")


def drive_parts(
    variant: str,
    chunk_fields: Sequence[str],
    state_names: Sequence[str],
    mechanism: Callable[[bool], SimpleNamespace],
) -> SimpleNamespace:
    """The numba functions the kernel inlines for ``variant`` (``VARIANTS``) of a plant type (its
    ``kernel_parts``), each on motor ``m`` of a chunk (``chunk_fields``, which include ``DRIVE_FIELDS``):
    the one copy of the drive (supply and current limits, the anti-windup's test, encoder, sensor noise)
    around the plant type's ``mechanism(drive)``, njit'd functions on the chunk's rows ``f`` and a motor's
    record ``mo`` (with fields ``bv1``, ``noise_std``, ``noise_key``):

    * ``load(f, mo, x, b, m, c0)``, ``store(f, x, b, m, c0)``: its state (all of ``state_names`` but the
      drive's ``angle``, ``count`` and ``measured_speed``) and, on load, its coefficients;
    * ``set_load(f, mo, m, tl)``: the constant inputs of load torque ``tl`` until the next event;
    * ``idle_current(f, m)``: the current at the end of this substep with no voltage (the regulator adds
      ``bv1 V`` to it);
    * ``step(f, m, v, live, o)``: the exact ZOH substep of ``v`` [V], kept only if ``live`` and not diverged
      (``ok``; its divergence test); returns ``(ok, th_n, w_n)``, the new motor angle (``drive`` only: from
      row ``cth``) and speed.

    ``drive`` and ``noisy`` are compile-time constants, so a variant carries no code it does not need (even
    untaken, it would keep the motor loops from vectorising); so are the row and column numbers below
    (closure cells of ints, which numba freezes as it does module globals)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant = {variant!r}: must be one of {VARIANTS}")
    noisy = variant == "noisy"
    drive = variant != "ideal"
    mech = mechanism(drive)
    mech_load, mech_store, mech_set_load = mech.load, mech.store, mech.set_load
    idle_current, mech_step = mech.idle_current, mech.step
    NF = len(chunk_fields)
    CI, CW, CTH, CQ, CY, INV_BV1, NSTD = (chunk_fields.index(n) for n in DRIVE_FIELDS)
    S_TH, S_Q, S_Y = (state_names.index(n) for n in ("angle", "count", "measured_speed"))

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
        f = ch[0]
        mech_load(f, mo, x, b, m, c0)
        if drive:
            f[CY, m] = x[b, c0 + S_Y]
            f[CTH, m] = x[b, c0 + S_TH]
            f[CQ, m] = x[b, c0 + S_Q]
            f[INV_BV1, m] = 1.0 / mo.bv1
        if noisy:
            f[NSTD, m] = mo.noise_std
            ch[1][m] = mo.noise_key

    @nb.njit(inline="always")
    def store(ch, x, b, m, c0):  # type: ignore[no-untyped-def]
        f = ch[0]
        mech_store(f, x, b, m, c0)
        if drive:
            x[b, c0 + S_Y] = f[CY, m]
            x[b, c0 + S_TH] = f[CTH, m]
            x[b, c0 + S_Q] = f[CQ, m]
        else:
            # the ideal measurement is the true speed, written here: kept in row cy every substep (after the
            # mechanism's state), it stopped the two-mass drive's ideal loop from vectorising
            x[b, c0 + S_Y] = f[CW, m]

    @nb.njit(inline="always")
    def set_load(ch, motors, b, m, tl):  # type: ignore[no-untyped-def]
        """The load torque ``tl`` [N m] in force until the next event: its constant inputs."""
        mech_set_load(ch[0], motors[b], m, tl)

    @nb.njit(inline="always")
    def speed(ch):  # type: ignore[no-untyped-def]
        """The chunk's (motor) speeds [rad/s]: what the metrics and the records score."""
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
            f = ch[0]
            base = idle_current(f, m)
            v_lo = (-o.imax - base) * f[INV_BV1, m]
            v_hi = (o.imax - base) * f[INV_BV1, m]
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
        """One substep of ``v`` [V] from t_k: the mechanism's state at t_{k+1}, kept only if the motor was
        ``live`` and has not diverged (returned); the measurement at t_{k+1}."""
        f = ch[0]
        # the mechanism keeps its state before the drive its measurement: so both plant types' loops
        # vectorise (the other way round, the DC motor's drive loop did not)
        ok, th_n, w_n = mech_step(f, m, v, live, o)
        if drive:
            # the measurement at t_{k+1}: counts over this substep, plus noise
            qn = np.floor(th_n * o.counts_per_rad)
            y_n = (qn - f[CQ, m]) * o.w_per_count if o.counts_per_rad > 0.0 else w_n
            if noisy:
                y_n = y_n + f[NSTD, m] * speed_noise(ch[1][m], k_next)
            f[CTH, m] = th_n if ok else f[CTH, m]
            f[CQ, m] = qn if ok else f[CQ, m]
            f[CY, m] = y_n if ok else f[CY, m]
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


# -- the DC motor's mechanism --------------------------------------------------------------------------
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


def _rigid_rotor(drive: bool) -> SimpleNamespace:
    """The DC motor's part of the substep (``drive_parts``' ``mechanism``): state (i, w), the 2 x 2 ZOH,
    and with ``drive`` the motor angle."""

    @nb.njit(inline="always")
    def load(f, mo, x, b, m, c0):  # type: ignore[no-untyped-def]
        f[CI, m] = x[b, c0 + S_I]
        f[CW, m] = x[b, c0 + S_W]
        f[A11, m] = mo.a11
        f[A12, m] = mo.a12
        f[A21, m] = mo.a21
        f[A22, m] = mo.a22
        f[BV1, m] = mo.bv1
        f[BV2, m] = mo.bv2
        if drive:
            f[T_I, m] = mo.th_i
            f[T_W, m] = mo.th_w
            f[T_V, m] = mo.th_v

    @nb.njit(inline="always")
    def store(f, x, b, m, c0):  # type: ignore[no-untyped-def]
        x[b, c0 + S_I] = f[CI, m]
        x[b, c0 + S_W] = f[CW, m]

    @nb.njit(inline="always")
    def set_load(f, mo, m, tl):  # type: ignore[no-untyped-def]
        f[F1, m] = mo.bt1 * tl
        f[F2, m] = mo.bt2 * tl
        if drive:
            f[F3, m] = mo.th_t * tl

    @nb.njit(inline="always")
    def idle_current(f, m):  # type: ignore[no-untyped-def]
        return f[A11, m] * f[CI, m] + f[A12, m] * f[CW, m] + f[F1, m]

    @nb.njit(inline="always")
    def step(f, m, v, live, o):  # type: ignore[no-untyped-def]
        w = f[CW, m]
        cur = f[CI, m]
        th_n = 0.0
        if drive:
            th_n = f[CTH, m] + f[T_I, m] * cur + f[T_W, m] * w + f[T_V, m] * v + f[F3, m]
        i_n = f[A11, m] * cur + f[A12, m] * w + f[BV1, m] * v + f[F1, m]
        w_n = f[A21, m] * cur + f[A22, m] * w + f[BV2, m] * v + f[F2, m]
        # a non-finite value fails these comparisons too
        ok = live & (abs(w_n) < o.w_lim) & (abs(i_n) < 1e12)
        f[CI, m] = i_n if ok else cur
        f[CW, m] = w_n if ok else w
        return ok, th_n, w_n

    return SimpleNamespace(load=load, store=store, set_load=set_load, idle_current=idle_current, step=step)


def kernel_parts(variant: str) -> SimpleNamespace:
    """The numba functions the kernel inlines for ``variant`` (``VARIANTS``): the drive (``drive_parts``)
    around the rigid rotor."""
    return drive_parts(variant, CHUNK_FIELDS, STATE_NAMES, _rigid_rotor)


# -- the Python side -----------------------------------------------------------------------------------
class DCMotor:
    """``n`` DC motors of one ``PlantConfig`` (``motor_params`` may differ per motor): the records the kernel
    reads and the read-outs of the plant's state rows (``STATE_NAMES``)."""

    kind = "dc"
    state_names: tuple[str, ...] = STATE_NAMES
    variants = VARIANTS
    #: the class of this plant's parameters, its records and which of their fields ``_record`` fills
    params_type: type = MotorParams
    motor_dtype = MOTOR_DTYPE
    record_names: tuple[str, ...] = (*COEF_NAMES, "kt", "b", "ra", "ke")
    #: the modules whose numba code the kernel inlines for this plant: their digests name its variants
    sources: tuple[str, ...] = (__name__,)
    kernel_parts = staticmethod(kernel_parts)

    def __init__(self, config: PlantConfig, n: int) -> None:
        self.config = config
        self.n = n
        self.dt = config.dt_s
        self.motors = np.zeros(n, dtype=self.motor_dtype)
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

    def set_params(self, ids: np.ndarray | Sequence[int], params: Sequence[Any]) -> None:
        """Give motors ``ids`` the constants ``params`` (their ZOH coefficients on this plant's dt); each of
        this plant type's parameter class (``params_type``)."""
        bad = [p for p in params if not isinstance(p, self.params_type)]
        if bad:
            raise ValueError(
                f"motor params = {bad[0]!r}: must be a {self.params_type.__name__} on a {self.kind!r} plant"
            )
        ids = np.asarray(ids, dtype=np.int64)
        if len(set(params)) == 1:  # one motor for all (the usual case): one record, broadcast
            rows = np.asarray([self._record(params[0])])
        else:
            rows = np.asarray([self._record(p) for p in params])
        for i, name in enumerate(self.record_names):
            self.motors[name][ids] = rows[:, i]

    def _record(self, p: Any) -> tuple[float, ...]:  # a params_type (set_params checked)
        return (*(float(c) for c in zoh_coefficients(p, self.dt)), p.kt, p.b, p.ra, p.ke)

    def set_noise_keys(self, ids: np.ndarray, keys: np.ndarray) -> None:
        self.motors["noise_key"][ids] = np.asarray(keys, dtype=np.uint64)

    def noise_keys(self, ids: np.ndarray) -> np.ndarray:
        return self.motors["noise_key"][ids]

    def take(self, rows: np.ndarray) -> DCMotor:
        """A plant of motors ``rows`` of this one."""
        out = object.__new__(type(self))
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
    state, ``Kt i - b w`` (what the gain table reads a condition's load from); on a two-mass drive, whose
    speeds are equal in steady state, ``Kt i - (b + b_load) w``."""
    m = config.motor
    if not isinstance(m, MotorParams):
        return m.steady_load_nm(omega_rpm * RAD_S_PER_RPM, current_a)
    return m.kt * current_a - m.b * omega_rpm * RAD_S_PER_RPM


#: every plant type by the kind of its parameters (``params.MOTOR_KINDS``): "module:Class", imported
#: when first needed, as ``params.MOTOR_KINDS`` (a plant type's module imports this one)
PLANT_TYPES: dict[str, str] = {
    "dc": "dcmotor_env.motor:DCMotor",
    "two-mass": "dcmotor_env.two_mass:TwoMassDrive",
}


def plant_types() -> tuple[type[DCMotor], ...]:
    """Every plant type (``kind``: that of its parameters, ``params.MOTOR_KINDS``)."""
    import importlib

    out = []
    for spec in PLANT_TYPES.values():
        module, _, name = spec.partition(":")
        out.append(getattr(importlib.import_module(module), name))
    return tuple(out)


def make_plant(config: PlantConfig, n: int) -> DCMotor:
    """The plant of ``n`` motors of ``config``: the type of ``config.motor.kind``."""
    for pt in plant_types():
        if pt.kind == config.motor.kind:
            return pt(config, n)
    raise ValueError(f"PlantConfig.motor.kind = {config.motor.kind!r}: no plant type has it")


__all__ = ["DCMotor", "load_estimate_nm", "make_plant", "noise_samples", "plant_types", "speed_noise"]
