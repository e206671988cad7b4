"""The phase scheduler: a gain schedule for the decisions after every set-point change, from the drive.

At every set-point change (and at the first decision of an episode) the scheduler reads what a drive
measures at that instant: the speed, the new set-point and the armature current, from which it estimates
the load torque (``TL = kt i - b w``, exact in steady state). A small network maps these to ``phases``
gain sets: one for each of the first ``phases - 1`` decisions (0.01 s each) after the change, and one
held until the next change. On the realistic drive a step is over within about one decision (at 80 A the
motor gains 1,000 rpm in a few ms), so what a constant PID cannot do is to be both fast on the transient
and quiet afterwards; the phases give it that, and the condition features let it be so per condition.

It is trained by CMA-ES on the closed loop alone, every weight of the network (there is no imitation
phase: the labels are constant gains, and interpolating them is worse than one constant PID,
docs/results/adaptive.md): the fitness is the mean over the training conditions (and random
set-point/load profiles, and steps whose load jumps while the set-point holds) of ``log(J / J_ref)``,
eq. 21 against the GA labels (the profiles' and load steps' J_ref: the GA oracle's constant gains for
each), both floored at ``J_FLOOR``. The load steps teach the held gains to reject a disturbance: trained
without them, the scheduler's quiet last phase let a 0.3 N m load step overshoot 4.4 % (eq. 21 5.2, a
constant PID's 1.1). The candidates are scored by
``PhaseFitness``, the env's step loop on one ``MotorBatch`` (what the vector env does, without its
bookkeeping), whose objectives equal the evaluation harness's (a test). The weights with the best
validation score are kept; test conditions are never seen.

    dcmotor train-phase --data data/realistic-1000 --out runs/phase     # the realistic recipe
    dcmotor bench --preset realistic --controllers phase=runs/phase,ga-oracle --scenarios trials
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from agents import checkpoint as ck
from dcmotor_env import validate as v
from dcmotor_env.actions import ActionMap
from dcmotor_env.controller import GainController, Task
from dcmotor_env.metrics import RATIO_FLOOR
from dcmotor_env.params import RPM_PER_RAD_S, MotorParams, PlantConfig, get_preset
from dcmotor_env.procs import CandidatePool
from dcmotor_env.scenario import LOAD_RANGE_NM, SETPOINT_RANGE_RPM, Scenario

KIND = "phase"
#: what the network sees, each scaled to about [-1, 1]: the measured speed, the set-point and the load
#: estimate at the change; the step (set-point - speed), its size, its direction, and whether it starts
#: inside the 2 % band of the set-point (such a step needs no action: eq. 21 is ~1e-6 there)
FEATURES = ("speed", "setpoint", "load", "step", "step_size", "direction", "in_band")
#: J below this counts as this in the fitness's ratios, as in every report's (a step inside the 2 % band
#: scores ~1e-6 with the GA's gains)
J_FLOOR = RATIO_FLOOR
BAND = 0.02
#: the motor constants a scheduler for a family of motors (``agents.family``) may also read, from the
#: plant the env gives at reset (the run's plant file): ``log(c / c0) / scale`` each, c0 the nominal
#: motor's (recorded in the checkpoint's ``model["motor"]``; a scheduler without it reads none)
MOTOR_CONSTANTS = ("j", "ra", "la")


@dataclass(frozen=True)
class PhaseConfig:
    """The phase scheduler's network and its closed-loop training (``dcmotor train-phase``)."""

    #: gain sets per set-point change: one per decision for the first ``phases - 1``, then one held
    phases: int = 3
    #: hidden tanh units (0: the gain schedule is linear in the features)
    hidden: int = 8
    #: CMA-ES generations
    generations: int = 2000
    #: time budget of the search [min]: it stops earlier when this is spent
    minutes: float = 30.0
    #: CMA-ES population (candidates per generation)
    popsize: int = 16
    #: initial step size in action coordinates (the network's outputs; the gain box is [-1, 1] there)
    sigma: float = 0.01
    #: training conditions scored per generation (all of them when there are fewer; the same ones every
    #: generation, so the fitness is deterministic)
    batch: int = 700
    #: validation conditions (from the training split, never trained on) and how often they are scored
    n_val: int = 100
    val_every: int = 25
    #: random three-segment profiles (``dcmotor_env.scenario.random_profiles``, seed ``seed``) trained
    #: on beside the steps, and how many of them validate
    n_profiles: int = 150
    n_val_profiles: int = 30
    #: random set-point steps with a load step at an unchanged set-point
    #: (``dcmotor_env.scenario.load_steps``, seed ``seed``; J_ref: the GA oracle's constant gains for
    #: each), so that the held gains also reject a disturbance, and how many of them validate
    n_load_steps: int = 100
    n_val_load_steps: int = 20
    #: log(J / J_ref) is clipped to +-this (a diverging run does not drown the rest)
    clip_log_ratio: float = math.log(1000.0)
    #: seeds the validation split, the profiles and CMA-ES
    seed: int = 0

    def __post_init__(self) -> None:
        o = "PhaseConfig"
        ints = (
            ("phases", 1),
            ("hidden", 0),
            ("generations", 0),
            ("popsize", 4),
            ("batch", 1),
            ("n_val", 1),
            ("val_every", 1),
            ("n_profiles", 0),
            ("n_val_profiles", 0),
            ("n_load_steps", 0),
            ("n_val_load_steps", 0),
            ("seed", 0),
        )
        v.int_fields(o, self, ints)
        if self.n_val_profiles > self.n_profiles:
            raise ValueError(
                f"{o}.n_val_profiles = {self.n_val_profiles!r}: must be <= n_profiles ({self.n_profiles})"
            )
        if self.n_val_load_steps > self.n_load_steps:
            raise ValueError(
                f"{o}.n_val_load_steps = {self.n_val_load_steps!r}: must be <= n_load_steps"
                f" ({self.n_load_steps})"
            )
        v.positive_fields(o, self, ("minutes", "sigma", "clip_log_ratio"))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def weight_shapes(phases: int, hidden: int, n_motor: int = 0) -> dict[str, tuple[int, ...]]:
    """The network's tensors: ``w`` / ``b`` (linear), or ``w1``, ``b1``, ``w2``, ``b2`` (one tanh layer);
    its inputs: ``FEATURES``, then ``n_motor`` motor features (``motor_features``)."""
    n_in, n_out = len(FEATURES) + n_motor, 3 * phases
    if hidden == 0:
        return {"w": (n_in, n_out), "b": (n_out,)}
    return {"w1": (n_in, hidden), "b1": (hidden,), "w2": (hidden, n_out), "b2": (n_out,)}


def features(
    speed_rpm: np.ndarray, setpoint_rpm: np.ndarray, current_a: np.ndarray, plant: PlantConfig
) -> np.ndarray:
    """(B, len(FEATURES)) from what the drive measures at a change (the load from the current)."""
    lo, hi = SETPOINT_RANGE_RPM
    span = hi - lo
    from dcmotor_env.motor import load_estimate_nm

    w = np.asarray(speed_rpm, dtype=np.float64)
    sp = np.asarray(setpoint_rpm, dtype=np.float64)
    load = load_estimate_nm(plant, w, np.asarray(current_a, dtype=np.float64))
    d = (sp - w) / span
    return np.column_stack(
        [
            2.0 * (w - lo) / span - 1.0,
            2.0 * (sp - lo) / span - 1.0,
            2.0 * load / LOAD_RANGE_NM[1] - 1.0,
            2.0 * d,
            2.0 * np.abs(d) - 0.5,
            np.sign(d),
            (np.abs(sp - w) <= BAND * np.abs(sp)).astype(np.float64),
        ]
    )


def check_motor_spec(spec: Any) -> dict[str, Any]:
    """A checkpoint's ``model["motor"]``: ``{"constants": [names of MOTOR_CONSTANTS], "nominal": [c0 of
    each], "scale": s}``; ``ValueError`` naming what is wrong."""
    if not isinstance(spec, dict) or set(spec) != {"constants", "nominal", "scale"}:
        raise ValueError("motor must hold constants, nominal and scale")
    names, c0, scale = list(spec["constants"]), list(spec["nominal"]), spec["scale"]
    if not names or len(set(names)) != len(names) or not set(names) <= set(MOTOR_CONSTANTS):
        raise ValueError(f"motor.constants = {names!r}: must be distinct names of {MOTOR_CONSTANTS}")
    for name, x in (*zip(["nominal"] * len(c0), c0, strict=True), ("scale", scale)):
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not (math.isfinite(x) and x > 0):
            raise ValueError(f"motor.{name} = {x!r}: must be finite numbers > 0")
    if len(c0) != len(names):
        raise ValueError(f"motor.nominal = {c0!r}: must give one value per constant ({names})")
    return {"constants": names, "nominal": [float(x) for x in c0], "scale": float(scale)}


def motor_features(motors: Sequence[object], spec: dict[str, Any]) -> np.ndarray:
    """(B, len(spec["constants"])): ``log(c / c0) / scale`` of each motor's constants (scalar arithmetic,
    so that a motor's features are the same numbers whichever rows it shares a batch with)."""
    pairs = list(zip(spec["constants"], spec["nominal"], strict=True))
    rows = [[math.log(float(getattr(m, k)) / c0) / spec["scale"] for k, c0 in pairs] for m in motors]
    return np.array(rows, dtype=np.float64).reshape(len(rows), len(pairs))


def schedule(weights: dict[str, np.ndarray], x: np.ndarray, phases: int) -> np.ndarray:
    """(k, B, phases, 3) action coordinates of ``k`` networks (weights with a leading axis k) for
    features ``x`` (k, B, F); clipped to the action box."""
    if "w" in weights:
        z = np.einsum("kbf,kfo->kbo", x, weights["w"]) + weights["b"][:, None, :]
    else:
        h = np.tanh(np.einsum("kbf,kfh->kbh", x, weights["w1"]) + weights["b1"][:, None, :])
        z = np.einsum("kbh,kho->kbo", h, weights["w2"]) + weights["b2"][:, None, :]
    return np.clip(z, -1.0, 1.0).reshape(*z.shape[:2], phases, 3)


class PhaseScheduler(GainController):
    """``PhaseScheduler.load(path=None, preset=...)``: a ``dcmotor train-phase`` folder (None: the shipped
    one for the preset). Batched; ``k`` networks (``stacked``) act on ``k`` equal shares of the rows."""

    kind: ClassVar[str] = KIND
    batched: ClassVar[bool] = True
    #: the schedule's gains are applied as they are (no float32 rounding of the action)
    action_dtype: ClassVar[type] = np.float64

    def __init__(
        self, weights: dict[str, np.ndarray], meta: dict[str, Any], path: Path | None = None
    ) -> None:
        self.meta = meta
        self.path = path
        model = meta.get("model")
        try:
            if not isinstance(model, dict) or model.get("kind") != KIND:
                raise ValueError("not a phase scheduler")
            self.phases, self.hidden = int(model["phases"]), int(model["hidden"])
            if self.phases < 1 or self.hidden < 0 or list(model.get("features", [])) != list(FEATURES):
                raise ValueError("phases >= 1, hidden >= 0 and the features of this version")
            # a scheduler for a family of motors also reads the motor's constants (agents.family)
            self.motor_spec = check_motor_spec(model["motor"]) if "motor" in model else None
        except (KeyError, TypeError, ValueError) as e:
            raise ck.CheckpointError(f"{path}: field model = {model!r} is invalid ({e})") from None
        self.n_motor = len(self.motor_spec["constants"]) if self.motor_spec else 0
        shapes = weight_shapes(self.phases, self.hidden, self.n_motor)
        stacked = {k: np.asarray(v, dtype=np.float64) for k, v in weights.items()}
        if set(stacked) != set(shapes):
            raise ck.CheckpointError(f"{path}: weights {sorted(stacked)}, the model needs {sorted(shapes)}")
        lead = {v.shape[: v.ndim - len(shapes[k])] for k, v in stacked.items()}
        if len(lead) != 1 or any(v.shape[v.ndim - len(shapes[k]) :] != shapes[k] for k, v in stacked.items()):
            raise ck.CheckpointError(f"{path}: weight shapes do not match the model ({shapes})")
        (pre,) = lead
        self.k = int(np.prod(pre)) if pre else 1
        self.weights = {k: v.reshape(self.k, *shapes[k]) for k, v in stacked.items()}
        if not all(np.all(np.isfinite(v)) for v in self.weights.values()):
            raise ck.CheckpointError(f"{path}: weights must be finite")
        self.target_map = ActionMap()
        self.action_map = ActionMap()
        from agents.artifacts import recorded_plant

        # the plant it was made for (its features' scale); an env's reset gives the run's
        self.plant: PlantConfig = recorded_plant(meta.get("plant"), str(meta.get("preset"))) or get_preset(
            "paper"
        )
        self._sp: np.ndarray | None = None
        self._u = np.zeros((0, self.phases, 3))
        self._age = np.zeros(0, dtype=np.int64)
        #: (B, n_motor) motor features per row, set after ``reset`` by a fitness whose rows are motors of
        #: their own (``PhaseFitness``); None: those of ``self.plant``'s motor for every row
        self.motor_x: np.ndarray | None = None

    @classmethod
    def load(cls, path: str | os.PathLike[str] | None = None, *, preset: str | None = None) -> PhaseScheduler:
        weights, meta, d = ck.load_shipped(KIND, path, preset)
        bad = [k for k, v in weights.items() if v.dtype not in (np.float32, np.float64)]
        if bad:
            raise ck.CheckpointError(
                f"{d}: tensor {bad[0]} is {weights[bad[0]].dtype}: must be float32 or float64"
            )
        out = cls(weights, meta, d)
        if out.k != 1:  # a stack of networks is built in memory (``stacked``), never read from a file
            raise ck.CheckpointError(f"{d}: weights of {out.k} stacked networks; a checkpoint holds one")
        return out

    @classmethod
    def stacked(cls, ctrls: Sequence[PhaseScheduler]) -> PhaseScheduler | None:
        """One scheduler acting for ``ctrls`` side by side (network ``j`` on the ``j``-th share)."""
        c0 = ctrls[0]
        if len(ctrls) < 2 or any(
            type(c) is not cls
            or (c.phases, c.hidden, c.k, c.plant, c.motor_spec)
            != (c0.phases, c0.hidden, 1, c0.plant, c0.motor_spec)
            for c in ctrls
        ):
            return None
        out = cls({k: np.stack([c.weights[k][0] for c in ctrls]) for k in c0.weights}, c0.meta, c0.path)
        out.plant, out.action_map = c0.plant, c0.action_map
        return out

    def reset(self, seed: int | None = None, task: Task | None = None) -> None:
        if task is not None:
            self.action_map = task.action_map
            self.plant = task.plant
        self._sp = None
        self.motor_x = None

    def decide_gains(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        sp = np.atleast_1d(np.asarray(info["setpoint_rpm"], dtype=np.float64))
        w_key = "measured_omega_rpm" if "measured_omega_rpm" in info else "omega_rpm"
        w = np.atleast_1d(np.asarray(info[w_key], dtype=np.float64))
        i_a = np.atleast_1d(np.asarray(info["current_a"], dtype=np.float64))
        n = sp.size
        if n % self.k:
            raise ValueError(f"a batch of {n} rows for {self.k} networks: must be in equal shares")
        if self._sp is None or self._sp.size != n:
            changed = np.ones(n, dtype=bool)
            self._u = np.zeros((n, self.phases, 3))
            self._age = np.zeros(n, dtype=np.int64)
        else:
            changed = sp != self._sp
        self._sp = sp.copy()
        if changed.any():
            x = features(w, sp, i_a, self.plant)
            if self.motor_spec is not None:
                mx = (
                    self.motor_x
                    if self.motor_x is not None
                    else motor_features([self.plant.motor], self.motor_spec)
                )
                x = np.hstack([x, np.broadcast_to(mx, (n, self.n_motor))])
            x = x.reshape(self.k, n // self.k, -1)
            u = schedule(self.weights, x, self.phases).reshape(n, self.phases, 3)
            self._u[changed] = u[changed]
            self._age[changed] = 0
        u_now = self._u[np.arange(n), np.minimum(self._age, self.phases - 1)]
        self._age += 1
        g = self.target_map.to_gains(u_now)
        return g if np.ndim(info["setpoint_rpm"]) else g[0]


def meta_for(
    cfg: PhaseConfig,
    plant: PlantConfig,
    results: dict[str, Any],
    dataset: dict[str, Any],
    motor: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The checkpoint's metadata; ``motor`` (``check_motor_spec``): the motor features of a scheduler for
    a family of motors (None: none, as every scheduler before them)."""
    import dcmotor_env

    am = ActionMap()
    model: dict[str, Any] = {
        "kind": KIND,
        "phases": cfg.phases,
        "hidden": cfg.hidden,
        "features": list(FEATURES),
    }
    names = list(FEATURES)
    source = "info['measured_omega_rpm'], info['setpoint_rpm'], info['current_a'] at each change"
    if motor is not None:
        model["motor"] = check_motor_spec(motor)
        names += [f"log_{c}" for c in model["motor"]["constants"]]
        source += "; the motor's constants of the plant given at reset"
    return {
        "env_id": "DCMotorPID-v0",
        "preset": plant.name,
        "plant": plant.to_dict(),
        "model_kind": KIND,
        "model": model,
        "feature_spec": {"names": names, "source": source},
        "normalization": {
            "setpoint_range_rpm": list(SETPOINT_RANGE_RPM),
            "load_range_nm": list(LOAD_RANGE_NM),
        },
        "target_space": {
            "action_map": {
                "low": list(am.bounds.low),
                "high": list(am.bounds.high),
                "kind": am.kind,
                "decades": list(am.decades),
            },
        },
        "train_config": cfg.to_dict(),
        "dataset": dataset,
        "results": results,
        "package_version": dcmotor_env.__version__,
    }


class PhaseFitness:
    """Eq. 21 of ``k`` candidate networks on ``scenarios`` (all of one duration): the env's step loop on
    one ``MotorBatch`` (candidate ``j`` on rows ``j * n`` to ``(j + 1) * n``), the scheduler acting on the
    info the env would give it, its gains mapped through the env's action as the env maps them.

    ``motors`` (one per scenario): row i's motor constants (``MotorBatch.reset``'s ``motor_params``; each
    with the plant's kt and b, which the load estimate reads), i.e. scenario i on
    ``plant.replace(motor=motors[i])``; ``motor_spec``: the networks also read the motor features
    (``check_motor_spec``) of each row's motor."""

    def __init__(
        self,
        scenarios: Sequence[Scenario],
        plant: PlantConfig,
        cfg: PhaseConfig,
        motors: Sequence[MotorParams] | None = None,
        motor_spec: dict[str, Any] | None = None,
    ) -> None:
        from dcmotor_env.batch import MotorBatch

        self.scenarios = list(scenarios)
        self.plant = plant
        self.cfg = cfg
        self.motors = None if motors is None else list(motors)
        self.motor_spec = None if motor_spec is None else check_motor_spec(motor_spec)
        if self.motors is not None:
            if len(self.motors) != len(self.scenarios):
                raise ValueError(
                    f"PhaseFitness: {len(self.motors)} motors for {len(self.scenarios)} scenarios"
                )
            m0 = plant.motor
            if any(not isinstance(m, MotorParams) or (m.kt, m.b) != (m0.kt, m0.b) for m in self.motors):
                raise ValueError("PhaseFitness: motors must be MotorParams with the plant's kt and b")
        n_motor = len(self.motor_spec["constants"]) if self.motor_spec else 0
        self.n_motor = n_motor
        self.motor_x = (
            motor_features(self.motors or [plant.motor] * len(self.scenarios), self.motor_spec)
            if self.motor_spec
            else None
        )
        grids = {s.grid(plant)[0] for s in self.scenarios}
        if len(grids) != 1:
            raise ValueError("PhaseFitness: the scenarios must share one duration")
        self.n_steps = grids.pop()
        from agents.schedule import columns

        self.cols = np.stack([columns(s, plant, cfg.phases) for s in self.scenarios])
        self._start = MotorBatch(plant, len(self.scenarios), stats="objective")
        self._start.reset(self.scenarios, motor_params=self.motors)
        self.meta = meta_for(cfg, plant, {}, {}, self.motor_spec)

    def __call__(self, thetas: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """(k, n) objectives of the candidates ``thetas`` (k, D) (flat weights, ``unflatten``) on the
        scenarios ``rows`` (default: all)."""
        from dcmotor_env.batch import MotorBatch

        rows = np.arange(len(self.scenarios)) if rows is None else np.asarray(rows, dtype=np.int64)
        k, n = len(thetas), rows.size
        ctrl = PhaseScheduler(unflatten(np.asarray(thetas), self.cfg, self.n_motor), self.meta)
        amap = ActionMap()
        ctrl.reset(task=Task(None, self.plant, amap))
        if self.motor_x is not None:
            ctrl.motor_x = self.motor_x[np.tile(rows, k)]
        mb = MotorBatch(self.plant, k * n, stats="objective")
        if mb.noisy:
            tiled = np.tile(rows, k)
            mps = None if self.motors is None else [self.motors[i] for i in tiled]
            mb.reset([self.scenarios[i] for i in tiled], motor_params=mps)
        else:
            mb.restart_from(self._start, np.tile(rows, k))
        per = self.plant.substeps_per_control
        cols = self.cols[rows]
        t = 0
        while t < self.n_steps:
            info = {
                "setpoint_rpm": mb.setpoint_rad_s * RPM_PER_RAD_S,
                "measured_omega_rpm": mb.measured_omega_rad_s * RPM_PER_RAD_S,
                "current_a": mb.current_a.copy(),
            }
            gains = amap.to_gains(ctrl.act(None, info))  # type: ignore[arg-type]
            # the scheduler's gains change only where a row enters another phase or segment: hold
            # them until then in one kernel call (the same motors as one call per decision)
            t1 = t + 1
            while t1 < self.n_steps and np.array_equal(cols[:, t1], cols[:, t]):
                t1 += 1
            mb.advance(gains, (t1 - t) * per)
            ctrl._age += t1 - t - 1
            t = t1
        return mb.objective().reshape(k, n)


def unflatten(thetas: np.ndarray, cfg: PhaseConfig, n_motor: int = 0) -> dict[str, np.ndarray]:
    """Flat weight vectors (k, D) -> the network's tensors with a leading axis k (``weight_shapes``
    order; ``n_motor`` motor features)."""
    t = np.atleast_2d(thetas)
    out, o = {}, 0
    for name, shape in weight_shapes(cfg.phases, cfg.hidden, n_motor).items():
        size = int(np.prod(shape))
        out[name] = t[:, o : o + size].reshape(t.shape[0], *shape)
        o += size
    if o != t.shape[1]:
        raise ValueError(f"weight vectors of {t.shape[1]} numbers, the network has {o}")
    return out


def start_vector(
    cfg: PhaseConfig, gains: Sequence[float] | np.ndarray, rng: np.random.Generator, n_motor: int = 0
) -> np.ndarray:
    """The start: every phase at ``gains`` whatever the features (a constant PID), hidden units random."""
    u = ActionMap().to_action(np.asarray(gains, dtype=np.float64), np.float64)
    parts = []
    for name, shape in weight_shapes(cfg.phases, cfg.hidden, n_motor).items():
        if name in ("b", "b2"):
            parts.append(np.tile(u, cfg.phases))
        elif name == "w1":
            parts.append(rng.normal(0.0, 0.5, shape).ravel())
        else:
            parts.append(np.zeros(int(np.prod(shape))))
    return np.concatenate(parts)


def log_ratios(j: np.ndarray, ref: np.ndarray, clip: float) -> np.ndarray:
    return np.clip(np.log(np.maximum(j, J_FLOOR) / np.maximum(ref, J_FLOOR)), -clip, clip)


def _score(
    scenarios: Sequence[Scenario],
    plant: PlantConfig,
    cfg: PhaseConfig,
    thetas: np.ndarray,
    motors: Sequence[MotorParams] | None = None,
    motor_spec: dict[str, Any] | None = None,
) -> np.ndarray:
    """``PhaseFitness(scenarios, plant, cfg, motors, motor_spec)(thetas)``, made where it runs (a worker
    process)."""
    return PhaseFitness(scenarios, plant, cfg, motors, motor_spec)(thetas)


def score(pool: CandidatePool, fit: PhaseFitness, thetas: np.ndarray) -> np.ndarray:
    """``fit(thetas)``, the candidates scored in groups where ``pool`` runs them. A candidate's objectives
    depend on it alone (its motors are rows of their own), so the weights of a search do not depend on
    where or in how many groups the candidates are scored."""
    if pool.inline:
        return fit(thetas)
    calls = [
        (fit.scenarios, fit.plant, fit.cfg, thetas[g], fit.motors, fit.motor_spec)
        for g in pool.groups(len(thetas))
    ]
    return np.concatenate(pool.map(_score, calls), axis=0)


def search(
    theta0: np.ndarray,
    cfg: Any,
    seed: int,
    fitness: Callable[[np.ndarray], np.ndarray],
    validation: Callable[[np.ndarray], float],
    progress: bool,
    log: Callable[[str], None],
) -> tuple[np.ndarray, float, float, list[tuple[int, float]], int, float]:
    """CMA-ES from ``theta0`` (``cfg``'s popsize, sigma, generations, minutes, val_every; CMA-ES seeded
    with ``seed``) on ``fitness`` (k candidates -> k values), keeping the mean with the best
    ``validation``, the start included. Returns the best weights and validation, the start's validation,
    the validation history, the generations run and the search's seconds."""
    import cma

    best_theta, best_val = theta0.copy(), validation(theta0)
    start_val = best_val
    history: list[tuple[int, float]] = [(0, best_val)]
    opts = {"popsize": cfg.popsize, "seed": seed, "verbose": -9}
    es = cma.CMAEvolutionStrategy(theta0, cfg.sigma, opts)
    g = 0
    t1 = time.perf_counter()
    while g < cfg.generations and time.perf_counter() - t1 < 60.0 * cfg.minutes:
        g += 1
        cands = np.asarray(es.ask())
        f = fitness(cands)
        es.tell(list(cands), f.tolist())
        if g % cfg.val_every == 0 or g == cfg.generations:
            v = validation(np.asarray(es.mean))
            history.append((g, v))
            if v < best_val:
                best_val, best_theta = v, np.asarray(es.mean).copy()
            if progress:
                log(f"generation {g}: fitness {np.mean(f):.4f}, validation {v:.4f} (best {best_val:.4f})")
    return best_theta, best_val, start_val, history, g, time.perf_counter() - t1


def train_phase(
    data: str | os.PathLike[str],
    out: str | os.PathLike[str],
    cfg: PhaseConfig | None = None,
    *,
    workers: int = 1,
    backend: str = "loky",
    scheduler: str | None = None,
    progress: bool = False,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train a phase scheduler on the training split of label dataset ``data`` (its split seed 0; the
    test split is never seen); writes ``out``: the checkpoint and ``closed_loop.json``. Returns the
    results it records. ``workers`` / ``backend`` / ``scheduler``: where a generation's candidates are
    scored (``dcmotor_env.procs.CandidatePool``; the weights do not depend on it)."""

    from agents.closed_loop import profile_references
    from agents.dataset import LabelDataset, training_record
    from dcmotor_env.files import atomic_write_text, output_folder
    from dcmotor_env.scenario import load_steps, random_profiles

    cfg = cfg or PhaseConfig()
    CandidatePool.check(workers, backend, scheduler)  # bad arguments before any work
    ds = LabelDataset.load(data)
    out_dir = output_folder(out)
    plant = ds.plant
    split = ds.split(0)
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 31]))
    train_idx = rng.permutation(split.train)
    val_idx, fit_idx = np.sort(train_idx[: cfg.n_val]), np.sort(train_idx[cfg.n_val :][: cfg.batch])
    if fit_idx.size == 0:
        raise ValueError(f"{data}: {split.train.size} training conditions leave none to train on after n_val")
    j_label = ds.arrays["objective"]
    t0 = time.perf_counter()
    profiles = random_profiles(cfg.n_profiles, cfg.seed) if cfg.n_profiles else []
    prof_ref = profile_references(profiles, plant, "oracle", cfg.seed) if profiles else np.zeros(0)
    disturbed = load_steps(cfg.n_load_steps, cfg.seed) if cfg.n_load_steps else []
    dist_ref = profile_references(disturbed, plant, "oracle", cfg.seed) if disturbed else np.zeros(0)
    log(
        f"phase scheduler: J_ref of {len(profiles)} profiles and {len(disturbed)} load steps in"
        f" {time.perf_counter() - t0:.0f} s"
    )
    nvp, nvl = cfg.n_val_profiles, cfg.n_val_load_steps
    sets = {
        "train_steps": (ds.scenarios(fit_idx), j_label[fit_idx]),
        "train_profiles": (profiles[nvp:], prof_ref[nvp:]),
        "train_load_steps": (disturbed[nvl:], dist_ref[nvl:]),
        "val_steps": (ds.scenarios(val_idx), j_label[val_idx]),
        "val_profiles": (profiles[:nvp], prof_ref[:nvp]),
        "val_load_steps": (disturbed[:nvl], dist_ref[:nvl]),
    }
    fits = {k: PhaseFitness(s, plant, cfg) for k, (s, _) in sets.items() if s}

    def scores(name: str, thetas: np.ndarray) -> np.ndarray:
        """(k, n) log-ratios of the candidates on one set."""
        return log_ratios(score(pool, fits[name], thetas), sets[name][1], cfg.clip_log_ratio)

    def fitness(thetas: np.ndarray) -> np.ndarray:
        parts = [scores(n, thetas) for n in fits if n.startswith("train_")]
        return np.concatenate(parts, axis=1).mean(axis=1)

    def validation(theta: np.ndarray) -> float:
        parts = [scores(n, theta[None])[0] for n in fits if n.startswith("val_")]
        return float(np.exp(np.mean(np.concatenate(parts))))

    median = np.median(ActionMap().to_action(ds.gains[fit_idx], np.float64), axis=0)
    theta0 = start_vector(cfg, ActionMap().to_gains(median), rng)
    pool = CandidatePool(workers, backend, scheduler)
    try:
        best_theta, best_val, start_val, history, g, seconds = search(
            theta0, cfg, int(rng.integers(1, 2**31 - 1)), fitness, validation, progress, log
        )
    finally:
        pool.close()
    results = {
        "generations_run": g,
        "seconds": round(seconds, 1),
        "searched": int(theta0.size),
        "n_train_conditions": int(fit_idx.size),
        "n_train_profiles": len(profiles) - nvp,
        "n_val_conditions": int(val_idx.size),
        "n_val_profiles": nvp,
        "n_train_load_steps": len(disturbed) - nvl,
        "n_val_load_steps": nvl,
        "val_geomean_ratio_before": start_val,
        "val_geomean_ratio_after": best_val,
    }
    weights = {k: v[0] for k, v in unflatten(best_theta, cfg).items()}
    dataset = {"path": str(data), "config_hash": ds.config_hash, "split_hash": ds.split_hash(split)}
    meta = meta_for(cfg, plant, results, dataset)
    # as a trained LSTM records it, so that `dcmotor heldout` can tell its training conditions
    meta["split"] = {
        "seed": split.seed,
        "test_fraction": split.test_fraction,
        "n_train": int(split.train.size - val_idx.size),
        "n_val": int(val_idx.size),
        "n_test": int(split.test.size),
    }
    meta["training_conditions"] = training_record(ds, split.train)
    ck.save(out_dir, {k: v.astype(np.float64) for k, v in weights.items()}, meta)
    summary = {"config": cfg.to_dict(), **results, "history": history}
    atomic_write_text(out_dir / "closed_loop.json", json.dumps(summary, indent=1, allow_nan=False) + "\n")
    return results
