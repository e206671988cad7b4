"""The two-mass drive: a second plant type of the kernel (docs/plant-types.md).

A DC motor (the electrical part and rotor of ``MotorParams``) drives a load inertia through an elastic
shaft; the load torque acts on the load side::

    La di/dt      = V - Ra i - Ke w_m
    J dw_m/dt     = Kt i - b w_m - T_s
    J_L dw_L/dt   = T_s - b_L w_L - T_L,     T_s = k phi + c (w_m - w_L)
    dphi/dt       = w_m - w_L                (phi: the shaft's twist, motor angle minus load angle)

The PID controls the **motor** speed w_m: the drive's encoder (and its speed sensor) sits on the motor
shaft, as in most servo drives, so the load is seen only through the shaft. This is the classic
speed-control benchmark whose gains must respect the shaft's resonance (``TwoMassParams.resonance_hz``):
a derivative or a high proportional gain that is harmless on the rigid motor excites the lightly damped
shaft mode. Every speed the package reports (traces, metrics, the env's ``omega_rpm``) is w_m; the load
speed is a read-out (``TwoMassDrive.load_speed_rad_s``).

The plant is integrated exactly for a voltage and load held over each substep: ``[[Ad, Bd], [0, I]] =
expm([[A, B], [0, 0]] dt)`` of the augmented system with the motor angle (the encoder), as
``dcmotor_env.plant`` does for the DC motor. ``TwoMassDrive`` is the DC motor's plant object
(``dcmotor_env.motor.DCMotor``: the same drive around the motor, i.e. supply and current limits, encoder,
sensor noise, the same kernel variants) with this mechanism in place of the rigid rotor: its own
coefficient records, two more state columns (load speed, twist) and its own part of the substep (the ZOH
update, inside the DC motor's drive: ``motor.drive_parts``), inlined by the same kernel
(``dcmotor_env.kernel``), whose PID law and metrics are shared with the DC motor unchanged.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import lru_cache
from types import SimpleNamespace
from typing import Any, ClassVar

import numba as nb
import numpy as np
import scipy.linalg

from dcmotor_env import motor as _motor
from dcmotor_env import validate as v
from dcmotor_env.motor import S_I, S_W, S_Y, DCMotor
from dcmotor_env.params import MotorParams


@dataclass(frozen=True)
class TwoMassParams:
    """A DC motor coupled through an elastic shaft to a load inertia (module docstring).

    The motor part and its defaults are ``MotorParams``'s: Ra [ohm], La [H], Ke [V s/rad], Kt [N m/A],
    J [kg m^2] (the rotor), b [N m s/rad] (the rotor's viscous friction). The mechanism:

    * ``j_load`` [kg m^2] = 1e-4: the load inertia, twice the rotor's (inertia ratio 2);
    * ``b_load`` [N m s/rad] = 1e-3: the load's viscous friction;
    * ``k_shaft`` [N m/rad] = 15: the shaft's stiffness, which puts the resonance at 106.8 Hz and the
      anti-resonance (the load's own mode against a held motor) at 61.6 Hz, inside the band of the
      paper's PID at the 1e-4 s substep;
    * ``c_shaft`` [N m s/rad] = 2e-3: the shaft's damping, light (damping ratio 0.045 of the shaft mode).
    """

    kind: ClassVar[str] = "two-mass"

    ra: float = 0.027
    la: float = 0.002
    ke: float = 0.0382
    kt: float = 0.0382
    j: float = 5e-5
    b: float = 5e-3
    j_load: float = 1e-4
    b_load: float = 1e-3
    k_shaft: float = 15.0
    c_shaft: float = 2e-3

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            rule = v.non_negative if f.name in ("b", "b_load", "c_shaft") else v.positive
            object.__setattr__(self, f.name, rule("TwoMassParams", f.name, getattr(self, f.name)))

    def scaled(self, **factors: float) -> TwoMassParams:
        """A copy with some constants multiplied, e.g. ``p.scaled(j_load=2.0)`` (``MotorParams.scaled``)."""
        v.reject_unknown("TwoMassParams.scaled", factors, {f.name for f in dataclasses.fields(self)})
        return dataclasses.replace(
            self,
            **{k: getattr(self, k) * v.positive("TwoMassParams.scaled", k, x) for k, x in factors.items()},
        )

    def rigid(self) -> MotorParams:
        """The DC motor this drive tends to as the shaft stiffens: inertia J + J_L, friction b + b_L."""
        return MotorParams(self.ra, self.la, self.ke, self.kt, self.j + self.j_load, self.b + self.b_load)

    @property
    def resonance_hz(self) -> float:
        """The undamped shaft mode with both inertias free, sqrt(k (1/J + 1/J_L)) / 2 pi [Hz]."""
        return math.sqrt(self.k_shaft * (1.0 / self.j + 1.0 / self.j_load)) / (2.0 * math.pi)

    @property
    def antiresonance_hz(self) -> float:
        """The load's mode against a motor held still, sqrt(k / J_L) / 2 pi [Hz] (a zero of w_m / V)."""
        return math.sqrt(self.k_shaft / self.j_load) / (2.0 * math.pi)

    # steady state: both speeds equal, the shaft carries the load and the load's friction
    def steady_current_a(self, omega_rad_s: float, load_nm: float) -> float:
        return (load_nm + (self.b + self.b_load) * omega_rad_s) / self.kt

    def steady_voltage_v(self, omega_rad_s: float, load_nm: float) -> float:
        return self.ra * self.steady_current_a(omega_rad_s, load_nm) + self.ke * omega_rad_s

    def steady_speed_rad_s(self, voltage_v: float, load_nm: float) -> float:
        """``w = (Kt V - Ra T_L) / (Ra (b + b_L) + Kt Ke)``."""
        return (self.kt * voltage_v - self.ra * load_nm) / (
            self.ra * (self.b + self.b_load) + self.kt * self.ke
        )

    def steady_twist_rad(self, omega_rad_s: float, load_nm: float) -> float:
        return (load_nm + self.b_load * omega_rad_s) / self.k_shaft

    def steady_load_nm(self, omega_rad_s: np.ndarray, current_a: np.ndarray) -> np.ndarray:
        """The load torque that holds ``omega`` at ``current`` in steady state, ``Kt i - (b + b_L) w``."""
        return self.kt * current_a - (self.b + self.b_load) * omega_rad_s

    def linear_model(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, int]:
        """What ``dcmotor_env.plant``'s closed-loop stability test needs of a plant type: (Ad, the
        voltage's column of Bd, the motor angle's increment per state and per volt over ``dt``, the index of
        the speed the PID measures in the state)."""
        c = _zoh(self, float(dt))
        ad = np.array(c[:16]).reshape(4, 4)
        return ad, np.array(c[16:20]), np.array(c[24:28]), c[28], 1


# -- exact zero-order hold ----------------------------------------------------------------------------
#: State of the mechanism (the ZOH's), its coefficients per motor: Ad (4 x 4, row-major), Bd's voltage and
#: load columns, then the motor angle's exact increment over a step, ``th_1 i + .. + th_4 phi + th_v V +
#: th_t T_L`` (the encoder).
ZOH_STATE = ("i", "w_motor", "w_load", "twist")
COEF_NAMES = (
    *(f"a{r}{c}" for r in range(1, 5) for c in range(1, 5)),
    *(f"bv{r}" for r in range(1, 5)),
    *(f"bt{r}" for r in range(1, 5)),
    *(f"th_{r}" for r in range(1, 5)),
    "th_v",
    "th_t",
)


def continuous_matrices(p: TwoMassParams) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of dx/dt = A x + B u, x = (i, w_m, w_L, phi), u = (V, T_L)."""
    k, c = p.k_shaft, p.c_shaft
    a = np.array(
        [
            [-p.ra / p.la, -p.ke / p.la, 0.0, 0.0],
            [p.kt / p.j, -(p.b + c) / p.j, c / p.j, -k / p.j],
            [0.0, c / p.j_load, -(p.b_load + c) / p.j_load, k / p.j_load],
            [0.0, 1.0, -1.0, 0.0],
        ]
    )
    b = np.array([[1.0 / p.la, 0.0], [0.0, 0.0], [0.0, -1.0 / p.j_load], [0.0, 0.0]])
    return a, b


@lru_cache(maxsize=256)
def _zoh(p: TwoMassParams, dt: float) -> tuple[float, ...]:
    # one exponential of the augmented system (x, theta_m; V, T_L): d theta_m / dt = w_m
    a, b = continuous_matrices(p)
    m = np.zeros((7, 7))
    m[:4, :4] = a
    m[4, 1] = 1.0
    m[:4, 5:] = b
    e = scipy.linalg.expm(m * dt)
    return (*e[:4, :4].ravel(), *e[:4, 5], *e[:4, 6], *e[4, :4], e[4, 5], e[4, 6])


def zoh_coefficients(p: TwoMassParams, dt: float) -> np.ndarray:
    """The kernel's coefficient row (``COEF_NAMES``), computed once per (params, dt) and cached."""
    return np.array(_zoh(p, float(dt)), dtype=np.float64)


def discrete_matrices(p: TwoMassParams, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(Ad (4, 4), Bd (4, 2)) of the exact ZOH discretisation, state (i, w_m, w_L, phi), input (V, T_L)."""
    c = _zoh(p, float(dt))
    return np.array(c[:16]).reshape(4, 4), np.column_stack([c[16:20], c[20:24]])


# -- the kernel's side ---------------------------------------------------------------------------------
#: One motor's record: the ZOH coefficients, the constants its steady state needs, its sensor noise (the
#: DC motor's field names where they mean the same, so that its steady-state code applies).
MOTOR_DTYPE = np.dtype(
    [(n, np.float64) for n in COEF_NAMES]
    + [(n, np.float64) for n in ("kt", "b", "ra", "ke", "b_load", "k_shaft")]
    + [("noise_std", np.float64), ("noise_key", np.uint64)]
)
#: The plant's columns of the kernel state: the DC motor's, in its order (so its read-outs apply: "speed"
#: is the motor's), then the load speed [rad/s] and the shaft's twist [rad].
STATE_NAMES = (*_motor.STATE_NAMES, "load_speed", "twist")
S_WL, S_PH = len(_motor.STATE_NAMES), len(_motor.STATE_NAMES) + 1
NS = len(STATE_NAMES)
assert STATE_NAMES[: S_Y + 1] == ("current", "speed", "angle", "count", "measured_speed")

#: Chunk-local structure of arrays, as the DC motor's (``dcmotor_env.motor.CHUNK_FIELDS``, which says why
#: one 2-d array): state, coefficients, the load's constant inputs between events (f1 .. f4 of the state,
#: f5 of the angle), sensor noise; the drive's rows (``motor.DRIVE_FIELDS``) by the DC motor's names.
CHUNK_FIELDS = ("ci", "cw", "cwl", "cph", "cth", "cq", "cy",
                "a11", "a12", "a13", "a14", "a21", "a22", "a23", "a24",
                "a31", "a32", "a33", "a34", "a41", "a42", "a43", "a44",
                "bv1", "bv2", "bv3", "bv4", "t1", "t2", "t3", "t4", "t_v", "inv_bv1",
                "f1", "f2", "f3", "f4", "f5", "nstd")  # fmt: skip
(CI, CW, CWL, CPH, CTH, CQ, CY,
 A11, A12, A13, A14, A21, A22, A23, A24, A31, A32, A33, A34, A41, A42, A43, A44,
 BV1, BV2, BV3, BV4, T1, T2, T3, T4, T_V, INV_BV1,
 F1, F2, F3, F4, F5, NSTD) = range(len(CHUNK_FIELDS))  # fmt: skip
NF = len(CHUNK_FIELDS)
VARIANTS = _motor.VARIANTS


def _elastic_shaft(drive: bool) -> SimpleNamespace:
    """The two-mass drive's part of the substep (``motor.drive_parts``' ``mechanism``): state (i, w_m,
    w_L, phi), the 4 x 4 ZOH, and with ``drive`` the motor angle (the encoder is on the motor shaft)."""

    @nb.njit(inline="always")
    def load(f, mo, x, b, m, c0):  # type: ignore[no-untyped-def]
        f[CI, m] = x[b, c0 + S_I]
        f[CW, m] = x[b, c0 + S_W]
        f[CWL, m] = x[b, c0 + S_WL]
        f[CPH, m] = x[b, c0 + S_PH]
        f[A11, m], f[A12, m], f[A13, m], f[A14, m] = mo.a11, mo.a12, mo.a13, mo.a14
        f[A21, m], f[A22, m], f[A23, m], f[A24, m] = mo.a21, mo.a22, mo.a23, mo.a24
        f[A31, m], f[A32, m], f[A33, m], f[A34, m] = mo.a31, mo.a32, mo.a33, mo.a34
        f[A41, m], f[A42, m], f[A43, m], f[A44, m] = mo.a41, mo.a42, mo.a43, mo.a44
        f[BV1, m], f[BV2, m], f[BV3, m], f[BV4, m] = mo.bv1, mo.bv2, mo.bv3, mo.bv4
        if drive:
            f[T1, m], f[T2, m], f[T3, m], f[T4, m] = mo.th_1, mo.th_2, mo.th_3, mo.th_4
            f[T_V, m] = mo.th_v

    @nb.njit(inline="always")
    def store(f, x, b, m, c0):  # type: ignore[no-untyped-def]
        x[b, c0 + S_I] = f[CI, m]
        x[b, c0 + S_W] = f[CW, m]
        x[b, c0 + S_WL] = f[CWL, m]
        x[b, c0 + S_PH] = f[CPH, m]

    @nb.njit(inline="always")
    def set_load(f, mo, m, tl):  # type: ignore[no-untyped-def]
        f[F1, m] = mo.bt1 * tl
        f[F2, m] = mo.bt2 * tl
        f[F3, m] = mo.bt3 * tl
        f[F4, m] = mo.bt4 * tl
        if drive:
            f[F5, m] = mo.th_t * tl

    @nb.njit(inline="always")
    def idle_current(f, m):  # type: ignore[no-untyped-def]
        base = f[A11, m] * f[CI, m] + f[A12, m] * f[CW, m] + f[A13, m] * f[CWL, m] + f[A14, m] * f[CPH, m]
        return base + f[F1, m]

    @nb.njit(inline="always")
    def step(f, m, v, live, o):  # type: ignore[no-untyped-def]
        cur = f[CI, m]
        w = f[CW, m]
        wl = f[CWL, m]
        ph = f[CPH, m]
        th_n = 0.0
        if drive:
            th_n = (
                f[CTH, m]
                + f[T1, m] * cur
                + f[T2, m] * w
                + f[T3, m] * wl
                + f[T4, m] * ph
                + f[T_V, m] * v
                + f[F5, m]
            )
        i_n = f[A11, m] * cur + f[A12, m] * w + f[A13, m] * wl + f[A14, m] * ph + f[BV1, m] * v + f[F1, m]
        w_n = f[A21, m] * cur + f[A22, m] * w + f[A23, m] * wl + f[A24, m] * ph + f[BV2, m] * v + f[F2, m]
        wl_n = f[A31, m] * cur + f[A32, m] * w + f[A33, m] * wl + f[A34, m] * ph + f[BV3, m] * v + f[F3, m]
        ph_n = f[A41, m] * cur + f[A42, m] * w + f[A43, m] * wl + f[A44, m] * ph + f[BV4, m] * v + f[F4, m]
        # a non-finite value fails these comparisons too; either speed past the limit is divergence
        ok = live & (abs(w_n) < o.w_lim) & (abs(wl_n) < o.w_lim) & (abs(i_n) < 1e12) & (abs(ph_n) < 1e12)
        f[CI, m] = i_n if ok else cur
        f[CW, m] = w_n if ok else w
        f[CWL, m] = wl_n if ok else wl
        f[CPH, m] = ph_n if ok else ph
        return ok, th_n, w_n

    return SimpleNamespace(load=load, store=store, set_load=set_load, idle_current=idle_current, step=step)


def kernel_parts(variant: str) -> SimpleNamespace:
    """The numba functions the kernel inlines for ``variant`` (``VARIANTS``): the DC motor's drive
    (``motor.drive_parts``: supply and current limits, encoder on the motor shaft, sensor noise) around
    the elastic shaft."""
    return _motor.drive_parts(variant, CHUNK_FIELDS, STATE_NAMES, _elastic_shaft)


# -- the Python side -----------------------------------------------------------------------------------
class TwoMassDrive(DCMotor):
    """``n`` two-mass drives of one ``PlantConfig`` (``config.motor`` a ``TwoMassParams``; per-motor
    ``TwoMassParams`` through ``set_params``): the DC motor's plant object (its drive record, variants,
    noise keys and read-outs, which index the same columns) with this module's records, state and substep.
    ``speed_rad_s`` is the motor speed; ``load_speed_rad_s`` and ``twist_rad`` read the load side."""

    kind = TwoMassParams.kind
    state_names = STATE_NAMES
    variants = VARIANTS
    params_type = TwoMassParams
    motor_dtype = MOTOR_DTYPE
    record_names = (*COEF_NAMES, "kt", "b", "ra", "ke", "b_load", "k_shaft")
    #: the modules whose numba code the kernel inlines for this plant (this one's mechanism, and the DC
    #: motor's drive around it): their digests go into the compiled variants' names
    sources = (__name__, _motor.__name__)
    kernel_parts = staticmethod(kernel_parts)

    def _record(self, p: Any) -> tuple[float, ...]:  # a TwoMassParams (set_params checked)
        return (*(float(c) for c in zoh_coefficients(p, self.dt)), p.kt, p.b, p.ra, p.ke, p.b_load, p.k_shaft)

    def initial_state(
        self, ids: np.ndarray, omega0_rad_s: np.ndarray, load0_nm: np.ndarray, out: np.ndarray
    ) -> np.ndarray:
        """Fill ``out`` (len(ids), NS) with motors ``ids`` in steady state at omega0 under the initial load:
        both speeds omega0, the shaft twisted by what it carries, (T_L + b_L w) / k; the rest as the DC
        motor's (whose current, for a load T_L + b_L w, is this drive's). Return the holding voltage."""
        mo = self.motors[ids]
        carried = load0_nm + mo["b_load"] * omega0_rad_s  # the torque the shaft passes to the load
        volt = super().initial_state(ids, omega0_rad_s, carried, out)
        out[:, S_WL] = omega0_rad_s
        out[:, S_PH] = carried / mo["k_shaft"]
        return volt

    @staticmethod
    def load_speed_rad_s(s: np.ndarray) -> np.ndarray:
        return s[:, S_WL]

    @staticmethod
    def twist_rad(s: np.ndarray) -> np.ndarray:
        """The shaft's twist, motor angle minus load angle [rad]."""
        return s[:, S_PH]

    @staticmethod
    def row_values(r: list[float]) -> dict[str, float]:
        """As the DC motor's (``speed`` is the motor's), plus ``load_speed`` [rad/s] and ``twist`` [rad]."""
        return {**DCMotor.row_values(r), "load_speed": r[S_WL], "twist": r[S_PH]}


__all__ = ["TwoMassDrive", "TwoMassParams", "continuous_matrices", "discrete_matrices", "zoh_coefficients"]
