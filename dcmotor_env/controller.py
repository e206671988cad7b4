"""The controller interface every agent implements, the task description a controller may use, and the
factory protocol of controllers built by name where they run (``agents.registry.ControllerSpec``)."""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from dcmotor_env.actions import ActionMap
from dcmotor_env.params import PlantConfig
from dcmotor_env.scenario import Scenario


@dataclass(frozen=True)
class Task:
    """What an episode is: the scenario, the plant, the env's action map and eq.-21 weights.

    Most controllers ignore it; an oracle (the GA per scenario) needs it. When a ``batched`` controller
    runs many envs at once, ``scenario`` is None and ``scenarios`` holds each env's scenario.
    """

    scenario: Scenario | None
    plant: PlantConfig
    action_map: ActionMap
    weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    scenarios: tuple[Scenario, ...] = ()


@runtime_checkable
class Controller(Protocol):
    """``reset`` at the start of every episode; ``act`` every 0.01 s with the env's observation and info,
    returning an action in the env's action space (``Box(-1, 1, (3,))``; float32, or float64, which
    the env maps to gains in float64 without rounding them to float32 first).

    A controller that decides gains derives from ``GainController`` (``output = "gains"``), which maps
    them to the action in one place; any other returns actions (``output = "action"``, the default).
    A controller whose class sets ``batched = True`` also acts on a vector env's batch: observations
    (N, 5) and infos of arrays in, actions (N, 3) out, one row per env; the evaluation harness then runs
    all its scenarios through the vector env in one pass.
    """

    def reset(self, seed: int | None = None) -> None: ...

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray: ...


class GainController:
    """Base of the controllers that decide gains (Kp, Ki, Kd) rather than actions (``output = "gains"``):
    a subclass implements ``decide_gains(obs, info)`` ((3,), or (N, 3) on a batch) and keeps the task's
    ``action_map``; ``act`` turns them into the env's action, the one place where a controller's gains
    become an action. ``action_dtype`` is that action's precision: float32, the action space's own (what
    a policy that outputs actions would give), or float64, which the env maps back without rounding, so
    that stated gains (fixed gains, the GA oracle's) are applied as they are."""

    output: ClassVar[str] = "gains"
    action_dtype: ClassVar[type] = np.float32
    action_map: ActionMap

    def decide_gains(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        raise NotImplementedError

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        return self.action_map.to_action(self.decide_gains(obs, info), self.action_dtype)


def reset_controller(ctrl: Controller, seed: int | None, task: Task) -> None:
    """Call ``ctrl.reset``, passing ``task=`` only to controllers whose ``reset`` accepts it."""
    params = inspect.signature(ctrl.reset).parameters
    if "task" in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        ctrl.reset(seed=seed, task=task)  # type: ignore[call-arg]
    else:
        ctrl.reset(seed=seed)


@runtime_checkable
class ControllerFactory(Protocol):
    """A controller described rather than given: built by ``build`` in the worker process that runs it
    (so it must pickle). ``label`` names its runs, ``spec`` its description; ``user`` says its errors
    are a user's (reported with its label); ``batched()`` whether what it builds acts on batches."""

    @property
    def label(self) -> str: ...

    @property
    def spec(self) -> str: ...

    @property
    def user(self) -> bool: ...

    def build(self, preset: Any = "paper") -> Any: ...

    def batched(self) -> bool: ...
