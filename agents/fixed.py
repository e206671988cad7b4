"""A PID with constant gains: the baseline every adaptive scheme has to beat."""

from __future__ import annotations

from typing import Any

import numpy as np

from dcmotor_env.actions import ActionMap
from dcmotor_env.controller import GainController, Task
from dcmotor_env.params import NOMINAL_GAINS, GainBounds

__all__ = ["NOMINAL_GAINS", "FixedController"]


def check_in_bounds(gains: np.ndarray, bounds: GainBounds, what: str | None = None) -> None:
    """Refuse gains outside the env's gain box: the env would clip them, and a run reported as Kp = 100
    would be a run of Kp = 10. ``what`` names their source in the message (default: the gains)."""
    for name, g, lo, hi in zip(("Kp", "Ki", "Kd"), gains, bounds.low, bounds.high, strict=True):
        if not lo <= g <= hi:
            src = what or f"gains = {tuple(float(x) for x in gains)}"
            raise ValueError(
                f"{src}: {name} = {g:g} is outside the env's gain bounds [{lo:g}, {hi:g}] (the env would"
                " clip it)"
            )


class FixedController(GainController):
    """Always the same (Kp, Ki, Kd), applied exactly (a float64 action of the task's action map)."""

    #: acts on a batch of envs (the harness runs it through the vector env)
    batched = True
    action_dtype = np.float64  # these gains, not their float32 rounding

    def __init__(self, gains: tuple[float, float, float] = NOMINAL_GAINS) -> None:
        g = np.asarray(gains, dtype=np.float64)
        if g.shape != (3,) or not np.all(np.isfinite(g)) or np.any(g < 0):
            raise ValueError(f"gains = {gains!r}: must be 3 finite numbers >= 0 (Kp, Ki, Kd)")
        self.gains = g
        self.action_map = ActionMap()  # reset takes the task's

    def reset(self, seed: int | None = None, task: Task | None = None) -> None:
        self.action_map = task.action_map if task is not None else ActionMap()
        check_in_bounds(self.gains, self.action_map.bounds)

    def decide_gains(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        o = np.asarray(obs)
        return np.tile(self.gains, (o.shape[0], 1)) if o.ndim == 2 else self.gains.copy()
