"""``DCMotorSB3VecEnv``: an SB3 ``VecEnv`` whose N envs are one ``DCMotorPIDVectorEnv`` (one kernel call).

The pattern of Isaac Lab's ``Sb3VecEnvWrapper``: SB3 trains on N motors advanced together instead of N
Python env copies. It follows SB3's ``VecEnv`` contract exactly as ``DummyVecEnv`` over N single
``DCMotorPID-v0`` envs does (``tests/agents/test_sb3_vec.py`` checks identical trajectories):

- ``step`` returns ``dones = terminated | truncated``; a finished env is reset in the same step, its last
  observation in ``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"] = truncated
  and not terminated``;
- ``seed(s)`` gives env i the seed ``s + i`` at the next ``reset()``; ``set_options`` passes per-env reset
  options (scenario dicts, ``{"scenario": "trial1"}``); later resets draw from each env's own generator;
- ``infos[i]`` holds the single env's info keys (``time_s``, ``omega_rpm``, ..., ``features``) and, when
  an episode ends, ``metrics`` and ``objective`` plus the ``INFO_METRICS`` as top-level numbers, so that
  ``VecMonitor(info_keywords=...)`` can record them. ``VecNormalize`` wraps it like any VecEnv;
- the options of ``DCMotorPID-v0`` are keywords, or ``env_kwargs={...}`` as SB3's ``make_vec_env`` takes
  them (merged; an option given both ways, or one that is not an option, is a TypeError naming it).

``residual_base="gain-table"`` (with ``action_map="residual"``): residual learning around a classical
controller. The action 0 is the gains the shipped gain table (or the one at ``residual_base_path``)
chooses for each env's set-point segment, and each coordinate moves its gain by ``action_decades`` either
way (``agents.sb3.residual_gains``, the same map ``SB3Controller`` acts through); the motors themselves
run on the default action map.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from dcmotor_env.env import check_action
from dcmotor_env.vector import DCMotorPIDVectorEnv

if TYPE_CHECKING:
    from agents.gain_table import GainTableController

#: metrics copied to top-level info keys when an episode ends (VecMonitor's ``info_keywords``)
INFO_METRICS = ("rise_time_s", "settling_time_s", "overshoot_pct", "steady_state_error_rpm")
_STEP_KEYS = (
    "time_s",
    "omega_rpm",
    "measured_omega_rpm",
    "setpoint_rpm",
    "voltage_v",
    "current_a",
    "load_torque_nm",
)


#: what a ``make_vec_env`` habit may pass that is not an env option here, and what to do instead
_NOT_ENV_OPTIONS = {
    "n_envs": "give the number of motors as num_envs (the first argument)",
    "seed": "call .seed(s) before reset() (SB3's VecEnv API: env i gets s + i)",
    "env_id": "the env is always DCMotorPID-v0",
    "residual_base": "pass residual_base= to DCMotorSB3VecEnv itself, not in env_kwargs",
    "residual_base_path": "pass residual_base_path= to DCMotorSB3VecEnv itself, not in env_kwargs",
}


def _env_options() -> tuple[str, ...]:
    """The options of ``DCMotorPID-v0`` (its vector env's keywords but ``num_envs``)."""
    params = inspect.signature(DCMotorPIDVectorEnv.__init__).parameters
    return tuple(k for k in params if k not in ("self", "num_envs"))


def merge_env_kwargs(env_kwargs: Mapping[str, Any] | None, direct: Mapping[str, Any]) -> dict[str, Any]:
    """The env options of ``DCMotorSB3VecEnv(..., env_kwargs={...}, **direct)``: both merged, as SB3's
    ``make_vec_env(env_kwargs=...)`` users pass them. TypeError naming the keyword for one given both
    ways, for ``env_kwargs`` that are not a mapping of names, and for a name that is not an option of
    ``DCMotorPID-v0``."""
    if env_kwargs is None:
        env_kwargs = {}
    if not isinstance(env_kwargs, Mapping) or not all(isinstance(k, str) for k in env_kwargs):
        raise TypeError(
            f"DCMotorSB3VecEnv: env_kwargs = {env_kwargs!r:.80}: must be a dict of DCMotorPID-v0 options"
        )
    both = sorted(set(env_kwargs) & set(direct))
    if both:
        raise TypeError(
            f"DCMotorSB3VecEnv: {both[0]!r} given both in env_kwargs and as a keyword; give it once"
        )
    merged = {**env_kwargs, **direct}
    options = _env_options()
    for key in merged:
        if key not in options:
            how = "env_kwargs key" if key in env_kwargs else "keyword"
            hint = _NOT_ENV_OPTIONS.get(key, f"its options: {', '.join(options)}")
            raise TypeError(f"DCMotorSB3VecEnv: {how} {key!r} is not an option of DCMotorPID-v0; {hint}")
    return merged


class DCMotorSB3VecEnv(VecEnv):
    """``num_envs`` motors for SB3. The options of ``DCMotorPID-v0`` (preset, action_map, weights, ...)
    are keywords, or ``env_kwargs={...}`` as with SB3's ``make_vec_env`` (or both, each option once)."""

    def __init__(
        self,
        num_envs: int,
        residual_base: str | None = None,
        residual_base_path: str | None = None,
        *,
        env_kwargs: Mapping[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        env_kwargs = merge_env_kwargs(env_kwargs, kwargs)
        self.base: GainTableController | None = None
        if residual_base is not None:
            from agents.sb3 import base_task, load_base, residual_problem
            from dcmotor_env.controller import Task

            problem = residual_problem(residual_base, env_kwargs.get("action_map", "log"))
            if problem:
                raise ValueError(f"{problem} (env option action_map='residual')")
            inner = {k: x for k, x in env_kwargs.items() if k not in ("action_map", "action_decades")}
            self.venv = DCMotorPIDVectorEnv(num_envs=num_envs, **inner)
            cfg = self.venv.config
            # the policy's map: the inner env's box and (unless given) its decades, residual
            decades = env_kwargs.get("action_decades", cfg.action_map.decades)
            self.policy_map = replace(cfg.action_map, kind="residual", decades=tuple(decades))
            self.base = load_base(residual_base, cfg.plant.name, path=residual_base_path)
            self._task = base_task(Task(None, cfg.plant, cfg.action_map))
        else:
            self.venv = DCMotorPIDVectorEnv(num_envs=num_envs, **env_kwargs)
            self.policy_map = self.venv.config.action_map
        super().__init__(num_envs, self.venv.single_observation_space, self.venv.single_action_space)
        self._actions: np.ndarray | None = None
        self._last: tuple[np.ndarray, dict[str, Any]] | None = None  # what the base controller reads
        self.render_mode = None

    # -- SB3 VecEnv API ------------------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        seeds = list(self._seeds)
        opts = [o if o else None for o in self._options]
        # reset_mask: an env without a new seed keeps its generator, as a single env's reset(seed=None)
        options: dict[str, Any] = {"reset_mask": np.ones(self.num_envs, dtype=bool)}
        if any(o is not None for o in opts):
            options["scenarios"] = opts
        obs, info = self.venv.reset(seed=seeds, options=options)
        if self.base is not None:
            self.base.reset(None, self._task)
            self._last = (obs, info)
        self.reset_infos = self._split(info)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        # checked as the env checks them (real, finite, the shape, far outside the box warns) before a
        # residual base turns them into gains
        self._actions = check_action(actions, self.num_envs)
        if self.base is not None:
            from agents.sb3 import residual_gains

            if self._last is None:
                raise RuntimeError("step_async() before reset()")
            gains = residual_gains(self.base, self.policy_map, self._actions, *self._last)
            self._actions = self.venv.config.action_map.to_action(gains)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        self._actions = None
        dones = terminated | truncated
        infos = self._split(info)
        for i in np.flatnonzero(dones):
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            infos[i]["terminal_observation"] = obs[i].copy()
        for i in np.flatnonzero(~dones):
            infos[i]["TimeLimit.truncated"] = False
        if dones.any():
            obs, info = self.venv.reset(options={"reset_mask": dones})
            for i, d in zip(np.flatnonzero(dones), self._split(info)[dones], strict=True):
                self.reset_infos[i] = d
            if self.base is not None:
                self.base.restart(dones)
        if self.base is not None:
            self._last = (obs, info)
        return obs, reward.astype(np.float32), dones, infos

    def _split(self, info: dict[str, Any]) -> Any:
        """The vector env's dict of arrays as one info dict per env (an object array, indexable by masks)."""
        n = self.num_envs
        out = np.empty(n, dtype=object)
        cols = {k: info[k].tolist() for k in _STEP_KEYS}
        gains, feats = info["gains"], info["features"]
        for i in range(n):
            out[i] = {k: cols[k][i] for k in _STEP_KEYS}
            out[i]["gains"] = gains[i]
            out[i]["features"] = feats[i]
        if "objective" in info:
            for j in np.flatnonzero(info["_objective"]).tolist():
                out[j]["metrics"] = info["metrics"][j]
                out[j]["objective"] = float(info["objective"][j])
                for k in INFO_METRICS:
                    out[j][k] = float(info["metrics"][j][k])
        return out

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self.venv, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(f"set_attr({attr_name!r}): the motors share one vector env; rebuild it instead")

    def env_method(
        self, method_name: str, *args: Any, indices: VecEnvIndices = None, **kwargs: Any
    ) -> list[Any]:
        if method_name in ("action_to_gains", "gains_to_action"):
            return [getattr(self.venv, method_name)(*args, **kwargs) for _ in self._indices(indices)]
        raise AttributeError(f"env_method({method_name!r}): not available on the batched env")

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False] * len(self._indices(indices))

    def _indices(self, indices: VecEnvIndices) -> Sequence[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return list(indices)


__all__ = ["INFO_METRICS", "DCMotorSB3VecEnv", "merge_env_kwargs"]
