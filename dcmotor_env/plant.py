"""Exact zero-order-hold discretisation of the DC motor.

State x = (i [A], w [rad/s]), inputs u = (V [V], T_L [N m]) held constant over one step of ``dt``:
``x[k+1] = Ad x[k] + Bd u[k]`` with ``[[Ad, Bd], [0, I]] = expm([[A, B], [0, 0]] dt)``. This is exact for a
piecewise-constant input, unlike forward Euler, which at dt = 1e-4 s is unstable for much of the paper's
gain box (docs/model.md, "Exact zero-order-hold integration, and why").
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.linalg

from dcmotor_env.params import MotorParams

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
