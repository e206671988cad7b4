"""An independent reference of the plant and the paper's discrete PID law, for validation.

It integrates the continuous motor ODE with scipy's ``solve_ivp`` between controller samples (the voltage
held constant over each 1e-4 s step) and evaluates the control law in plain Python from
docs/paper.md, "Controller", sharing no code with the kernel.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

RPM = 60.0 / (2.0 * np.pi)

PAPER = {"ra": 0.027, "la": 0.002, "ke": 0.0382, "kt": 0.0382, "j": 5e-5, "b": 5e-3}

#: A set-point [rpm] or load [N m]: a constant, or a function of time [s].
Signal = float | Callable[[float], float]


def rhs(p: dict[str, float], v: float, tl: float) -> Callable[[float, np.ndarray], np.ndarray]:
    def f(_t: float, x: np.ndarray) -> np.ndarray:
        i, w = x[0], x[1]
        di = (v - p["ra"] * i - p["ke"] * w) / p["la"]
        dw = (p["kt"] * i - tl - p["b"] * w) / p["j"]
        # energy accumulators: electrical input, copper loss, viscous loss, load work; shaft angle
        return np.array([di, dw, v * i, p["ra"] * i * i, p["b"] * w * w, tl * w, w])

    return f


def _step(p: dict[str, float], v: float, tl: float, t: float, dt: float, x: np.ndarray, rtol: float):  # type: ignore[no-untyped-def]
    return solve_ivp(rhs(p, v, tl), (t, t + dt), x, method="DOP853", rtol=rtol, atol=1e-12, dense_output=True)


def current_capped_voltage(
    p: dict[str, float], v: float, tl: float, t: float, dt: float, x: np.ndarray, imax: float, rtol: float
) -> float:
    """``v``, or the voltage that ends the substep with |i| = imax if ``v`` would end it beyond: found by
    bracketing and root finding on the integrated ODE (no use of the discretisation)."""

    def i_end(u: float) -> float:
        return float(_step(p, u, tl, t, dt, x, rtol).y[0, -1])

    i_v = i_end(v)
    if abs(i_v) <= imax:
        return v
    target = imax if i_v > imax else -imax
    lo, hi = (-1.0e6, v) if i_v > imax else (v, 1.0e6)
    return float(brentq(lambda u: i_end(u) - target, lo, hi, xtol=1e-12, rtol=1e-14))


def options_of(plant: Any) -> dict[str, Any]:
    """``closed_loop``'s options for a ``PlantConfig`` (its motor and drive): the reference reads the
    plant's settings, never the kernel's code."""
    m = plant.motor
    return {
        "p": {"ra": m.ra, "la": m.la, "ke": m.ke, "kt": m.kt, "j": m.j, "b": m.b},
        "dt": plant.dt_s,
        "vmax": plant.voltage_limit_v,
        "anti_windup": plant.anti_windup,
        "imax": plant.current_limit_a,
        "derivative_on": plant.derivative_on,
        "tau": plant.derivative_filter_tau_s,
        "bumpless": plant.bumpless_start,
        "counts_per_rev": plant.encoder_counts_per_rev,
    }


def closed_loop(
    w0_rpm: float,
    sp_rpm: Signal,
    tl_nm: Signal,
    gains: Sequence[float],
    n_sub: int,
    dt: float = 1e-4,
    p: dict[str, float] = PAPER,
    vmax: float | None = None,
    anti_windup: bool = False,
    rtol: float = 1e-10,
    *,
    imax: float | None = None,
    derivative_on: str = "error",
    tau: float = 0.0,
    bumpless: bool = False,
    counts_per_rev: int = 0,
    noise_rad_s: Sequence[float] | None = None,
    peak_current: list[float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Returns per substep (state after it): w [rpm], i [A], V [V], energies (4,) at the end.

    The drive options mirror ``PlantConfig``'s (docs/model.md): ``imax`` the current limit [A],
    ``derivative_on`` "error" or "measurement", ``tau`` the derivative filter [s], ``bumpless`` the
    integral preloaded to hold the steady voltage, ``counts_per_rev`` an encoder counted over each
    substep (the angle integrated as an ODE state), ``noise_rad_s`` the sensor noise sample of each
    substep. ``peak_current``, if given, receives the largest |i| seen inside any substep (dense output).
    """
    sp_f = sp_rpm if callable(sp_rpm) else (lambda _t: sp_rpm)
    tl_f = tl_nm if callable(tl_nm) else (lambda _t: tl_nm)
    kp, ki, kd = gains
    w = w0_rpm / RPM
    i = (tl_f(0.0) + p["b"] * w) / p["kt"]
    x = np.array([i, w, 0.0, 0.0, 0.0, 0.0, 0.0])
    v_hold = p["ra"] * i + p["ke"] * w
    integ = v_hold / ki if bumpless and ki > 0 else 0.0
    a = tau / (tau + dt)
    per_count = 2.0 * np.pi / counts_per_rev if counts_per_rev else 0.0
    count_prev = np.floor(-w * dt / per_count) if counts_per_rev else 0.0
    d_in_prev = None
    dfilt = 0.0
    ws, cs, vs = [], [], []
    for k in range(n_sub):
        t = k * dt
        if counts_per_rev:
            count = np.floor(x[6] / per_count)
            y = (count - count_prev) * per_count / dt
            count_prev = count
        else:
            y = x[1]
        if noise_rad_s is not None:
            y += noise_rad_s[k]
        e = sp_f(t) / RPM - y
        d_in = -y if derivative_on == "measurement" else e
        raw = 0.0 if d_in_prev is None else (d_in - d_in_prev) / dt
        dfilt = a * dfilt + (1.0 - a) * raw
        d_in_prev = d_in
        cand = integ + e * dt
        tl = tl_f(t)

        def limited(u: float, tl: float = tl, t: float = t, x: np.ndarray = x) -> float:
            if imax is not None:
                u = current_capped_voltage(p, u, tl, t, dt, x, imax, rtol)
            if vmax is not None:
                u = min(max(u, -vmax), vmax)
            return u

        v_raw = kp * e + ki * cand + kd * dfilt
        v = limited(v_raw)
        if anti_windup and v != v_raw:
            cand = integ
            v = limited(kp * e + ki * cand + kd * dfilt)
        integ = cand
        sol = _step(p, v, tl, t, dt, x, rtol)
        if peak_current is not None:
            inside = sol.sol(np.linspace(t, t + dt, 21))[0]
            peak_current.append(float(np.max(np.abs(inside))))
        x = sol.y[:, -1]
        ws.append(x[1] * RPM)
        cs.append(x[0])
        vs.append(v)
    return np.array(ws), np.array(cs), np.array(vs), x[2:6]
