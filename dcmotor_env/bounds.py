"""The time-optimal bound of a step: the fastest admissible transfer to the set-point, as a reference.

For a scenario on a plant with a supply limit, ``time_optimal`` finds the minimum-time transfer of the motor
from its steady state at omega0 (under the load at t = 0) to the steady state at the set-point, then holds
it there: the voltage is piecewise constant over intervals of ``dt_s`` (the plant's 1e-4 s substep by
default), ``|V| <= voltage_limit_v``, ``|i| <= current_limit_a`` and the speed stays between omega0 and the
set-point (no overshoot), with perfect knowledge of the state. It is a linear program on the exact
zero-order-hold discretisation (``plant.discrete_matrices``), solved by HiGHS; the number of intervals N is
the least for which it is feasible (bisection; feasibility is monotone in N, since a transfer in N
intervals followed by one interval of the holding voltage is one in N + 1).

Like the plant's own current regulator (``PlantConfig``), the current and speed constraints hold at the
samples (the end of every interval), where the metrics see the trajectory. Eq. 21 of the result is a
reference for controllers, not a lower bound on it: eq. 21 is not what the transfer minimises (a response
that overshoots can enter the rise band sooner).

A piecewise-constant profile is bounded segment by segment: each segment starts from the steady state of
the previous set-point under the previous load (where a transfer that reached and held it leaves the
motor), the new load applies from the change, and the objective is the mean of the segments' eq. 21 (as
``metrics.episode_objective``). That needs every load change to fall on a set-point change.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dcmotor_env import metrics as mt
from dcmotor_env.params import RAD_S_PER_RPM, RPM_PER_RAD_S, MotorParams, PlantConfig, get_preset
from dcmotor_env.plant import discrete_matrices
from dcmotor_env.scenario import Scenario, as_scenario

#: HiGHS's primal feasibility tolerance on the LP's scaled rows (voltage / V limit, current / I limit,
#: speed / step size): the transfer's end state is within about this fraction of the step of the target
FEASIBILITY_TOL = 1e-9
#: a change time within this many intervals of a whole number of ``dt_s`` counts as on the grid (as
#: ``Scenario`` checks its own)
_GRID_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class TimeOptimal:
    """The time-optimal trajectory of a scenario, sampled at ``t_s`` = dt, 2 dt, ..., duration [s].

    ``omega_rpm`` [rpm] and ``current_a`` [A] are the state at each sample, ``voltage_v`` [V] the voltage
    held over the interval ending there (the kernel's convention): the transfer, then the holding voltage
    to the end. ``transfer_time_s`` [s]: the minimum transfer time (the sum over the segments of a
    profile); ``transfer_times_s``: each segment's, from its start. ``metrics``: ``metrics.aggregate`` of
    the segments' ``segment_metrics`` (for a step, ``step_metrics`` of the trace); ``objective``: eq. 21
    (the mean over the segments). The arrays are read-only.
    """

    t_s: np.ndarray
    omega_rpm: np.ndarray
    current_a: np.ndarray
    voltage_v: np.ndarray
    transfer_time_s: float
    transfer_times_s: tuple[float, ...]
    metrics: dict[str, Any]
    objective: float
    dt_s: float


@dataclass(frozen=True)
class _Segment:
    start: int  # first interval of the segment (index into the trace)
    stop: int  # one past its last interval
    setpoint_rad_s: float
    load_nm: float


def _steady(p: MotorParams, omega_rad_s: float, load_nm: float) -> np.ndarray:
    """(i [A], w [rad/s]) of the steady state at ``omega`` under ``load``."""
    return np.array([p.steady_current_a(omega_rad_s, load_nm), omega_rad_s])


def _grid_index(t_s: float, dt_s: float, what: str) -> int:
    r = t_s / dt_s
    if abs(r - round(r)) > _GRID_TOL:
        raise ValueError(f"{what} = {t_s!r} s is not on the dt_s = {dt_s!r} s grid")
    return round(r)


def _segments(scenario: Scenario, dt_s: float, n_total: int) -> list[_Segment] | None:
    """The set-point segments on the ``dt_s`` grid; None if the load changes where the set-point does not."""
    sp = [(_grid_index(t, dt_s, "Scenario.setpoint_rpm change"), x) for t, x in scenario.setpoint_profile]
    load_changes = {_grid_index(t, dt_s, "Scenario.load_torque_nm change") for t, _ in scenario.load_profile}
    if not load_changes <= {k for k, _ in sp}:
        return None
    stops = [k for k, _ in sp[1:]] + [n_total]
    return [
        _Segment(k, stop, x * RAD_S_PER_RPM, scenario.load_at(t))
        for (k, x), stop, (t, _) in zip(sp, stops, scenario.setpoint_profile, strict=True)
    ]


class _TransferLP:
    """Feasibility LPs of the transfer ``x0 -> target`` in n intervals under a constant ``load``.

    Variables, scaled to order 1: u_k = V_k / V_max (k < n), then i_k / i_scale and (w_k - lo) / (hi - lo)
    for k = 1..n; the dynamics are equality rows, one per state and interval. This banded form has O(n)
    nonzeros; the form with the states eliminated (x_k affine in the voltages) has O(n^2) dense ones and
    was slower in HiGHS already at n = 200 (47 ms against 19 ms), and could not reach the longest caps.
    The trajectory is re-simulated from the voltages anyway (``_simulate``), so the states' rows only have
    to be satisfied to the solver's tolerance.
    """

    def __init__(
        self,
        ad: np.ndarray,
        bd: np.ndarray,
        x0: np.ndarray,
        target: np.ndarray,
        load_nm: float,
        plant: PlantConfig,
    ) -> None:
        self.ad, self.bv, self.bt = ad, bd[:, 0], bd[:, 1]
        self.x0, self.target, self.load = x0, target, load_nm
        self.vmax, self.imax = plant.vmax, plant.imax
        # without a current limit the current is still bounded by about (V_max + Ke |w|) / Ra: scale by that
        self.ci = self.imax if math.isfinite(self.imax) else plant.vmax / plant.motor.ra
        self.lo, self.hi = sorted((float(x0[1]), float(target[1])))
        self.cw = self.hi - self.lo

    def solve(self, n: int, least_iae: bool = False) -> np.ndarray | None:
        """The voltages [V] (n,) of a feasible transfer in ``n`` intervals, or None if there is none (or
        HiGHS cannot decide: the N found is then the least it certifies). ``least_iae``: the feasible one
        whose samples are nearest the set-point in sum (its IAE; linear, as the speed never passes it)."""
        import scipy.optimize
        import scipy.sparse

        # imported here: scipy.optimize would add ~0.1 s to ``import dcmotor_env``
        ad, bv, bt, ci, cw, lo = self.ad, self.bv, self.bt, self.ci, self.cw, self.lo
        k = np.arange(n)
        u, p, z = k, n + k, 2 * n + k  # columns of u_k, and of i_{k+1}, w_{k+1}
        ri, rw = 2 * k, 2 * k + 1  # rows of interval k: current, speed
        # row i (/ ci): i_{k+1} - ad00 i_k - ad01 w_k - bv0 V_k = bt0 T_L; row w (/ cw) alike
        rows = [ri, rw, ri, rw, ri[1:], ri[1:], rw[1:], rw[1:]]
        cols = [p, z, u, u, p[:-1], z[:-1], p[:-1], z[:-1]]
        vals = [
            np.ones(n),
            np.ones(n),
            np.full(n, -bv[0] * self.vmax / ci),
            np.full(n, -bv[1] * self.vmax / cw),
            np.full(n - 1, -ad[0, 0]),
            np.full(n - 1, -ad[0, 1] * cw / ci),
            np.full(n - 1, -ad[1, 0] * ci / cw),
            np.full(n - 1, -ad[1, 1]),
        ]
        a_eq = scipy.sparse.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(2 * n, 3 * n)
        )
        # the right-hand sides: the load, the offset lo of the speed variable, and x0 for interval 0
        b_i = np.full(n, (bt[0] * self.load + ad[0, 1] * lo) / ci)
        b_w = np.full(n, (bt[1] * self.load + (ad[1, 1] - 1.0) * lo) / cw)
        b_i[0] = (bt[0] * self.load + ad[0] @ self.x0) / ci
        b_w[0] = (bt[1] * self.load + ad[1] @ self.x0 - lo) / cw
        b_eq = np.empty(2 * n)
        b_eq[0::2], b_eq[1::2] = b_i, b_w
        ib = self.imax / ci
        bounds = np.empty((3 * n, 2))
        bounds[:n] = (-1.0, 1.0)
        bounds[n : 2 * n] = (-ib, ib)
        bounds[2 * n :] = (0.0, 1.0)  # between omega0 and the set-point: no overshoot
        bounds[2 * n - 1] = self.target[0] / ci  # the end state is the set-point's steady state
        bounds[3 * n - 1] = (self.target[1] - lo) / cw
        cost = np.zeros(3 * n)
        if least_iae:  # sum of |w_k - sp| / cw: the speed variable's distance to its set-point end
            cost[2 * n :] = -1.0 if self.target[1] == self.hi else 1.0
        res = scipy.optimize.linprog(
            cost,
            A_eq=a_eq,
            b_eq=b_eq,
            bounds=bounds,
            method="highs",
            # presolve only costs here (5x at n = 4096): the rows are already as reduced as they get
            options={"primal_feasibility_tolerance": FEASIBILITY_TOL, "presolve": False},
        )
        if res.status != 0:  # 2: infeasible; 4: numerical trouble, at the edge of feasibility
            if res.status not in (2, 4):
                raise RuntimeError(
                    f"time-optimal LP ({n} intervals): HiGHS status {res.status}: {res.message}"
                )
            return None
        return np.clip(res.x[:n], -1.0, 1.0) * self.vmax


def _min_transfer(lp: _TransferLP, cap: int) -> np.ndarray | None:
    """The voltages of the shortest feasible transfer in at most ``cap`` intervals (None: none). The start
    is not the target, so 0 intervals are infeasible; the upper bound grows geometrically from 1."""
    lo, hi = 0, 1
    best = lp.solve(hi) if cap >= 1 else None
    while best is None:
        if hi >= cap:
            return None
        lo, hi = hi, min(2 * hi, cap)
        best = lp.solve(hi)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        v = lp.solve(mid)
        if v is None:
            lo = mid
        else:
            hi, best = mid, v
    # the minimum-time transfer is not unique; the least-IAE one makes the trajectory (and eq. 21) definite
    canonical = lp.solve(hi, least_iae=True)
    return best if canonical is None else canonical


def _simulate(
    ad: np.ndarray, bd: np.ndarray, x0: np.ndarray, volt: np.ndarray, load: np.ndarray
) -> np.ndarray:
    """States (n, 2) after each interval of the exact ZOH recursion ``x <- Ad x + Bd (V, T_L)``."""
    a00, a01, a10, a11 = (float(x) for x in ad.ravel())
    b00, b01, b10, b11 = (float(x) for x in bd.ravel())
    i, w = float(x0[0]), float(x0[1])
    out = np.empty((volt.size, 2))
    for k, (v, tl) in enumerate(zip(volt.tolist(), load.tolist(), strict=True)):  # plain floats: fast
        i, w = a00 * i + a01 * w + b00 * v + b01 * tl, a10 * i + a11 * w + b10 * v + b11 * tl
        out[k, 0], out[k, 1] = i, w
    return out


def time_optimal(
    scenario: Scenario | Mapping[str, Any] | str | int,
    plant: PlantConfig | str,
    *,
    dt_s: float | None = None,
    weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
) -> TimeOptimal | None:
    """The minimum-time transfer of ``scenario`` on ``plant``'s motor within its drive's limits (module doc).

    ``dt_s`` [s]: the length of the intervals over which the voltage is constant (default: the plant's
    substep ``plant.dt_s``); the scenario's duration and changes must be on its grid. ``weights``: eq. 21's.

    None where the bound is undefined: no supply limit (the minimum time is then 0); a plant type other
    than the DC motor (the LP models its two states only: not the two-mass drive); a set-point whose
    steady state needs more than the supply or current limit; a transfer that cannot finish before the
    segment ends; a load that changes where the set-point does not.
    """
    plant = get_preset(plant)
    sc = as_scenario(scenario)
    w = mt.check_weights(weights)
    if plant.voltage_limit_v is None or not isinstance(plant.motor, MotorParams):
        return None
    dt = plant.dt_s if dt_s is None else float(dt_s)
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt_s = {dt_s!r}: must be a finite number > 0")
    n_total = _grid_index(sc.duration_s, dt, "Scenario.duration_s")
    segments = _segments(sc, dt, n_total)
    if segments is None:
        return None
    p = plant.motor  # a MotorParams (checked above)
    for s in segments:
        i_ss = p.steady_current_a(s.setpoint_rad_s, s.load_nm)
        if abs(p.steady_voltage_v(s.setpoint_rad_s, s.load_nm)) > plant.vmax or abs(i_ss) > plant.imax:
            return None
    ad, bd = discrete_matrices(p, dt)
    volt = np.empty(n_total)
    load = np.empty(n_total)
    x = _steady(p, sc.omega0_rpm * RAD_S_PER_RPM, segments[0].load_nm)  # the state at the segment's start
    start = x
    transfers: list[float] = []
    states: list[np.ndarray] = []
    for s in segments:
        target = _steady(p, s.setpoint_rad_s, s.load_nm)
        load[s.start : s.stop] = s.load_nm
        n = 0
        if not np.array_equal(start, target):
            if start[1] == target[1]:  # the speed pinned while the current must change: impossible
                return None
            v = _min_transfer(_TransferLP(ad, bd, start, target, s.load_nm, plant), s.stop - s.start)
            if v is None:
                return None
            n = v.size
            volt[s.start : s.start + n] = v
        volt[s.start + n : s.stop] = p.steady_voltage_v(s.setpoint_rad_s, s.load_nm)
        transfers.append(n * dt)
        # the trajectory itself is re-simulated from its voltages (from the state reached, which is the
        # steady state to within the LP's tolerance); the next segment's LP starts from the exact one
        xs = _simulate(ad, bd, x, volt[s.start : s.stop], load[s.start : s.stop])
        x, start = xs[-1], target
        states.append(xs)
    xs = np.concatenate(states)
    t = (np.arange(n_total) + 1) * dt
    omega = xs[:, 1] * RPM_PER_RAD_S
    current = xs[:, 0]
    segs = mt.segment_metrics(
        t,
        omega,
        sc.setpoint_profile,
        sc.omega0_rpm,
        plant.ess_window_s,
        voltage_v=volt,
        current_a=current,
    )
    for a in (t, omega, current, volt):
        a.setflags(write=False)
    return TimeOptimal(
        t_s=t,
        omega_rpm=omega,
        current_a=current,
        voltage_v=volt,
        transfer_time_s=float(sum(transfers)),
        transfer_times_s=tuple(transfers),
        metrics=mt.aggregate(segs),
        objective=mt.episode_objective(segs, w),
        dt_s=dt,
    )


def time_optimal_objectives(
    scenarios: Sequence[Scenario | Mapping[str, Any] | str | int],
    plant: PlantConfig | str,
    weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
) -> np.ndarray:
    """Eq. 21 of each scenario's time-optimal trajectory (``time_optimal``); NaN where it is undefined."""
    out = np.full(len(scenarios), np.nan)
    for k, s in enumerate(scenarios):
        r = time_optimal(s, plant, weights=weights)
        if r is not None:
            out[k] = r.objective
    return out


__all__ = ["FEASIBILITY_TOL", "TimeOptimal", "time_optimal", "time_optimal_objectives"]
