"""A batch of B motors with their scenarios and PID state, stepped by the one kernel.

The env is a batch of one, the vector env a batch of N; ``simulate`` and the GA use it for a batch of
gains. This layer only turns scenarios into the kernel's arrays and reads results back.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from dcmotor_env import kernel as kn
from dcmotor_env import metrics as mt
from dcmotor_env.motor import make_plant
from dcmotor_env.params import RAD_S_PER_RPM, RPM_PER_RAD_S, MotorParams, PlantConfig
from dcmotor_env.scenario import Profile, Scenario

if TYPE_CHECKING:
    from dcmotor_env.two_mass import TwoMassParams


def feature_rows(x: np.ndarray, model: Any) -> np.ndarray:
    """(n, 3) features from kernel state rows of plant ``model``: e = sp - y (y: the speed the PID measured
    last, the true speed unless the plant has a sensor model), the PID integral, the PID derivative."""
    f = kn.pid_state(x)
    f[:, 0] -= model.measured_speed_rad_s(kn.plant_state(x))
    return f


def _events(p: Profile, dt: float, scale: float) -> tuple[list[int], list[float]]:
    return [round(t / dt) for t, _ in p], [x * scale for _, x in p]


#: ``"full"``: every metric; ``"objective"``: only what eq. 21 needs (faster: the GA's choice); ``"none"``.
STATS_LEVELS = {"none": kn.STATS_NONE, "objective": kn.STATS_OBJECTIVE, "full": kn.STATS_FULL}


def check_speeds(s: Scenario, plant: PlantConfig) -> None:
    """Refuse a scenario whose initial speed or a set-point is beyond the plant's ``omega_limit_rpm``: the
    run would count as diverged from its start, or be asked for a speed that counts as divergence."""
    lim = plant.omega_limit_rpm
    for field, vals in (("omega0_rpm", [s.omega0_rpm]), ("setpoint_rpm", [x for _, x in s.setpoint_profile])):
        for x in vals:
            if abs(x) > lim:
                raise ValueError(
                    f"Scenario.{field} = {x!r}: |speed| must be <= the plant's omega_limit_rpm = {lim:g}"
                    " (beyond it a run counts as diverged)"
                )


def accepted_substeps(s: Scenario, plant: PlantConfig) -> int:
    """What ``MotorBatch.reset`` checks of a scenario (its speeds, :func:`check_speeds`, and its grid on
    ``plant``, ``Scenario.grid``): its number of simulation steps, or the ``ValueError`` a reset raises."""
    check_speeds(s, plant)
    return s.grid(plant)[1]


class MotorBatch:
    """State, profiles and accumulators of ``n`` motors simulated under one ``PlantConfig``.

    ``motor_params`` may differ per motor (robustness studies; of the plant's type: ``TwoMassParams`` on a
    two-mass drive); the rest of the plant config is shared.
    ``stats`` picks how much the kernel accumulates (``STATS_LEVELS``). ``model`` is the plant the kernel
    runs (``motor.make_plant``: its coefficients, state and substep); the read-outs below go through it
    and the kernel's accessors, never the state's layout.
    """

    def __init__(self, plant: PlantConfig, n: int, *, stats: str = "full") -> None:
        if n < 1:
            raise ValueError(f"n = {n!r}: a batch needs at least one motor")
        if stats not in STATS_LEVELS:
            raise ValueError(f"stats = {stats!r}: must be one of {sorted(STATS_LEVELS)}")
        self.plant = plant
        self.n = n
        self.level = STATS_LEVELS[stats]
        self.stats = self.level > kn.STATS_NONE
        self.model = make_plant(plant, n)
        self.law = kn.law_record(plant)
        self.x = np.zeros((n, kn.state_width(self.model)))
        self.ks = np.zeros((n, kn.NK), dtype=np.int64)
        self.ewm_c = float(self.law[0]["ewm_c"])
        self._kernel = kn.select(self.model, self.law, self.level, n)
        self.gains = np.zeros((n, 3))
        self._alloc_profiles(1, 1)
        self.n_segments = np.ones(n, dtype=np.int64)
        self.n_substeps = np.zeros(n, dtype=np.int64)
        self._no_rec = np.zeros((3, n, 0))
        self.noisy = self.model.noisy
        self._fresh = False  # every motor reset and none advanced since: a start for restart_from

    def _alloc_profiles(self, p: int, q: int) -> None:
        n = self.n
        self.sp_t = np.full((n, p), kn.NEVER, dtype=np.int64)
        self.sp_v = np.zeros((n, p))
        self.tl_t = np.full((n, q), kn.NEVER, dtype=np.int64)
        self.tl_v = np.zeros((n, q))
        self.acc = np.zeros((n, p if self.stats else 0, mt.NACC))

    def _grow(self, p: int, q: int) -> None:
        old = (self.sp_t, self.sp_v, self.tl_t, self.tl_v, self.acc)
        p0, q0 = self.sp_t.shape[1], self.tl_t.shape[1]
        if p <= p0 and q <= q0:
            return
        self._alloc_profiles(max(p, p0), max(q, q0))
        self.sp_t[:, :p0], self.sp_v[:, :p0], self.tl_t[:, :q0], self.tl_v[:, :q0] = old[:4]
        if self.stats:
            self.acc[:, :p0] = old[4]

    def reset(
        self,
        scenarios: Sequence[Scenario],
        idx: np.ndarray | Sequence[int] | None = None,
        motor_params: Sequence[MotorParams] | Sequence[TwoMassParams] | None = None,
        noise_keys: np.ndarray | None = None,
    ) -> None:
        """(Re)start motors ``idx`` (default: all) on ``scenarios``: steady state at omega0, PID at rest.

        ``noise_keys`` (uint64, one per motor) seed the speed-sensor noise when the plant has some
        (default: keys derived from the motor index).
        """
        ids = np.arange(self.n) if idx is None else np.asarray(idx, dtype=np.int64)
        if len(scenarios) != ids.size:
            raise ValueError(f"got {len(scenarios)} scenarios for {ids.size} motors")
        # before any motor is touched: a refused batch keeps its state
        substeps = [accepted_substeps(s, self.plant) for s in scenarios]
        dt = self.plant.dt_s
        self._grow(
            max(len(s.setpoint_profile) for s in scenarios), max(len(s.load_profile) for s in scenarios)
        )
        for j, (b, s) in enumerate(zip(ids, scenarios, strict=True)):
            spt, spv = _events(s.setpoint_profile, dt, RAD_S_PER_RPM)
            tlt, tlv = _events(s.load_profile, dt, 1.0)
            self.sp_t[b] = kn.NEVER
            self.sp_t[b, : len(spt)] = spt
            self.sp_v[b] = 0.0
            self.sp_v[b, : len(spv)] = spv
            self.tl_t[b] = kn.NEVER
            self.tl_t[b, : len(tlt)] = tlt
            self.tl_v[b] = 0.0
            self.tl_v[b, : len(tlv)] = tlv
            self.n_segments[b] = len(spt)
            self.n_substeps[b] = substeps[j]
            if motor_params is not None:
                self.model.set_params([b], [motor_params[j]])
        w0 = np.array([s.omega0_rpm for s in scenarios]) * RAD_S_PER_RPM
        tl0 = self.tl_v[ids, 0]
        if self.noisy:
            if noise_keys is None:
                noise_keys = np.array(
                    [
                        np.random.SeedSequence(0, spawn_key=(int(b),)).generate_state(1, np.uint64)[0]
                        for b in ids
                    ]
                )
            self.model.set_noise_keys(ids, noise_keys)
        x, ks = kn.initial_state(
            self.model, ids, w0, tl0, self.sp_v[ids, 0], self.plant.derivative_on == "measurement"
        )
        self.x[ids] = x
        self.ks[ids] = ks
        self.gains[ids] = 0.0
        if self.stats:
            acc = np.zeros((ids.size, self.acc.shape[1], mt.NACC))
            kn.init_accumulators(acc, self.sp_v[ids], w0, self.ewm_c)
            self.acc[ids] = acc
        # every motor at its reset state: a partial reset keeps a fresh batch fresh
        self._fresh = self._fresh or np.unique(ids).size == self.n

    def restart_from(self, start: MotorBatch, rows: np.ndarray | Sequence[int]) -> None:
        """Restart every motor as a copy of motor ``rows[i]`` of ``start``, a batch of the same plant and
        ``stats`` that was reset and not advanced since: what ``reset`` on those motors' scenarios gives,
        without reading the scenarios again (the GA restarts the same conditions thousands of times;
        reading them was about a third of the labeller's time). Not for a plant with sensor noise, whose
        default noise keys depend on the motor's index (``reset``)."""
        rows = np.asarray(rows, dtype=np.int64)
        if rows.shape != (self.n,):
            raise ValueError(f"got {rows.shape} rows for a batch of {self.n} motors")
        if start.plant != self.plant or start.level != self.level:
            raise ValueError("start must be a batch of the same plant and stats")
        if self.noisy:
            raise ValueError("restart_from cannot keep reset's noise keys, which follow the motor index")
        if not start._fresh:
            raise ValueError("start must be a batch reset on all its motors and not advanced since")
        self.x = start.x[rows]
        self.ks = start.ks[rows]
        self.model = start.model.take(rows)
        self.sp_t, self.sp_v = start.sp_t[rows], start.sp_v[rows]
        self.tl_t, self.tl_v = start.tl_t[rows], start.tl_v[rows]
        self.acc = start.acc[rows]
        self.n_segments, self.n_substeps = start.n_segments[rows], start.n_substeps[rows]
        self.gains[:] = 0.0
        self._fresh = True

    def advance(
        self, gains: np.ndarray, n_sub: int, rec: np.ndarray | None = None, rec_every: int = 1
    ) -> None:
        """Hold ``gains`` (n, 3) for ``n_sub`` substeps; optionally record into ``rec`` (3, n, R)."""
        self.gains[:] = gains
        self._fresh = False
        kn.advance(
            self.model,
            self.law,
            self.x,
            self.ks,
            self.gains,
            self.sp_t,
            self.sp_v,
            self.tl_t,
            self.tl_v,
            self.acc,
            self._no_rec if rec is None else rec,
            rec_every,
            int(n_sub),
            self.level,
            self._kernel,
        )

    # -- read-outs -----------------------------------------------------------------------------------
    @property
    def step_index(self) -> np.ndarray:
        """Global substep index of each motor (a view)."""
        return kn.step_index(self.ks)

    @property
    def time_s(self) -> np.ndarray:
        return kn.step_index(self.ks) * self.plant.dt_s

    @property
    def setpoint_rad_s(self) -> np.ndarray:
        """Set-point in force from the current time on."""
        return kn.setpoint(self.x)

    @property
    def load_nm(self) -> np.ndarray:
        return kn.load(self.x)

    @property
    def omega_rad_s(self) -> np.ndarray:
        return self.model.speed_rad_s(kn.plant_state(self.x))

    @property
    def measured_omega_rad_s(self) -> np.ndarray:
        """The speed the PID measured at the last substep (the true speed unless the plant has a sensor)."""
        return self.model.measured_speed_rad_s(kn.plant_state(self.x))

    @property
    def current_a(self) -> np.ndarray:
        return self.model.current_a(kn.plant_state(self.x))

    @property
    def voltage_v(self) -> np.ndarray:
        """Voltage applied over the last substep."""
        return kn.voltage(self.x)

    @property
    def diverged(self) -> np.ndarray:
        return kn.diverged(self.x)

    def row_values(self, b: int) -> dict[str, float]:
        """Motor ``b``'s quantities as Python floats (``kernel.row_values``): ``setpoint``, ``load``,
        ``voltage``, ``speed``, ``measured_speed``, ``current`` (SI units)."""
        return kn.row_values(self.x, b, self.model)

    def features(self, rows: slice | np.ndarray | None = None) -> np.ndarray:
        """The paper's PID features (n, 3): e = sp - w [rad/s], integral of e [rad], de/dt [rad/s^2]
        (of motors ``rows`` only, if given)."""
        return feature_rows(self.x if rows is None else self.x[rows], self.model)

    def segment_metrics(self, b: int) -> list[dict[str, Any]]:
        """Metrics of motor ``b``'s set-point segments begun so far (``stats="full"`` only)."""
        if self.level != kn.STATS_FULL:
            raise RuntimeError('segment metrics need a batch built with stats="full"')
        return [mt.finalize(self.acc[b, p]) for p in range(int(kn.segment_index(self.ks)[b]) + 1)]

    def objective(
        self, weights: Sequence[float] | np.ndarray = (1.0, 1.0, 1.0, 1.0), *, partial: bool = False
    ) -> np.ndarray:
        """Eq.-21 objective of each motor's run so far: the mean over the set-point segments it has begun.

        ``partial=True``: pending rise/settling times count as the time elapsed
        (see ``metrics.objective_rows``).
        """
        if not self.stats:
            raise RuntimeError('this batch was built with stats="none"')
        w = weights if isinstance(weights, np.ndarray) else np.asarray(mt.check_weights(weights))
        return mt.objective_rows(self.acc, kn.segment_index(self.ks) + 1, w, partial)


__all__ = ["RPM_PER_RAD_S", "MotorBatch"]
