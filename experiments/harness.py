"""The one evaluation harness: controllers on scenarios -> run records (SB3's ``evaluate_policy`` role).

Every experiment (``bench``, ``reproduce``, robustness, held-out tables, training's closed-loop
validation, the SB3 evaluation callback) calls ``evaluate``.

Seed policy: a run is the triple (controller, scenario, seed); ``seed`` (default 0) is passed to
``env.reset(seed=...)`` and to the controller's ``reset(seed=...)`` for every scenario, so a triple gives
the same record wherever and in whatever company it runs, on any number of workers.

Execution: a controller whose class sets ``batched = True`` (fixed gains, LSTM, ANN, SB3 policies) runs
all its scenarios through the vector env, in blocks of ``BLOCK`` envs (the last block padded with copies
of its last scenario): float32 inference gives bit-identical rows only for a fixed batch shape, so every
scenario is evaluated in a block of the same size. Any other controller (the GA oracle, a user's class)
runs one episode at a time in ``gym.make("DCMotorPID-v0")``. Controllers are built once per worker.
Each run keeps the gains it applied every 0.01 s, so figures re-simulate it without running the
controller (or the GA) again.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

import dcmotor_env  # noqa: F401  (registers the env)
from agents.base import Controller, Task, reset_controller
from agents.registry import ControllerSpec
from dcmotor_env.params import PlantConfig, get_preset
from dcmotor_env.scenario import Scenario


class ControllerError(ValueError):
    """A user's controller failed (its own reset or act raised): bad input to us, named by its label."""


#: envs per vector-env block for batched controllers (fixed, so results never depend on the company)
BLOCK = 64

#: a controller to evaluate: a registry spec (built in the worker) or (label, instance) built by the caller
Entry = ControllerSpec | tuple[str, Controller]


def scenario_kind(s: Scenario) -> str:
    """``up`` (set-point above omega0), ``down`` (at or below it) for a single set-point; ``profile``."""
    if not s.is_step:
        return "profile"
    return "up" if s.setpoint_profile[0][1] > s.omega0_rpm else "down"


@dataclass
class Run:
    """One (controller, scenario, seed) episode."""

    controller: str
    spec: str
    scenario: Scenario
    seed: int
    metrics: dict[str, Any]
    objective: float
    #: (n_applied, 3) gains applied every control step (shorter than the scenario when it diverged)
    gains: np.ndarray
    #: per decision, the requested info entries the controller saw (``trace_keys``)
    trace: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return scenario_kind(self.scenario)

    @property
    def diverged(self) -> bool:
        return bool(self.metrics.get("diverged", False))

    def record(self) -> dict[str, Any]:
        """The results-file record (docs/metrics.md, "Results files")."""
        return {
            "controller": self.controller,
            "spec": self.spec,
            "scenario": self.scenario.to_dict(),
            "seed": self.seed,
            "kind": self.kind,
            "metrics": self.metrics,
            "objective": self.objective,
        }


def _plant(preset: str | PlantConfig) -> PlantConfig:
    return get_preset(preset)


def _task(plant: PlantConfig, env: Any, scenario: Scenario | None, scs: Sequence[Scenario] = ()) -> Task:
    cfg = env.unwrapped.config if hasattr(env, "unwrapped") else env.config
    return Task(scenario, plant, cfg.action_map, cfg.weights, tuple(scs))


def _episodes(
    label: str,
    spec: str,
    ctrl: Controller,
    scs: Sequence[Scenario],
    plant: PlantConfig,
    seed: int,
    trace_keys: Sequence[str],
) -> list[Run]:
    """One episode at a time through ``gym.make`` (controllers that act on one env)."""
    env = gym.make("DCMotorPID-v0", preset=plant)
    runs = []
    for sc in scs:
        obs, info = env.reset(seed=seed, options=sc.to_dict())
        reset_controller(ctrl, seed, _task(plant, env, sc))
        gains: list[np.ndarray] = []
        trace: dict[str, list[Any]] = {k: [] for k in trace_keys}
        while True:
            for k in trace_keys:
                trace[k].append(np.asarray(info[k]))
            obs, _, te, tr, info = env.step(ctrl.act(obs, info))
            gains.append(np.asarray(info["gains"], dtype=np.float64))
            if te or tr:
                break
        runs.append(
            Run(
                label,
                spec,
                sc,
                seed,
                dict(info["metrics"]),
                float(info["objective"]),
                np.array(gains),
                {k: np.array(v) for k, v in trace.items()},
            )
        )
    env.close()
    return runs


def _batched(
    label: str,
    spec: str,
    ctrl: Controller,
    scs: Sequence[Scenario],
    plant: PlantConfig,
    seed: int,
    trace_keys: Sequence[str],
) -> list[Run]:
    """All scenarios through the vector env, ``BLOCK`` envs at a time."""
    from dcmotor_env.vector import DCMotorPIDVectorEnv

    venv = DCMotorPIDVectorEnv(num_envs=BLOCK, preset=plant)
    runs: list[Run] = []
    for b0 in range(0, len(scs), BLOCK):
        block = list(scs[b0 : b0 + BLOCK])
        n = len(block)
        padded = block + [block[-1]] * (BLOCK - n)
        obs, info = venv.reset(seed=[seed] * BLOCK, options={"scenarios": padded})
        reset_controller(ctrl, seed, _task(plant, venv, None, padded))
        t_max = max(s.grid(plant)[0] for s in block)
        gains = np.zeros((BLOCK, t_max, 3))
        trace = {k: np.zeros((BLOCK, t_max, *np.shape(info[k])[1:])) for k in trace_keys}
        live = np.zeros(BLOCK, dtype=bool)
        live[:n] = True
        length = np.zeros(BLOCK, dtype=int)
        mets: list[dict[str, Any] | None] = [None] * BLOCK
        objs = np.zeros(BLOCK)
        for t in range(t_max):
            for k in trace_keys:
                trace[k][:, t] = info[k]
            action = np.asarray(ctrl.act(obs, info))
            if action.shape != (BLOCK, 3):
                raise ValueError(
                    f"controller {label!r} is batched but returned an action of shape {action.shape}"
                    f" for {BLOCK} envs: must be ({BLOCK}, 3)"
                )
            obs, _, te, tr, info = venv.step(action)
            gains[:, t] = info["gains"]
            length[live] = t + 1
            ended = (te | tr) & live
            for e in np.nonzero(ended)[0]:
                mets[e] = dict(info["metrics"][e])
                objs[e] = float(info["objective"][e])
            live &= ~ended
            if not live.any():
                break
        for i, sc in enumerate(block):
            m = mets[i]
            assert m is not None, "an episode did not end within its scenario's steps"
            runs.append(
                Run(
                    label,
                    spec,
                    sc,
                    seed,
                    m,
                    float(objs[i]),
                    gains[i, : length[i]].copy(),
                    {k: v[i, : length[i]].copy() for k, v in trace.items()},
                )
            )
    venv.close()
    return runs


def _run_task(
    entry: Entry,
    scs: Sequence[Scenario],
    plant: PlantConfig,
    seed: int,
    trace_keys: Sequence[str],
) -> list[Run]:
    from threadpoolctl import threadpool_limits

    # a controller's matrices are small: one BLAS thread is 4x faster than a pool, whose spinning
    # threads also starve every other process on the machine
    with threadpool_limits(limits=1, user_api="blas"):
        return _run_task_here(entry, scs, plant, seed, trace_keys)


def _run_task_here(
    entry: Entry,
    scs: Sequence[Scenario],
    plant: PlantConfig,
    seed: int,
    trace_keys: Sequence[str],
) -> list[Run]:
    if isinstance(entry, ControllerSpec):
        label, spec, ctrl = entry.label, entry.spec, entry.build(plant)
    else:
        label, ctrl = entry
        spec = getattr(ctrl, "spec", type(ctrl).__name__)
    run = _batched if getattr(ctrl, "batched", False) else _episodes
    if not (isinstance(entry, ControllerSpec) and ":" in entry.name):
        return run(label, spec, ctrl, scs, plant, seed, trace_keys)
    try:  # a user's own class: its errors are the user's, reported with its label
        return run(label, spec, ctrl, scs, plant, seed, trace_keys)
    except ControllerError:
        raise
    except Exception as e:
        raise ControllerError(f"controller {label!r} ({spec}) raised {type(e).__name__}: {e}") from e


def _chunks(n: int, k: int) -> list[range]:
    k = max(1, min(k, n))
    edges = np.linspace(0, n, k + 1).round().astype(int)
    return [range(int(a), int(b)) for a, b in itertools.pairwise(edges) if b > a]


def is_batched(entry: Entry, plant: PlantConfig) -> bool:
    if isinstance(entry, ControllerSpec):
        from agents.registry import NAMES, user_class

        # registry controllers other than the GA oracle act on batches; a user's class says so itself
        if entry.name in NAMES:
            return entry.name != "ga-oracle"
        return bool(getattr(user_class(entry.name), "batched", False))
    return bool(getattr(entry[1], "batched", False))


def evaluate(
    controllers: Sequence[Entry],
    scenarios: Sequence[Scenario],
    preset: str | PlantConfig = "paper",
    *,
    seed: int = 0,
    workers: int | None = 1,
    progress: bool = False,
    trace_keys: Sequence[str] = (),
    on_result: Callable[[list[Run]], None] | None = None,
) -> list[Run]:
    """Run every controller on every scenario; runs in controller order, then scenario order.

    ``controllers``: ``ControllerSpec``s (built in the worker that runs them) or ``(label, controller)``
    pairs (run in this process). ``workers``: processes for the spec entries (None: all cores); the
    records do not depend on it. ``trace_keys``: info entries to keep per decision (e.g. ``"features"``).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed = {seed!r}: must be an int >= 0")
    scs = list(scenarios)
    if not scs:
        raise ValueError("scenarios: none given")
    labels = [e.label if isinstance(e, ControllerSpec) else e[0] for e in controllers]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ValueError(f"controller labels must be distinct: {dup} used more than once")
    plant = _plant(preset)
    from joblib import cpu_count

    w = workers or cpu_count()
    if w < 1:
        raise ValueError(f"workers = {workers!r}: must be >= 1")
    # tasks: (entry index, scenario range); a batched controller is one task, others one per worker
    tasks: list[tuple[int, range]] = []
    for ci, e in enumerate(controllers):
        if is_batched(e, plant) or not isinstance(e, ControllerSpec):
            tasks.append((ci, range(len(scs))))
        else:
            tasks += [(ci, r) for r in _chunks(len(scs), w)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(controllers) * len(scs), unit="run", desc="evaluate")
    results: dict[int, list[Run]] = {}

    def done(k: int, runs: list[Run]) -> None:
        results[k] = runs
        if bar is not None:
            bar.update(len(runs))
        if on_result is not None:
            on_result(runs)

    remote = [k for k, (ci, _) in enumerate(tasks) if isinstance(controllers[ci], ControllerSpec)]
    for k, (ci, r) in enumerate(tasks):  # instances run here
        if k not in remote:
            done(k, _run_task(controllers[ci], [scs[i] for i in r], plant, seed, trace_keys))
    if remote:
        from joblib import delayed

        from experiments.procs import parallel

        par = parallel(min(w, len(remote)), return_as="generator")
        gen = par(
            delayed(_run_task)(
                controllers[tasks[k][0]], [scs[i] for i in tasks[k][1]], plant, seed, trace_keys
            )
            for k in remote
        )
        for k, runs in zip(remote, gen, strict=True):
            done(k, runs)
    if bar is not None:
        bar.close()
    return [run for k in range(len(tasks)) for run in results[k]]


def objectives(runs: Sequence[Run], label: str | None = None) -> np.ndarray:
    """The eq.-21 objectives of ``runs`` (of one controller label, if given), in order."""
    return np.array([r.objective for r in runs if label is None or r.controller == label])


def by_controller(runs: Sequence[Run]) -> Mapping[str, list[Run]]:
    out: dict[str, list[Run]] = {}
    for r in runs:
        out.setdefault(r.controller, []).append(r)
    return out
