"""Exact zero-order-hold discretisation of the DC motor.

State x = (i [A], w [rad/s]), inputs u = (V [V], T_L [N m]) held constant over one step of ``dt``:
``x[k+1] = Ad x[k] + Bd u[k]`` with ``[[Ad, Bd], [0, I]] = expm([[A, B], [0, 0]] dt)``. This is exact for a
piecewise-constant input, unlike forward Euler, which at dt = 1e-4 s is unstable for much of the paper's
gain box (docs/model.md, "Exact zero-order-hold integration, and why").

The closed-loop stability test below applies to every plant type: another type's parameters give their
discretisation through ``linear_model(dt)`` (the two-mass drive: ``dcmotor_env.two_mass``).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np
import scipy.linalg

from dcmotor_env.params import MotorParams, PlantConfig

#: a plant type's parameters (``MotorParams``, or ``dcmotor_env.two_mass.TwoMassParams``, which is not
#: imported here: that module imports this one)
Params = Any

#: Layout of one row of discrete coefficients used by the kernel: (Ad, Bd) of (i, w), then the exact shaft
#: angle increment over the step, ``theta[k+1] - theta[k] = c1 i + c2 w + cv V + ct T_L`` (the encoder).
COEF_NAMES = ("a11", "a12", "a21", "a22", "bv1", "bv2", "bt1", "bt2", "th_i", "th_w", "th_v", "th_t")
NCOEF = len(COEF_NAMES)


def continuous_matrices(p: MotorParams) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of dx/dt = A x + B u, x = (i, w), u = (V, T_L)."""
    a = np.array([[-p.ra / p.la, -p.ke / p.la], [p.kt / p.j, -p.b / p.j]])
    b = np.array([[1.0 / p.la, 0.0], [0.0, -1.0 / p.j]])
    return a, b


@lru_cache(maxsize=256)
def _zoh(p: MotorParams, dt: float) -> tuple[float, ...]:
    a, b = continuous_matrices(p)
    m = np.zeros((4, 4))
    m[:2, :2] = a
    m[:2, 2:] = b
    e = scipy.linalg.expm(m * dt)
    ad, bd = e[:2, :2], e[:2, 2:]
    # the angle (d theta / dt = w) from the augmented system (i, w, theta), inputs (V, T_L); Ad and Bd
    # above stay those of the 4 x 4 exponential, bit for bit (the 5 x 5 one differs in the last ulp)
    m5 = np.zeros((5, 5))
    m5[:2, :2] = a
    m5[2, 1] = 1.0
    m5[:2, 3:] = b
    th = scipy.linalg.expm(m5 * dt)[2]
    return (
        ad[0, 0], ad[0, 1], ad[1, 0], ad[1, 1], bd[0, 0], bd[1, 0], bd[0, 1], bd[1, 1],
        th[0], th[1], th[3], th[4],
    )  # fmt: skip


def zoh_coefficients(p: MotorParams, dt: float) -> np.ndarray:
    """The kernel's coefficient row (``COEF_NAMES``), computed once per (params, dt) and cached."""
    return np.array(_zoh(p, float(dt)), dtype=np.float64)


def discrete_matrices(p: MotorParams, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(Ad, Bd) of the exact ZOH discretisation."""
    c = _zoh(p, float(dt))
    return np.array([[c[0], c[1]], [c[2], c[3]]]), np.array([[c[4], c[6]], [c[5], c[7]]])


# Closed-loop stability of constant gains. The PID law of the kernel, linearised (limits not binding, the
# encoder unquantised, no noise), is x[k+1] = (M0 + b c(g)^T) x[k] on the state
# (plant state, y, integral[k-1], din[k-1], D[k-1]) with the plant state (i, w) for the DC motor and
# y the measured speed (= w without an encoder), and c(g) = Kp c_p + Ki c_i + Kd c_d. By the matrix
# determinant lemma the characteristic polynomial is then affine in the gains,
# p(z; g) = p0(z) - sum_j g_j q_j(z), so a whole population is tested with one matrix product and the
# Schur-Cohn recursion; on a plant without limits this is exact.

#: Ki below this is judged as Ki = 0: the integral's pole is then within rounding of z = 1 (it moves inside
#: the unit circle for any Ki > 0), which no test on rounded coefficients can place; such an integral
#: (1e-4 V per rad of accumulated error) does nothing within any horizon here
KI_NEGLIGIBLE = 1e-4


def linear_model(p: Params, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, int]:
    """The plant's exact ZOH over ``dt`` as the closed-loop test reads it: (Ad, the voltage's column of Bd,
    the shaft angle's increment per state and per volt, the index of the speed the PID measures)."""
    if not isinstance(p, MotorParams):
        return p.linear_model(dt)  # another plant type (its parameters know its discretisation)
    c = _zoh(p, float(dt))
    return np.array([[c[0], c[1]], [c[2], c[3]]]), np.array([c[4], c[5]]), np.array([c[8], c[9]]), c[10], 1


def _loop_parts(
    p: Params, dt: float, alpha: float, encoder: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ad, bv, th, th_v, w_ = linear_model(p, dt)
    n = ad.shape[0]
    y_, it_, dp_, d_ = range(n, n + 4)
    nz = n + 4
    ys = y_ if encoder else w_
    m0 = np.zeros((nz, nz))
    m0[:n, :n] = ad
    if encoder:  # y[k+1] = (theta[k+1] - theta[k]) / dt
        m0[y_, :n] = th / dt
    m0[it_, it_], m0[it_, ys] = 1.0, -dt  # integral[k] = integral[k-1] + e[k] dt, e = -y
    m0[dp_, ys] = -1.0  # din[k] = e[k] (or -y[k]: the same while the set-point holds)
    m0[d_, d_], m0[d_, ys], m0[d_, dp_] = alpha, -(1.0 - alpha) / dt, -(1.0 - alpha) / dt
    b = np.zeros(nz)
    b[:n] = bv
    if encoder:
        b[y_] = th_v / dt
    cs = np.zeros((3, nz))
    cs[0, ys] = -1.0  # V = Kp e + Ki integral[k] + Kd D[k]
    cs[1, ys], cs[1, it_] = -dt, 1.0
    cs[2] = m0[d_]
    return m0, b, cs


@lru_cache(maxsize=64)
def _charpoly_parts(p: Params, dt: float, alpha: float, encoder: bool) -> tuple[np.ndarray, np.ndarray]:
    m0, b, cs = _loop_parts(p, dt, alpha, encoder)
    p0 = np.poly(m0)
    q = np.stack([p0 - np.poly(m0 + np.outer(b, cs[j])) for j in range(3)])
    return p0, q


def _plant_key(plant: PlantConfig) -> tuple[Params, float, float, bool]:
    return (plant.motor, float(plant.dt_s), float(plant.derivative_alpha), plant.encoder_counts_per_rev > 0)


def closed_loop_matrix(plant: PlantConfig, gains: np.ndarray) -> np.ndarray:
    """(..., n + 4, n + 4) linearised closed-loop matrices of constant ``gains`` (..., 3) on ``plant``: the
    state (the plant's n: i, w for the DC motor; y, integral, previous derivative input, D) over one
    substep."""
    m0, b, cs = _loop_parts(*_plant_key(plant))
    c = np.asarray(gains, dtype=np.float64) @ cs
    return m0 + b[:, None] * c[..., None, :]


def closed_loop_radius(plant: PlantConfig, gains: np.ndarray) -> np.ndarray:
    """Spectral radius per substep of the linearised closed loop of constant ``gains`` (..., 3): below 1
    the loop is stable; above it a mode grows by that factor every ``dt_s`` (eigenvalues, for reports).
    Ki below ``KI_NEGLIGIBLE`` counts as 0, whose integral pole at z = 1 is not the motor's."""
    g, no_i = _negligible_ki(gains)
    m = closed_loop_matrix(plant, g)
    it_ = m.shape[-1] - 3
    m[..., it_, it_] = np.where(no_i, 0.0, 1.0)  # Ki = 0: the integral's own pole is not in the loop
    return np.max(np.abs(np.linalg.eigvals(m)), axis=-1)


def _negligible_ki(gains: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    g = np.array(gains, dtype=np.float64)
    no_i = g[..., 1] < KI_NEGLIGIBLE
    g[..., 1] = np.where(no_i, 0.0, g[..., 1])
    return g, no_i


def closed_loop_stable(plant: PlantConfig, gains: np.ndarray) -> np.ndarray:
    """Whether the linearised closed loop of constant ``gains`` (..., 3) is asymptotically stable (every
    pole strictly inside the unit circle), by the Schur-Cohn test of its characteristic polynomial; on a
    plant type other than the DC motor, by its eigenvalues (``closed_loop_radius``)."""
    if not isinstance(plant.motor, MotorParams):
        # the two-mass drive's polynomial (degree 8) has poles near z = 1 (the integral, the rigid mode,
        # the shaft) that its rounded coefficients cannot place: Schur-Cohn misjudged 1.6 % of random gains
        # with k_shaft = 5 where the eigenvalues are within 1e-14 of 60-digit ones (docs/plant-types.md)
        return closed_loop_radius(plant, gains) < 1.0
    p0, q = _charpoly_parts(*_plant_key(plant))
    g, no_i = _negligible_ki(gains)
    poly = p0 - g @ q  # (..., n + 5), highest power first, monic
    # Ki = 0 (or negligible): the integral is out of the loop and keeps its pole at z = 1, which the motor
    # never sees; replace it by a pole at 0 (z p(z) / (z - 1), synthetic division)
    if np.any(no_i):
        r = poly[no_i]
        quo = np.cumsum(r[..., :-1], axis=-1)  # p(z) / (z - 1) by Horner with root 1
        poly[no_i] = np.concatenate([quo, np.zeros_like(quo[..., :1])], axis=-1)
    stable = np.ones(poly.shape[:-1], dtype=bool)
    with np.errstate(invalid="ignore", divide="ignore"):  # rows already found unstable may turn nan
        for deg in range(poly.shape[-1] - 1, 0, -1):
            a_n, a_0 = poly[..., :1], poly[..., deg : deg + 1]
            stable &= np.abs(a_0[..., 0]) < np.abs(a_n[..., 0])
            red = a_n * poly[..., : deg + 1] - a_0 * poly[..., deg::-1]
            poly = red[..., :deg] / red[..., :1]
    return stable


def limits_free(plant: PlantConfig) -> bool:
    """Whether ``plant`` has neither supply nor current limit: its closed loop is then the linear one that
    ``closed_loop_stable`` tests (with a limit an unstable loop chatters at it instead, bounded)."""
    return plant.vmax == math.inf and plant.imax == math.inf


def unstable_count(plant: PlantConfig, gains: np.ndarray) -> int | None:
    """How many of the constant ``gains`` (N, 3) have an unstable closed loop; None where the test does not
    apply (a plant with limits)."""
    return int(np.sum(~closed_loop_stable(plant, gains))) if limits_free(plant) else None
