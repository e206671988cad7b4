"""``dcmotor train-sb3``: PPO, SAC, TD3 or A2C choosing PID gains on ``DCMotorPID-v0``.

- ``--n-envs`` motors in one batched SB3 VecEnv (``agents.sb3_vec.DCMotorSB3VecEnv``: one kernel call
  for all, the same trajectories as SB3's ``DummyVecEnv`` of single envs), with ``VecMonitor`` recording
  each episode's eq.-21 objective and key metrics (OUT/monitor/train.monitor.csv);
- an ``EvalCallback`` on fixed held-out conditions (``Scenario.heldout(n_eval, 10_000 + seed)``, never
  the training draws' seeds) plus the geometric mean and the median of their eq.-21 objective
  (``eval/objective_geomean``, ``eval/objective_median``, logged at their own step); the geometric mean
  picks the model kept, because eq. 21 is bimodal here (upward steps J ~ 0.01, downward ~ 1-2): the
  median only sees the downward steps, while the geometric mean weighs a 2x change of either alike (it
  is what the reward with ``reward_j_scale`` optimises). Tensorboard logs in OUT/tb (SB3's standard
  tags), one line per evaluation on stderr (``progress=True``: SB3's progress bar instead);
- ``residual_base``: the policy learns a residual around the shipped gain table (``agents.sb3_vec``);
  SB3's ``EvalCallback`` is left out then (it steps a plain env), the objective evaluation stays;
- OUT/model.zip with OUT/model.json beside it (env spec, preset, seed, timesteps requested and run,
  the exact hyperparameters, versions, sha256 of the zip).

Hyperparameters come from RL Zoo files, ``agents/hyperparams/ALGO.yml`` (``--conf-file`` another one),
which ``python -m rl_zoo3.train`` reads too; ``hyperparams`` overrides them (``--hyperparams
n_steps:150 learning_rate:1e-4``, RL Zoo's syntax).
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import dcmotor_env
from agents.sb3 import ALGOS, POLICY, algo_class, residual_problem, write_metadata
from agents.sb3_vec import INFO_METRICS
from dcmotor_env.files import non_finite, sha256_file
from dcmotor_env.params import PlantConfig, get_preset
from dcmotor_env.scenario import Scenario
from experiments.sb3_config import PROGRESS, SB3Config
from experiments.summary import geomean

HYPERPARAMS = Path(__file__).resolve().parent.parent / "agents" / "hyperparams"
ENV_KEY = dcmotor_env.ENV_ID  # the RL Zoo files are keyed by the env id


def load_conf(algo: str, path: str | Path | None = None) -> dict[str, Any]:
    """The ``DCMotorPID-v0`` entry of an RL Zoo hyperparameter file (default: the repo's
    ``agents/hyperparams/ALGO.yml``) as ``{"n_envs", "n_timesteps", "hyperparams"}``. Read with
    ``yaml.safe_load``; ``policy_kwargs`` must be a mapping (RL Zoo also takes a Python string, which it
    evaluates: refused here, nothing from a file is executed)."""
    import yaml

    p = Path(path) if path is not None else HYPERPARAMS / f"{algo}.yml"
    try:
        doc = yaml.safe_load(p.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"--conf-file {p}: cannot read it ({type(e).__name__}: {str(e)[:100]})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get(ENV_KEY), dict):
        raise ValueError(f"--conf-file {p}: must map {ENV_KEY} to its hyperparameters (RL Zoo format)")
    entry = dict(doc[ENV_KEY])
    policy = entry.pop("policy", POLICY[algo])
    if policy != POLICY[algo]:
        raise ValueError(f"--conf-file {p}: policy = {policy!r}: must be {POLICY[algo]} for {algo}")
    if not isinstance(entry.get("policy_kwargs", {}), dict):
        raise ValueError(f"--conf-file {p}: policy_kwargs must be a mapping, not code to evaluate")
    n_envs, n_timesteps = entry.pop("n_envs", 1), entry.pop("n_timesteps", None)
    for name, val in (("n_envs", n_envs), ("n_timesteps", n_timesteps)):
        if isinstance(val, float) and val.is_integer():
            val = int(val)
        if isinstance(val, bool) or not isinstance(val, int) or val < 1:
            raise ValueError(f"--conf-file {p}: {name} = {val!r}: must be an int >= 1")
    root = HYPERPARAMS.parent.parent
    return {
        "path": str(p.resolve().relative_to(root)) if p.resolve().is_relative_to(root) else str(p),
        "n_envs": int(n_envs),
        "n_timesteps": int(n_timesteps),
        "hyperparams": check_hyperparams(algo, entry),
    }


INFO_KEYWORDS = ("objective", *INFO_METRICS)
#: the residual action map and a log-ratio-like reward (``DCMotorPIDEnv``): how the shipped RL models learn
RL_ENV_KWARGS: dict[str, Any] = {
    "action_map": "residual",
    "action_decades": [1, 1, 1],
    "reward_j_scale": 1e-3,
}
#: the options (beyond the hyperparameter files) the shipped models were trained with
#: (agents/checkpoints/README.md), the same for both presets; ``reproduce --full`` uses them. PPO learns
#: a residual around the preset's gain table.
_RECIPE: dict[str, dict[str, Any]] = {
    "ppo": {"env_kwargs": RL_ENV_KWARGS, "residual_base": "gain-table", "eval_freq": 500_000, "n_eval": 50},
    "sac": {"env_kwargs": RL_ENV_KWARGS, "eval_freq": 5_000},
}
#: per preset (the RL steps, which differ, are ``experiments.reproduce.SHIPPED_RL_STEPS``)
SHIPPED_RECIPE: dict[str, dict[str, dict[str, Any]]] = {"paper": _RECIPE, "realistic": _RECIPE}


class CycleScenarios(gym.Wrapper):
    """Resets through a fixed list of scenarios (the held-out evaluation conditions), in order."""

    def __init__(self, env: gym.Env, scenarios: list[Scenario]) -> None:
        super().__init__(env)
        self.scenarios = scenarios
        self.k = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        sc = self.scenarios[self.k % len(self.scenarios)]
        self.k += 1
        return self.env.reset(seed=seed, options=sc.to_dict())


def _median_objective(runs: Any) -> float:
    return float(np.median([r.objective for r in runs]))


def _geomean_objective(runs: Any) -> float:
    return geomean([r.objective for r in runs])


def train_sb3(
    algo: str,
    timesteps: int | None,
    out: str | Path,
    *,
    preset: str | PlantConfig = SB3Config.preset,
    seed: int = SB3Config.seed,
    n_eval: int = SB3Config.n_eval,
    eval_freq: int = SB3Config.eval_freq,
    progress: bool = PROGRESS,
    n_envs: int | None = SB3Config.n_envs,
    hyperparams: dict[str, Any] | None = SB3Config.hyperparams,
    env_kwargs: dict[str, Any] | None = SB3Config.env_kwargs,
    conf_file: str | Path | None = SB3Config.conf_file,
    residual_base: str | None = SB3Config.residual_base,
    residual_base_path: str | Path | None = SB3Config.residual_base_path,
    force: bool = False,
) -> dict[str, Any]:
    """Train ``algo`` with the RL Zoo file ``conf_file`` (default ``agents/hyperparams/ALGO.yml``);
    ``timesteps`` (None: the file's ``n_timesteps``), ``n_envs`` and ``hyperparams`` override it.
    ``residual_base``: learn a residual around that controller (``agents.sb3.RESIDUAL_BASES``; needs
    ``env_kwargs["action_map"] == "residual"``), the table at ``residual_base_path`` (None: the shipped
    one of the preset). ``preset``: a name or a ``PlantConfig`` (``--plant FILE``; the model's
    ``env_kwargs`` then record its ``to_dict()``). A folder that holds a finished model (``model.json``) is
    refused unless ``force``."""
    if algo not in ALGOS:
        raise ValueError(f"algo = {algo!r}: must be one of {ALGOS}")
    conf = load_conf(algo, conf_file)
    timesteps = conf["n_timesteps"] if timesteps is None else timesteps
    if isinstance(timesteps, bool) or not isinstance(timesteps, int) or timesteps < 1:
        raise ValueError(f"--timesteps {timesteps!r}: must be an int >= 1")
    n_envs = conf["n_envs"] if n_envs is None else n_envs
    checks = (("n_eval", n_eval, 1), ("eval_freq", eval_freq, 1), ("seed", seed, 0), ("n_envs", n_envs, 1))
    for name, val, lo in checks:
        if isinstance(val, bool) or not isinstance(val, int) or val < lo:
            raise ValueError(f"--{name.replace('_', '-')} {val!r}: must be an int >= {lo}")
    hp = {**conf["hyperparams"], **check_hyperparams(algo, hyperparams or {})}
    ekw = {
        "preset": preset if isinstance(preset, str) else preset.to_dict(),
        **check_env_kwargs(env_kwargs or {}),
    }
    if residual_base is not None:
        problem = residual_problem(residual_base, ekw.get("action_map", "log"))
        if problem:
            raise ValueError(f"--residual-base: {problem} (--env-kwargs action_map:residual)")
        if algo == "recurrentppo":
            raise ValueError("--residual-base: not available for recurrentppo")
    elif residual_base_path is not None:
        raise ValueError("--residual-base-table: needs --residual-base")
    probe_model(algo, hp, ekw, n_envs)
    from dcmotor_env.files import folder_lock

    with folder_lock(out):
        if (Path(out) / "model.json").exists() and not force:
            raise ValueError(
                f"--out {out}: holds a finished model; pass --force to overwrite it, or choose another --out"
            )
        return _train_sb3_locked(
            algo,
            timesteps,
            Path(out),
            ekw,
            seed,
            n_eval,
            eval_freq,
            progress,
            n_envs,
            hp,
            conf["path"],
            residual_base,
            None if residual_base_path is None else str(Path(residual_base_path).resolve()),
        )


def probe_model(algo: str, hp: dict[str, Any], env_kwargs: dict[str, Any], n_envs: int) -> None:
    """Build the model once on the training env's spaces, before any folder is made: a value of the
    wrong type (``learning_rate:"0.1"``) was an AssertionError traceback from deep inside SB3."""
    from agents.sb3_vec import DCMotorSB3VecEnv

    try:
        algo_class(algo)(POLICY[algo], DCMotorSB3VecEnv(n_envs, **env_kwargs), device="cpu", **schedules(hp))
    except (TypeError, ValueError, AssertionError, KeyError, RuntimeError, MemoryError, OverflowError) as e:
        msg = " ".join(str(e).split())[:300]
        raise ValueError(
            f"--hyperparams: {algo.upper()} refuses them, with --n-envs {n_envs} and the conf file's"
            f" ({type(e).__name__}: {msg})"
        ) from None


def check_env_kwargs(kw: dict[str, Any]) -> dict[str, Any]:
    """Env options for training (``action_map``, ``action_decades``, ``weights``, ``gain_bounds``,
    ``reward_j_scale``), validated by building the env once (``preset`` has its own argument)."""
    allowed = {"action_map", "action_decades", "weights", "gain_bounds", "reward_j_scale"}
    for key in kw:
        if key not in allowed:
            raise ValueError(
                f"--env-kwargs {key}: must be one of {sorted(allowed)} (--preset sets the preset)"
            )
    try:
        gym.make(dcmotor_env.ENV_ID, **kw).close()
    except (TypeError, ValueError) as e:
        raise ValueError(f"--env-kwargs {kw!r}: {e}") from None
    return dict(kw)


def check_hyperparams(algo: str, hp: dict[str, Any]) -> dict[str, Any]:
    """``hp`` if every key is a constructor argument of the algorithm (env, policy and the ones this
    command sets itself excluded); else a ValueError naming the key and the accepted ones."""
    import inspect

    reserved = {"policy", "env", "seed", "device", "tensorboard_log", "verbose", "_init_setup_model"}
    accepted = set(inspect.signature(algo_class(algo).__init__).parameters) - reserved - {"self"}
    for key in hp:
        if key not in accepted:
            raise ValueError(
                f"--hyperparams {key}: not a {algo.upper()} argument; accepted: {sorted(accepted)}"
            )
    for key, val in hp.items():
        if non_finite(val) is not None:  # JSON's NaN and Infinity: training ran on and produced NaN actions
            raise ValueError(f"--hyperparams {key}:{json.dumps(val)}: must hold finite numbers only")
        if isinstance(val, str) and val.startswith("lin_"):
            if key not in SCHEDULED:
                raise ValueError(f"--hyperparams {key}:{val}: lin_X is read for {', '.join(SCHEDULED)} only")
            try:
                x = float(val[4:])
            except ValueError:
                x = math.nan
            if not (math.isfinite(x) and x > 0):
                raise ValueError(f"--hyperparams {key}:{val}: lin_X takes a finite number X > 0")
    return dict(hp)


#: the hyperparameters RL Zoo reads ``lin_X`` for (``rl_zoo3.exp_manager``)
SCHEDULED = ("learning_rate", "clip_range", "clip_range_vf", "delta_std")


def schedules(hp: dict[str, Any]) -> dict[str, Any]:
    """RL Zoo's ``lin_X`` values as SB3 schedules: X times the remaining progress (X at the start, 0 at
    the end); every other value as it is. This is ``rl_zoo3.utils.linear_schedule``, written out because
    rl_zoo3 is only a dev extra here, not a dependency of ``dcmotor train-sb3``."""
    out = dict(hp)
    for key, val in hp.items():
        if key in SCHEDULED and isinstance(val, str) and val.startswith("lin_"):
            x = float(val[4:])
            out[key] = lambda progress_remaining, x=x: progress_remaining * x
    return out


def _train_sb3_locked(
    algo: str,
    timesteps: int,
    out: Path,
    env_kwargs: dict[str, Any],
    seed: int,
    n_eval: int,
    eval_freq: int,
    progress: bool,
    n_envs: int,
    hp: dict[str, Any],
    conf_path: str,
    residual_base: str | None = None,
    residual_base_path: str | None = None,
) -> dict[str, Any]:
    import stable_baselines3
    import torch
    from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from agents.sb3 import SB3Controller, load_base
    from agents.sb3_vec import DCMotorSB3VecEnv
    from dcmotor_env.evaluation import evaluate

    torch.set_num_threads(1)
    preset = env_kwargs["preset"]
    (out / "monitor").mkdir(parents=True, exist_ok=True)
    train_env = DCMotorSB3VecEnv(n_envs, residual_base, residual_base_path, **env_kwargs)
    own_map = train_env.policy_map  # what the policy's actions mean
    base_meta: dict[str, Any] | None = None
    eval_base = None  # the evaluations' own copy: the training env's base carries its envs' state
    if train_env.base is not None:
        base_meta = {"controller": residual_base, "sha256": train_env.base.meta["sha256"]}
        if residual_base_path is not None:  # else the shipped table of the preset
            base_meta["path"] = residual_base_path
        eval_base = load_base(base_meta["controller"], preset, base_meta["sha256"], residual_base_path)

    def controller(model: Any) -> SB3Controller:
        return SB3Controller(model, {}, action_map=own_map, base=eval_base)

    venv = VecMonitor(train_env, filename=str(out / "monitor" / "train"), info_keywords=INFO_KEYWORDS)
    venv.seed(seed)
    rollout = hp.get("n_steps", 1) * n_envs if algo in ("ppo", "a2c", "recurrentppo") else 1
    planned = -(-timesteps // rollout) * rollout
    if planned != timesteps:
        print(
            f"train-sb3: {algo.upper()} trains whole rollouts of n_steps x n_envs = {rollout} steps:"
            f" --timesteps {timesteps} runs {planned}",
            file=sys.stderr,
        )
    held = Scenario.heldout(n_eval, 10_000 + seed)
    # a VecMonitor like the training env (EvalCallback warns when their types differ)
    eval_env = VecMonitor(
        DummyVecEnv([lambda: CycleScenarios(gym.make(dcmotor_env.ENV_ID, **env_kwargs), held)])
    )
    model = algo_class(algo)(
        POLICY[algo],
        venv,
        seed=seed,
        tensorboard_log=str(out / "tb"),
        device="cpu",
        verbose=0,
        **schedules(hp),
    )

    best_path = out / ".best.zip"

    class ObjectiveEval(BaseCallback):
        """Geometric mean and median eq.-21 objective on the held-out conditions; keeps the model with the
        best geometric mean."""

        def __init__(self) -> None:
            super().__init__()
            self.history: list[tuple[int, float]] = []  # (step, geometric mean): the criterion
            self.medians: list[tuple[int, float]] = []
            self.best = (math.inf, -1)

        def _on_step(self) -> bool:
            if self.n_calls % max(1, eval_freq // n_envs) == 0:
                runs = evaluate([("policy", controller(self.model))], held, preset)
                j, med = _geomean_objective(runs), _median_objective(runs)
                self.logger.record("eval/objective_geomean", j)
                self.logger.record("eval/objective_median", med)
                self.logger.dump(self.num_timesteps)  # at the step it belongs to, not at the next dump
                self.history.append((self.num_timesteps, j))
                self.medians.append((self.num_timesteps, med))
                if j < self.best[0]:
                    self.best = (j, self.num_timesteps)
                    self.model.save(str(best_path))
                if not progress:
                    print(
                        f"train-sb3 {algo}: step {self.num_timesteps}/{planned}  eval objective geomean"
                        f" {j:.4g} median {med:.4g} (best geomean {self.best[0]:.4g} at {self.best[1]})"
                        f"  {time.perf_counter() - t0:.0f} s",
                        file=sys.stderr,
                        flush=True,
                    )
            return True

    obj_cb = ObjectiveEval()
    callbacks: list[BaseCallback] = [obj_cb]
    if residual_base is None:  # SB3's EvalCallback steps a plain env, which has no residual base
        callbacks.insert(
            0,
            EvalCallback(
                eval_env,
                n_eval_episodes=n_eval,
                eval_freq=max(1, eval_freq // n_envs),
                deterministic=True,
                best_model_save_path=None,
                verbose=0,
            ),
        )
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps, callback=callbacks, progress_bar=progress)
    seconds = time.perf_counter() - t0
    # model.zip is the best model on the evaluation conditions (SB3's EvalCallback convention);
    # last_model.zip is where training ended
    zip_path, last_path = out / "model.zip", out / "last_model.zip"
    tmp = out / ".last.tmp.zip"
    model.save(str(tmp))
    tmp.replace(last_path)
    final_runs = evaluate([("policy", controller(model))], held, preset)
    final, final_med = _geomean_objective(final_runs), _median_objective(final_runs)
    if best_path.exists() and obj_cb.best[0] < final:
        best_path.replace(zip_path)
        chosen, chosen_j = obj_cb.best[1], obj_cb.best[0]
        chosen_med = dict(obj_cb.medians)[chosen]
    else:
        best_path.unlink(missing_ok=True)
        shutil.copyfile(last_path, zip_path)
        chosen, chosen_j, chosen_med = int(model.num_timesteps), final, final_med
    meta = {
        "algo": algo,
        "env_id": dcmotor_env.ENV_ID,
        "env_kwargs": env_kwargs,
        "plant": get_preset(env_kwargs["preset"]).to_dict(),
        "seed": seed,
        "timesteps": int(model.num_timesteps),
        "timesteps_requested": timesteps,
        "n_envs": n_envs,
        "vec_env": "agents.sb3_vec.DCMotorSB3VecEnv",
        **({"residual_base": base_meta} if base_meta is not None else {}),
        "hyperparameters": hp,
        "conf_file": conf_path,
        # the architecture, as JSON: agents.sb3 rebuilds the policy from it without unpickling
        "policy_kwargs": dict(hp.get("policy_kwargs", {})),
        "package_version": dcmotor_env.__version__,
        "sb3_version": stable_baselines3.__version__,
        "train_seconds": seconds,
        "eval": {
            "scenarios": f"Scenario.heldout({n_eval}, {10_000 + seed})",
            "criterion": "objective_geomean",
            "objective_geomean": chosen_j,
            "objective_median": chosen_med,
            "selected_at_timesteps": chosen,
            "final_objective_geomean": final,
            "final_objective_median": final_med,
            "history": obj_cb.history,
            "history_median": obj_cb.medians,
        },
        "sha256": sha256_file(zip_path),
    }
    # sealed (agents.sb3.SEALED hashed), strict JSON, written to a temp file and os.replace'd
    meta = write_metadata(out / "model.json", meta)
    venv.close()  # flushes and closes the Monitor files
    eval_env.close()
    write_training_curve(out, meta, held)
    return meta


def _curve_points(meta: dict[str, Any]) -> list[tuple[float, float]]:
    """The evaluations during training and the final one (at the last step)."""
    pts = [(float(a), float(b)) for a, b in meta["eval"]["history"]]
    if not pts or pts[-1][0] < meta["timesteps"]:
        pts.append((float(meta["timesteps"]), float(meta["eval"]["final_objective_geomean"])))
    return pts


def write_training_curve(folder: str | Path, meta: dict[str, Any], held: Sequence[Scenario]) -> Path:
    """OUT/training_curve.png from a run's ``model.json`` contents ``meta``: the geometric-mean evaluation
    objective against steps, the selected model, and the documented fixed PID's on the same evaluation
    conditions ``held``."""
    from agents.fixed import FixedController
    from dcmotor_env.evaluation import evaluate
    from experiments.figures import training_curve_figure

    fixed_pid = FixedController()
    fixed = _geomean_objective(evaluate([("fixed", fixed_pid)], held, meta["env_kwargs"]["preset"]))
    path = Path(folder) / "training_curve.png"
    training_curve_figure(
        path,
        _curve_points(meta),
        f"{meta['algo'].upper()} on DCMotorPID-v0, {meta['n_envs']} envs;"
        f" evaluation: {meta['eval']['scenarios']}\n"
        + ", ".join(f"{k}={v}" for k, v in meta["env_kwargs"].items()),
        selected=meta["eval"]["selected_at_timesteps"],
        references={f"fixed PID ({', '.join(f'{g:g}' for g in fixed_pid.gains)})": fixed},
        stat="geometric mean",
    )
    return path
