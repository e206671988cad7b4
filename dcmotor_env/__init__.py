"""dcmotor_env: an exact DC-motor + discrete-PID simulator, the paper's metrics, and ``DCMotorPID-v0``.

``import dcmotor_env`` registers the Gymnasium env ``DCMotorPID-v0``.
"""

from __future__ import annotations

from dcmotor_env import metrics
from dcmotor_env.params import PRESETS, GainBounds, MotorParams, PlantConfig, get_preset
from dcmotor_env.registration import register_envs
from dcmotor_env.scenario import Scenario
from dcmotor_env.simulate import SimResult, simulate

__version__ = "0.1.0"
ENV_ID = "DCMotorPID-v0"

register_envs()

__all__ = [
    "ENV_ID",
    "PRESETS",
    "GainBounds",
    "MotorParams",
    "PlantConfig",
    "Scenario",
    "SimResult",
    "get_preset",
    "metrics",
    "simulate",
]
