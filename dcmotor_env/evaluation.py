"""The one evaluation harness: controllers on scenarios -> run records (SB3's ``evaluate_policy`` role).

Every experiment (``bench``, ``reproduce``, robustness, held-out tables, training's closed-loop
validation, the SB3 evaluation callback) calls ``evaluate``.

Seed policy: a run is the triple (controller, scenario, seed); ``seed`` (default 0) is passed to
``env.reset(seed=...)`` and to the controller's ``reset(seed=...)`` for every scenario, so a triple gives
the same record wherever and in whatever company it runs, on any number of workers.

Execution: a controller whose class sets ``batched = True`` (fixed gains, LSTM, ANN, SB3 policies) runs
all its scenarios through the vector env, in blocks of ``BLOCK`` envs (the last block padded with copies
of its last scenario): float32 inference gives bit-identical rows only for a fixed batch shape, so every
scenario is evaluated in a block of the same size. Batched controllers run side by side in one vector
env (``BLOCK`` envs each; the motors are independent), at a fraction of the per-step Python work of one
vector env each: the instances given share one, the specs form one group per worker. Any other
controller (the GA oracle, a user's class) runs one episode at a time in ``gym.make("DCMotorPID-v0")``.
Controllers are built once per worker. Each run keeps the gains it applied every 0.01 s, so figures
re-simulate it without running the controller (or the GA) again.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

import dcmotor_env  # noqa: F401  (registers the env)
from dcmotor_env.controller import Controller, ControllerFactory, Task, reset_controller
from dcmotor_env.env import check_action
from dcmotor_env.params import PlantConfig, get_preset
from dcmotor_env.scenario import Scenario


class ControllerError(ValueError):
    """A user's controller failed (its own reset or act raised): bad input to us, named by its label."""


#: envs per vector-env block for batched controllers (fixed, so results never depend on the company)
BLOCK = 64

#: a controller to evaluate: a factory such as a registry spec (built in the worker), or (label, instance)
#: built by the caller
Entry = ControllerFactory | tuple[str, Controller]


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


@dataclass
class _Member:
    """One controller of a task: its label, spec string, instance, and whether its errors are a user's."""

    label: str
    spec: str
    ctrl: Controller
    user: bool

    def _call(self, fn: Callable[..., Any], *args: Any) -> Any:
        if not self.user:
            return fn(*args)
        try:  # a user's own class: its errors are the user's, reported with its label
            return fn(*args)
        except ControllerError:
            raise
        except Exception as e:
            raise ControllerError(
                f"controller {self.label!r} ({self.spec}) raised {type(e).__name__}: {e}"
            ) from e

    def reset(self, seed: int, task: Task) -> None:
        self._call(reset_controller, self.ctrl, seed, task)

    def act(self, obs: np.ndarray, info: dict[str, Any], n: int | None = None) -> np.ndarray:
        """The controller's action, checked: (3,) for one env, (n, 3) for ``n`` envs."""
        return np.asarray(self._call(self._act, obs, info, n))

    def _act(self, obs: np.ndarray, info: dict[str, Any], n: int | None) -> np.ndarray:
        a = np.asarray(self.ctrl.act(obs, info))
        if n is not None and a.shape != (n, 3):
            raise ValueError(
                f"controller {self.label!r} is batched but returned an action of shape {a.shape}"
                f" for {n} envs: must be ({n}, 3)"
            )
        return check_action(a, n)


def _rows(info: dict[str, Any], rows: slice, n: int) -> dict[str, Any]:
    """The entries of a vector env's ``info`` for envs ``rows`` (per-env arrays have ``n`` rows)."""
    return {k: v[rows] if isinstance(v, np.ndarray) and v.shape[:1] == (n,) else v for k, v in info.items()}


class _Rows:
    """One value a step; ``array()`` is what ``np.array`` of their list gives, but they are held as arrays
    of ``CHUNK`` rows, not as a list of 0-d or (3,) arrays at ~100-200 bytes each (35-70 MB per key for
    a 3,600 s scenario)."""

    CHUNK = 1024

    def __init__(self) -> None:
        self._done: list[np.ndarray] = []
        self._rows: list[np.ndarray] = []

    def append(self, value: Any) -> None:
        self._rows.append(np.asarray(value))
        if len(self._rows) == self.CHUNK:
            self._done.append(np.array(self._rows))
            self._rows = []

    def array(self) -> np.ndarray:
        parts = [*self._done, np.array(self._rows)] if self._rows else self._done
        if not parts:
            return np.array([])
        return parts[0] if len(parts) == 1 else np.concatenate(parts)


def _real_rows(value: Any, real: np.ndarray, n: int) -> Any:
    """The rows ``real`` of a vector env's per-env info entry (``n`` rows); anything else as it is."""
    return value[real] if isinstance(value, np.ndarray) and value.shape[:1] == (n,) else value


def _episodes(
    m: _Member,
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
        m.reset(seed, _task(plant, env, sc))
        # one row per decision, preallocated: a list of (3,) arrays costs ~200 bytes a step (78 MB for
        # a 3,600 s scenario) instead of 24
        n_steps = sc.grid(plant)[0]
        gains = np.empty((n_steps, 3))
        trace = {k: _Rows() for k in trace_keys}
        t = 0
        while True:
            for k in trace_keys:
                trace[k].append(info[k])
            obs, _, te, tr, info = env.step(m.act(obs, info))
            gains[t] = info["gains"]
            t += 1
            if te or tr:
                break
            if t == n_steps:
                raise RuntimeError(f"the episode did not end within its scenario's {n_steps} steps")
        runs.append(
            Run(
                m.label,
                m.spec,
                sc,
                seed,
                dict(info["metrics"]),
                float(info["objective"]),
                gains if t == n_steps else gains[:t].copy(),
                {k: v.array() for k, v in trace.items()},
            )
        )
    env.close()
    return runs


def _actors(members: Sequence[_Member]) -> list[tuple[_Member, slice]]:
    """Who acts on which rows of ``_batched``'s vector env (member ``j`` owns ``BLOCK`` rows from
    ``j * BLOCK``): each member on its own, except runs of neighbours whose class can act as one
    (``stacked``, e.g. ``LearnedGainController``: the closed-loop phase's candidates), bit for bit alike."""
    out: list[tuple[_Member, slice]] = []
    i = 0
    while i < len(members):
        m, j = members[i], i + 1
        # only the package's own classes: a user's class keeps its own act (and its own errors)
        make = None if m.user else getattr(type(m.ctrl), "stacked", None)
        make = make if callable(make) else None
        while make and j < len(members) and type(members[j].ctrl) is type(m.ctrl) and not members[j].user:
            j += 1
        run = members[i:j]
        stack = make([x.ctrl for x in run]) if make is not None and len(run) > 1 else None
        if stack is None:
            out += [(x, slice((i + q) * BLOCK, (i + q + 1) * BLOCK)) for q, x in enumerate(run)]
        else:
            label = ",".join(x.label for x in run)
            out.append((_Member(label, "stacked", stack, False), slice(i * BLOCK, j * BLOCK)))
        i = j
    return out


def _batched(
    members: Sequence[_Member],
    scs: Sequence[Scenario],
    plant: PlantConfig,
    seed: int,
    trace_keys: Sequence[str],
) -> list[list[Run]]:
    """All scenarios through the vector env, ``BLOCK`` envs per controller at a time.

    Several controllers share one vector env (controller ``j`` drives envs ``j * BLOCK`` to
    ``(j + 1) * BLOCK``): the motors are simulated independently of each other, and every controller
    still sees a batch of ``BLOCK`` rows, so its records are those it gets alone, at a fraction of the
    per-step Python work of one vector env each."""
    from dcmotor_env.vector import DCMotorPIDVectorEnv

    k = len(members)
    n_env = BLOCK * k
    venv = DCMotorPIDVectorEnv(num_envs=n_env, preset=plant)
    runs: list[list[Run]] = [[] for _ in members]
    for b0 in range(0, len(scs), BLOCK):
        block = list(scs[b0 : b0 + BLOCK])
        n = len(block)
        padded = block + [block[-1]] * (BLOCK - n)
        obs, info = venv.reset(seed=[seed] * n_env, options={"scenarios": padded * k})
        for m in members:
            m.reset(seed, _task(plant, venv, None, padded))
        actors = _actors(members)
        t_max = max(s.grid(plant)[0] for s in block)
        live = np.zeros(n_env, dtype=bool)
        for j in range(k):
            live[j * BLOCK : j * BLOCK + n] = True
        # gains and traces of the real envs only, not of the padding copies: a block of one 3,600 s
        # scenario would otherwise hold 64 copies of its gains (553 MB)
        real = np.flatnonzero(live)
        pos = np.cumsum(live) - 1  # env -> its row in ``gains`` and ``trace``
        gains = np.zeros((real.size, t_max, 3))
        trace = {key: np.zeros((real.size, t_max, *np.shape(info[key])[1:])) for key in trace_keys}
        length = np.zeros(n_env, dtype=int)
        mets: list[dict[str, Any] | None] = [None] * n_env
        objs = np.zeros(n_env)
        action = np.zeros((n_env, 3))  # float64: holds any controller's action exactly
        for t in range(t_max):
            for key in trace_keys:
                trace[key][:, t] = _real_rows(info[key], real, n_env)
            for m, r in actors:
                if not live[r].any():  # its episodes have ended: as alone, it is not asked again
                    continue
                sub = info if r.stop - r.start == n_env else _rows(info, r, n_env)
                action[r] = m.act(obs[r], sub, r.stop - r.start)
            obs, _, te, tr, info = venv.step(action)
            gains[:, t] = info["gains"][real]
            length[live] = t + 1
            ended = (te | tr) & live
            for e in np.nonzero(ended)[0].tolist():
                mets[e] = dict(info["metrics"][e])
                objs[e] = float(info["objective"][e])
            live &= ~ended
            if not live.any():
                break
        for q, (m, out) in enumerate(zip(members, runs, strict=True)):
            for i, sc in enumerate(block):
                e = q * BLOCK + i
                met = mets[e]
                assert met is not None, "an episode did not end within its scenario's steps"
                out.append(
                    Run(
                        m.label,
                        m.spec,
                        sc,
                        seed,
                        met,
                        float(objs[e]),
                        gains[pos[e], : length[e]].copy(),
                        {key: v[pos[e], : length[e]].copy() for key, v in trace.items()},
                    )
                )
    venv.close()
    return runs


def _run_task(
    entries: Sequence[Entry],
    scs: Sequence[Scenario],
    plant: PlantConfig,
    seed: int,
    trace_keys: Sequence[str],
) -> list[list[Run]]:
    """The runs of each of ``entries``, in order (the batched ones sharing vector envs)."""
    from threadpoolctl import threadpool_limits

    # a controller's matrices are small: one BLAS thread is 4x faster than a pool, whose spinning
    # threads also starve every other process on the machine
    with threadpool_limits(limits=1, user_api="blas"):
        members = []
        for entry in entries:
            if not isinstance(entry, (tuple, list)):
                label, spec, ctrl = entry.label, entry.spec, entry.build(plant)
                user = entry.user
            else:
                label, ctrl = entry
                spec, user = getattr(ctrl, "spec", type(ctrl).__name__), False
            members.append(_Member(label, spec, ctrl, user))
        # batched instances share vector envs, each instance once per env (one given under two labels
        # would otherwise act twice per step); the others run one episode at a time
        groups: list[list[int]] = []
        out: list[list[Run]] = [[] for _ in members]
        for q, m in enumerate(members):
            if getattr(m.ctrl, "batched", False):
                g = next((g for g in groups if all(members[x].ctrl is not m.ctrl for x in g)), None)
                if g is None:
                    groups.append(g := [])
                g.append(q)
            else:
                out[q] = _episodes(m, scs, plant, seed, trace_keys)
        for g in groups:
            for q, runs in zip(
                g, _batched([members[x] for x in g], scs, plant, seed, trace_keys), strict=True
            ):
                out[q] = runs
        return out


def _chunks(n: int, k: int) -> list[range]:
    k = max(1, min(k, n))
    edges = np.linspace(0, n, k + 1).round().astype(int)
    return [range(int(a), int(b)) for a, b in itertools.pairwise(edges) if b > a]


def is_batched(entry: Entry) -> bool:
    """Whether ``entry`` acts on a vector env's batch (a factory says so itself)."""
    if not isinstance(entry, (tuple, list)):
        return entry.batched()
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

    ``controllers``: ``ControllerFactory``s such as ``agents.registry.ControllerSpec`` (built in the worker
    that runs them) or ``(label, controller)``
    pairs (run in this process). ``workers``: processes for the spec entries (0 or None: all cores); the
    records do not depend on it. ``trace_keys``: info entries to keep per decision (e.g. ``"features"``).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed = {seed!r}: must be an int >= 0")
    scs = [Scenario.from_dict(s) if isinstance(s, Mapping) else s for s in scenarios]  # as simulate takes
    if not scs:
        raise ValueError("scenarios: none given")
    bad = [i for i, s in enumerate(scs) if not isinstance(s, Scenario)]
    if bad:
        raise ValueError(f"scenarios[{bad[0]}] = {scs[bad[0]]!r}: must be a Scenario or its dict")
    if isinstance(trace_keys, str):  # "features" was read as the keys f, e, a, ...
        raise ValueError(
            f"trace_keys = {trace_keys!r}: must be a sequence of info keys, e.g. ({trace_keys!r},)"
        )
    controllers = list(controllers)  # read more than once below
    if not controllers:
        raise ValueError("controllers: none given")
    for e in controllers:
        if not isinstance(e, ControllerFactory) and not (
            isinstance(e, (tuple, list)) and len(e) == 2 and isinstance(e[0], str)
        ):
            raise ValueError(
                f"controller entry {e!r}: must be a ControllerSpec (agents.registry.parse_specs) or a"
                " (label, controller) pair"
            )
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 0
    ):
        raise ValueError(f"workers = {workers!r}: must be an int >= 0 (0 or None: all cores)")
    labels = [e[0] if isinstance(e, (tuple, list)) else e.label for e in controllers]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ValueError(f"controller labels must be distinct: {dup} used more than once")
    plant = _plant(preset)
    from joblib import cpu_count

    w = workers or cpu_count()
    # tasks: (entry indices, scenario range). Batched controllers share vector envs: those run here
    # form one task, the specs are split into one task per worker. Any other controller is one task
    # per worker's share of the scenarios (a spec) or one task (an instance).
    every = range(len(scs))
    here = [ci for ci, e in enumerate(controllers) if isinstance(e, (tuple, list))]
    specs = [ci for ci, e in enumerate(controllers) if not isinstance(e, (tuple, list))]
    here_b = [ci for ci in here if is_batched(controllers[ci])]
    specs_b = [ci for ci in specs if is_batched(controllers[ci])]
    local: list[tuple[list[int], range]] = [([ci], every) for ci in here if ci not in here_b]
    if here_b:
        local.append((here_b, every))
    remote = [([specs_b[i] for i in g], every) for g in _chunks(len(specs_b), w)]
    remote += [([ci], r) for ci in specs if ci not in specs_b for r in _chunks(len(scs), w)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(controllers) * len(scs), unit="run", desc="evaluate")
    results: dict[tuple[int, int], list[Run]] = {}

    def done(task: tuple[list[int], range], runs: list[list[Run]]) -> None:
        for ci, rs in zip(task[0], runs, strict=True):
            results[ci, task[1].start] = rs
            if bar is not None:
                bar.update(len(rs))
            if on_result is not None:
                on_result(rs)

    for task in local:
        done(
            task,
            _run_task(
                [controllers[ci] for ci in task[0]], [scs[i] for i in task[1]], plant, seed, trace_keys
            ),
        )
    if remote:
        from joblib import delayed

        from dcmotor_env.procs import close_quietly, parallel

        par = parallel(min(w, len(remote)), return_as="generator")
        gen = par(
            delayed(_run_task)(
                [controllers[ci] for ci in t[0]], [scs[i] for i in t[1]], plant, seed, trace_keys
            )
            for t in remote
        )
        try:
            for task, runs in zip(remote, gen, strict=True):
                done(task, runs)
        finally:
            close_quietly(gen)
    if bar is not None:
        bar.close()
    return [run for key in sorted(results) for run in results[key]]


def objectives(runs: Sequence[Run], label: str | None = None) -> np.ndarray:
    """The eq.-21 objectives of ``runs`` (of one controller label, if given), in order."""
    return np.array([r.objective for r in runs if label is None or r.controller == label])


def by_controller(runs: Sequence[Run]) -> Mapping[str, list[Run]]:
    out: dict[str, list[Run]] = {}
    for r in runs:
        out.setdefault(r.controller, []).append(r)
    return out
