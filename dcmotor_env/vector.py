"""``DCMotorPIDVectorEnv``: N copies of ``DCMotorPID-v0`` stepped by one kernel call.

``gym.make_vec("DCMotorPID-v0", num_envs=N, vectorization_mode="vector_entry_point", **env_kwargs)``.
Semantics match ``gym.vector.SyncVectorEnv`` over N single envs: seeds ``seed + i``, next-step autoreset
(the step after an episode ends returns the reset observation with reward 0), infos as dicts of arrays with
``_key`` masks. ``reset(options={"scenarios": [s_0, ..., s_{N-1}]})`` gives each env its own scenario
(a ``Scenario`` or its dict form); other options apply to every env, as with ``SyncVectorEnv``. Autoresets
draw from each env's own generator (or the ``scenario`` argument); so does ``reset()`` without a seed
(before 2026-12 it reseeded every env from the OS's entropy). A refused reset changes nothing: not the
episodes, nor any generator.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from dcmotor_env import metrics as mt
from dcmotor_env.batch import MotorBatch, accepted_substeps
from dcmotor_env.env import EnvConfig, check_action, noise_keys, observe, potential
from dcmotor_env.params import RPM_PER_RAD_S, GainBounds, PlantConfig
from dcmotor_env.scenario import Scenario


class DCMotorPIDVectorEnv(gym.vector.VectorEnv):
    """N DC motors under PID gain scheduling; see ``DCMotorPIDEnv`` for the task. One kernel call per step."""

    metadata: dict[str, Any] = {  # noqa: RUF012
        "render_modes": [],
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        preset: str | PlantConfig = "paper",
        gain_bounds: GainBounds | Sequence[Sequence[float]] | None = None,
        action_map: str = "log",
        action_decades: Sequence[float] = (3.0, 3.0, 4.0),
        weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
        scenario: Scenario | Mapping[str, Any] | str | None = None,
        render_mode: str | None = None,
        reward_j_scale: float = 1.0,
    ) -> None:
        ok = isinstance(num_envs, (int, np.integer)) and not isinstance(num_envs, (bool, np.bool_))
        if not ok or num_envs < 1:
            raise ValueError(f"num_envs = {num_envs!r}: must be an int >= 1")
        num_envs = int(num_envs)
        if render_mode is not None:
            raise ValueError(
                f"render_mode = {render_mode!r}: the vector env does not render; use the single env"
            )
        self.config = EnvConfig.build(
            preset, gain_bounds, action_map, action_decades, weights, scenario, reward_j_scale
        )
        self.num_envs = num_envs
        self.render_mode = None
        self.single_observation_space = self.config.observation_space()
        self.single_action_space = self.config.action_space()
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._mb = MotorBatch(self.config.plant, num_envs)
        self._w = np.asarray(self.config.weights)
        self._per = self.config.plant.substeps_per_control
        self._rngs: list[np.random.Generator] = [seeding.np_random(None)[0] for _ in range(num_envs)]
        self._phi = np.zeros(num_envs)
        self._autoreset = np.zeros(num_envs, dtype=bool)
        self._gains = np.zeros((num_envs, 3))
        self._scenarios: list[Scenario | None] = [None] * num_envs
        self._was_reset = False

    def action_to_gains(self, action: Any) -> np.ndarray:
        return self.config.action_map.to_gains(np.asarray(action, dtype=np.float64))

    def gains_to_action(self, gains: Any, dtype: type = np.float32) -> np.ndarray:
        """As ``DCMotorPIDEnv.gains_to_action`` (``dtype=np.float64`` applies exactly those gains)."""
        return self.config.action_map.to_action(np.asarray(gains, dtype=np.float64), dtype=dtype)

    @property
    def scenarios(self) -> list[Scenario | None]:
        return list(self._scenarios)

    def _reset_envs(
        self, ids: np.ndarray, options: Mapping[str, Any] | None, per_env: Sequence[Any] | None = None
    ) -> None:
        if per_env is not None:
            scens = [self.config.pick_scenario(per_env[i], self._rngs[i]) for i in ids]
        else:
            scens = [self.config.pick_scenario(options, self._rngs[i]) for i in ids]
        self._mb.reset(scens, ids, noise_keys=noise_keys(self._mb, [self._rngs[i] for i in ids]))
        for i, s in zip(ids, scens, strict=True):  # after the batch accepted them (a refusal changes nothing)
            self._scenarios[i] = s
        self._phi[ids] = potential(
            self._mb, self._w, self.config.reward_j_scale, np.zeros(self.num_envs, dtype=bool)
        )[ids]
        self._gains[ids] = 0.0
        self._autoreset[ids] = False

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        n = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * n
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(n)]
        else:
            if isinstance(seed, (str, bytes, bool)) or not isinstance(seed, Sequence | np.ndarray):
                raise ValueError(f"seed = {seed!r}: must be an int, None, or a list of num_envs ints or None")
            seeds = list(seed)
            for x in seeds:
                if x is not None and (isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < 0):
                    raise ValueError(f"seed list {seeds!r}: each seed must be an int >= 0 or None")
            seeds = [None if x is None else int(x) for x in seeds]
            if len(seeds) != n:
                raise ValueError(f"seed list has length {len(seeds)}: must match num_envs = {n}")
        opts = dict(options) if options else {}
        mask = opts.pop("reset_mask", None)
        if mask is None:
            ids = np.arange(n)
        else:
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != (n,):
                raise ValueError(f"options['reset_mask'] has shape {mask.shape}: must be ({n},)")
            ids = np.nonzero(mask)[0]
        rngs, states = list(self._rngs), [r.bit_generator.state for r in self._rngs]
        try:
            return self._reset_checked(seeds, opts, mask, ids)
        except BaseException:  # a refused reset loses nothing: not the episodes, nor the draws to come
            self._rngs = rngs
            for r, st in zip(rngs, states, strict=True):
                r.bit_generator.state = st
            raise

    def _reset_checked(
        self, seeds: list[int | None], opts: dict[str, Any], mask: np.ndarray | None, ids: np.ndarray
    ) -> tuple[np.ndarray, dict[str, Any]]:
        n = self.num_envs
        for i in ids:
            if seeds[i] is not None:  # seed=None continues each generator, as gymnasium's vector envs do
                self._rngs[i] = seeding.np_random(seeds[i])[0]
        per_env = opts.pop("scenarios", None)
        if per_env is not None:  # checked whole, before the envs a reset_mask leaves alone are skipped
            if opts:
                raise ValueError(f"options: 'scenarios' cannot be combined with {sorted(opts)}")
            if isinstance(per_env, (str, bytes, Mapping)) or not isinstance(per_env, Sequence):
                raise ValueError(
                    f"options['scenarios'] = {per_env!r}: must be a list of num_envs = {n} entries"
                )
            if len(per_env) != n:
                raise ValueError(f"options['scenarios'] has {len(per_env)} entries: must be num_envs = {n}")
            per_env = [s.to_dict() if isinstance(s, Scenario) else s for s in per_env]
            for i in np.setdiff1d(np.arange(n), ids):  # not reset, but a bad entry is still a mistake
                try:  # as the motors check it, drawing any missing key from a generator of its own
                    accepted_substeps(
                        self.config.pick_scenario(per_env[i], np.random.default_rng(0)), self.config.plant
                    )
                except ValueError as e:
                    raise ValueError(f"options['scenarios'][{i}] (not reset by reset_mask): {e}") from None
        if ids.size == 0:  # nothing to reset (gymnasium's semantics): the current state
            if not self._was_reset:
                raise gym.error.ResetNeeded(
                    "reset(): the first reset must reset every env (reset_mask all False)"
                )
            return observe(self._mb), self._infos(np.zeros(n, dtype=bool))
        if mask is not None and not self._was_reset and ids.size != n:
            raise gym.error.ResetNeeded("reset(): the first reset must reset every env")
        self._reset_envs(ids, opts or None, per_env)
        self._was_reset = True
        return observe(self._mb), self._infos(np.zeros(n, dtype=bool))

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._was_reset:
            raise gym.error.ResetNeeded("step(): call reset() before the first step")
        a = check_action(actions, self.num_envs)
        mb = self._mb
        gains = self.config.action_map.to_gains(a)
        self._gains[:] = gains
        mb.advance(gains, self._per)
        terminated = mb.diverged
        truncated = (mb.step_index >= mb.n_substeps) & ~terminated
        end = terminated | truncated
        phi = potential(mb, self._w, self.config.reward_j_scale, end)
        reward = self._phi - phi
        self._phi = phi
        ended = end & ~self._autoreset
        infos = self._infos(ended)
        if self._autoreset.any():
            ids = np.nonzero(self._autoreset)[0]
            self._reset_envs(ids, None)
            reward[ids] = 0.0
            terminated[ids] = False
            truncated[ids] = False
            fresh = self._infos(np.zeros(self.num_envs, dtype=bool))
            for key, arr in fresh.items():
                if not key.startswith("_") and key in infos:
                    infos[key][ids] = arr[ids]
        obs = observe(mb)
        self._autoreset = terminated | truncated
        return obs, reward, terminated, truncated, infos

    def _infos(self, ended: np.ndarray) -> dict[str, Any]:
        mb = self._mb
        n = self.num_envs
        on = np.ones(n, dtype=bool)
        info: dict[str, Any] = {
            "time_s": mb.time_s,
            "omega_rpm": mb.omega_rad_s * RPM_PER_RAD_S,
            "measured_omega_rpm": mb.measured_omega_rad_s * RPM_PER_RAD_S,
            "setpoint_rpm": mb.setpoint_rad_s * RPM_PER_RAD_S,
            "voltage_v": mb.voltage_v.copy(),
            "current_a": mb.current_a.copy(),
            "load_torque_nm": mb.load_nm.copy(),
            "gains": self._gains.copy(),
            "features": mb.features(),
        }
        for key in list(info):
            info["_" + key] = on
        if ended.any():
            mets = np.full(n, None, dtype=object)
            # eq. 21 for all motors in one call (what episode_objective gives from the segments' metrics)
            objs = np.where(ended, mb.objective(self._w), 0.0)
            for i in np.nonzero(ended)[0]:
                mets[i] = mt.aggregate(mb.segment_metrics(int(i)))
            info["metrics"], info["_metrics"] = mets, ended.copy()
            info["objective"], info["_objective"] = objs, ended.copy()
        return info
