"""dcmotor_env: an exact DC-motor + discrete-PID simulator, the paper's metrics, and ``DCMotorPID-v0``.

``import dcmotor_env`` registers the Gymnasium env ``DCMotorPID-v0``. It needs numpy, numba, scipy and
gymnasium only (no torch): the plant, the kernel, scenarios, metrics, the envs, the controller protocol,
the evaluation harness (``evaluate``: controllers on scenarios -> run records) and the time-optimal bound of
a step (``time_optimal``: the fastest admissible transfer, a reference for controllers).
"""

from __future__ import annotations

from dcmotor_env import metrics
from dcmotor_env.bounds import TimeOptimal, time_optimal, time_optimal_objectives
from dcmotor_env.controller import Controller, ControllerFactory, GainController, Task
from dcmotor_env.env import DCMotorPIDEnv
from dcmotor_env.evaluation import Run, evaluate
from dcmotor_env.params import PRESETS, GainBounds, MotorParams, PlantConfig, get_preset
from dcmotor_env.registration import register_envs
from dcmotor_env.scenario import Scenario
from dcmotor_env.simulate import SimResult, simulate
from dcmotor_env.vector import DCMotorPIDVectorEnv

__version__ = "0.1.0"
ENV_ID = "DCMotorPID-v0"

register_envs()

__all__ = [
    "ENV_ID",
    "PRESETS",
    "Controller",
    "ControllerFactory",
    "DCMotorPIDEnv",
    "DCMotorPIDVectorEnv",
    "GainBounds",
    "GainController",
    "MotorParams",
    "PlantConfig",
    "Run",
    "Scenario",
    "SimResult",
    "Task",
    "TimeOptimal",
    "evaluate",
    "get_preset",
    "metrics",
    "simulate",
    "time_optimal",
    "time_optimal_objectives",
]
