"""``simulate``: the functional entry point (one scenario; constant, scheduled or batched gains)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal

import numpy as np

from dcmotor_env import metrics as mt
from dcmotor_env.batch import STATS_LEVELS, MotorBatch
from dcmotor_env.params import MotorParams, PlantConfig, get_preset
from dcmotor_env.scenario import Scenario, as_scenario

Record = Literal["substep", "control", "none"]


@dataclass(eq=False)
class SimResult:
    """Traces and summary of a simulation. Trace arrays are (n,) or, batched, (B, n).

    ``t_s[0]`` is the time of the state after the first recorded interval (1e-4 s for ``record="substep"``,
    0.01 s for ``"control"``); the initial state (steady state at omega0) is not in the traces.
    ``features`` (..., n_steps, 3) are the paper's PID features (e [rad/s], integral of e [rad],
    de/dt [rad/s^2]) seen at each 0.01 s decision; ``gains`` (..., n_steps, 3) are the gains applied (a
    read-only broadcast view when they were constant).
    """

    scenario: Scenario | list[Scenario]
    plant: PlantConfig
    t_s: np.ndarray
    omega_rpm: np.ndarray
    current_a: np.ndarray
    voltage_v: np.ndarray
    setpoint_rpm: np.ndarray
    load_torque_nm: np.ndarray
    gains: np.ndarray
    features: np.ndarray | None
    objective: float | np.ndarray
    diverged: bool | np.ndarray
    weights: tuple[float, float, float, float] = field(default=(1.0, 1.0, 1.0, 1.0))
    batch: bool = False
    _batch: MotorBatch | None = field(default=None, repr=False)

    @cached_property
    def segments(self) -> list[dict[str, Any]] | list[list[dict[str, Any]]]:
        """Per set-point segment metrics (a list per motor when batched); built on first access."""
        mb = self._batch
        if mb is None or mb.level != STATS_LEVELS["full"]:
            raise RuntimeError('metrics need simulate(..., stats="full")')
        segs = [mb.segment_metrics(b) for b in range(mb.n)]
        return segs if self.batch else segs[0]

    @cached_property
    def metrics(self) -> dict[str, Any] | list[dict[str, Any]]:
        """``metrics.aggregate`` of the segments (one dict, or a list when batched)."""
        segs = self.segments if self.batch else [self.segments]
        mets = [mt.aggregate(s) for s in segs]  # type: ignore[arg-type]
        return mets if self.batch else mets[0]


def _gain_schedule(gains: Any, n_b: int, n_steps: int, batch: bool) -> tuple[np.ndarray, bool]:
    """(B, n_steps, 3) schedule (a broadcast view for constant gains) and whether it is constant."""
    try:
        g = np.asarray(gains, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"gains = {gains!r}: must be numbers (Kp, Ki, Kd), as an array") from None
    constant = g.shape in ((3,),) or (batch and g.ndim == 2)
    ok_shapes = "(B, 3) or (B, n_steps, 3)" if batch else f"(3,) or (n_steps={n_steps}, 3)"
    if batch:
        if g.ndim == 2 and g.shape[1] == 3:
            g = np.broadcast_to(g[:, None, :], (g.shape[0], n_steps, 3))
        elif not (g.ndim == 3 and g.shape[1:] == (n_steps, 3)):
            raise ValueError(f"gains of shape {g.shape}: with batch=True must be {ok_shapes}")
        if n_b not in (1, g.shape[0]):
            raise ValueError(f"gains has {g.shape[0]} rows but {n_b} scenarios were given")
    else:
        if g.shape == (3,):
            g = np.broadcast_to(g, (n_steps, 3))
        elif g.shape != (n_steps, 3):
            raise ValueError(f"gains of shape {g.shape}: must be {ok_shapes}")
        g = g[None]
    if not np.all(np.isfinite(g)):
        raise ValueError("gains must be finite (no NaN or inf)")
    return g, constant


def _profile_trace(p: Sequence[tuple[float, float]], substeps: np.ndarray, dt: float) -> np.ndarray:
    starts = np.array([round(t / dt) for t, _ in p])
    vals = np.array([x for _, x in p])
    return vals[np.searchsorted(starts, substeps, side="right") - 1]


def simulate(
    scenario: Scenario | Mapping[str, Any] | str | Sequence[Scenario | Mapping[str, Any]],
    gains: Any,
    preset: str | PlantConfig = "paper",
    batch: bool = False,
    record: Record = "substep",
    *,
    weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
    motor_params: Sequence[MotorParams] | None = None,
    features: bool = True,
    stats: str = "full",
    noise_seed: int = 0,
) -> SimResult:
    """Simulate the PID-controlled motor on ``scenario`` with ``gains`` (Kp, Ki, Kd).

    ``gains``: (3,) constant, (n_steps, 3) one row per 0.01 s, or with ``batch=True`` (B, 3) or
    (B, n_steps, 3), for one scenario or a list of B scenarios of equal duration. ``record``:
    ``"substep"`` samples every 1e-4 s, ``"control"`` only at the 0.01 s boundaries, ``"none"`` keeps no
    trace (metrics are streamed in the kernel either way). ``features=False`` with constant gains runs the
    whole horizon in one kernel call. ``motor_params``: per-motor constants (batch only).
    ``stats="objective"`` streams only the eq.-21 terms (faster; ``metrics`` is then unavailable).
    ``noise_seed`` seeds the speed-sensor noise of a plant that has some (motor b's stream depends only
    on (noise_seed, b)).
    """
    plant = get_preset(preset)
    w = mt.check_weights(weights)
    if batch and not isinstance(scenario, (Scenario, Mapping, str)):
        scens = [as_scenario(s) for s in scenario]
        if not scens:
            raise ValueError("scenario list is empty")
    else:
        scens = [as_scenario(scenario)]  # type: ignore[arg-type]
    grids = {s.grid(plant) for s in scens}
    if len(grids) != 1:
        raise ValueError("batched scenarios must share one duration_s")
    sc0 = scens[0]
    (n_steps, n_sub), per = grids.pop(), plant.substeps_per_control
    sched, constant = _gain_schedule(gains, len(scens), n_steps, batch)
    n_b = sched.shape[0] if batch else 1
    if len(scens) == 1 and n_b > 1:
        scens = scens * n_b
    if motor_params is not None and len(motor_params) != n_b:
        raise ValueError(f"motor_params has {len(motor_params)} entries for {n_b} motors")
    if motor_params is not None:
        bad = [i for i, m in enumerate(motor_params) if not isinstance(m, MotorParams)]
        if bad:
            raise ValueError(
                f"motor_params[{bad[0]}] = {motor_params[bad[0]]!r}: must be a dcmotor_env.MotorParams"
            )
    if record not in ("substep", "control", "none"):
        raise ValueError(f"record = {record!r}: must be 'substep', 'control' or 'none'")

    if stats not in ("full", "objective"):
        raise ValueError(f"stats = {stats!r}: must be 'full' or 'objective'")
    mb = MotorBatch(plant, n_b, stats=stats)
    keys = None
    if mb.noisy:
        keys = np.array(
            [
                np.random.SeedSequence(noise_seed, spawn_key=(b,)).generate_state(1, np.uint64)[0]
                for b in range(n_b)
            ]
        )
    mb.reset(scens, motor_params=motor_params, noise_keys=keys)
    rec_every = 1 if record == "substep" else per
    n_rec = 0 if record == "none" else n_sub // rec_every
    rec = np.zeros((3, n_b, n_rec)) if n_rec else None
    feats = np.empty((n_b, n_steps, 3)) if features else None
    if constant and not features:
        mb.advance(np.ascontiguousarray(sched[:, 0, :]), n_sub, rec, rec_every)
    else:
        for c in range(n_steps):
            if feats is not None:
                feats[:, c] = mb.features()
            mb.advance(np.ascontiguousarray(sched[:, c, :]), per, rec, rec_every)

    dt = plant.dt_s
    t = (np.arange(n_rec) + 1) * rec_every * dt
    # the set-point and load in force while each recorded sample's last substep ran
    j = (np.arange(n_rec) + 1) * rec_every - 1
    sp = np.array([_profile_trace(s.setpoint_profile, j, dt) for s in scens]).reshape(n_b, n_rec)
    tl = np.array([_profile_trace(s.load_profile, j, dt) for s in scens]).reshape(n_b, n_rec)
    obj = mb.objective(w)
    div = mb.diverged.copy()
    rec_arr = rec if rec is not None else np.zeros((3, n_b, 0))

    def pick(a: np.ndarray) -> np.ndarray:
        return a if batch else a[0]

    return SimResult(
        scenario=scens if batch else sc0,
        plant=plant,
        t_s=t,
        omega_rpm=pick(rec_arr[0]),
        current_a=pick(rec_arr[1]),
        voltage_v=pick(rec_arr[2]),
        setpoint_rpm=pick(sp),
        load_torque_nm=pick(tl),
        gains=pick(sched),
        features=None if feats is None else pick(feats),
        objective=obj if batch else float(obj[0]),
        diverged=div if batch else bool(div[0]),
        weights=w,
        batch=batch,
        _batch=mb,
    )
