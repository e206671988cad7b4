"""A PID with constant gains: the baseline every adaptive scheme has to beat."""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.base import Task
from dcmotor_env.actions import ActionMap
from dcmotor_env.params import NOMINAL_GAINS

__all__ = ["NOMINAL_GAINS", "FixedController"]


class FixedController:
    """Always the same (Kp, Ki, Kd), mapped to the env's action by the task's action map."""

    #: acts on a batch of envs (the harness runs it through the vector env)
    batched = True

    def __init__(self, gains: tuple[float, float, float] = NOMINAL_GAINS) -> None:
        g = np.asarray(gains, dtype=np.float64)
        if g.shape != (3,) or not np.all(np.isfinite(g)) or np.any(g < 0):
            raise ValueError(f"gains = {gains!r}: must be 3 finite numbers >= 0 (Kp, Ki, Kd)")
        self.gains = g
        self._action = ActionMap().to_action(g)

    def reset(self, seed: int | None = None, task: Task | None = None) -> None:
        amap = task.action_map if task is not None else ActionMap()
        self._action = amap.to_action(self.gains)

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        o = np.asarray(obs)
        return np.tile(self._action, (o.shape[0], 1)) if o.ndim == 2 else self._action.copy()
