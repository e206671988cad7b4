"""Controllers by name: ``fixed``, ``ga-oracle``, ``lstm``, ``ann``, ``ppo``, ``sac``, ``td3``, ``a2c``,
or ``module:Class`` for a user's own; ``NAME=PATH`` loads that artifact instead of the shipped one."""

from __future__ import annotations

import importlib
from typing import Any

NAMES = ("fixed", "ga-oracle", "lstm", "ann", "ppo", "sac", "td3", "a2c")


def make_controller(spec: str, preset: str = "paper") -> Any:
    """Build the controller a name (or ``NAME=PATH``, or ``module:Class``) stands for."""
    name, _, path = spec.partition("=")
    arg = path or None
    if name == "fixed":
        from agents.fixed import NOMINAL_GAINS, FixedController

        if arg:
            return FixedController(tuple(float(x) for x in arg.split(",")))  # type: ignore[arg-type]
        return FixedController(NOMINAL_GAINS)
    if name == "ga-oracle":
        from agents.ga import GAOracleController

        return GAOracleController()
    if name == "lstm":
        from agents.lstm import LSTMController

        return LSTMController.load(arg, preset=preset)
    if name == "ann":
        from agents.mlp import ANNController

        return ANNController.load(arg, preset=preset)
    if name in ("ppo", "sac", "td3", "a2c"):
        from agents.sb3 import SB3Controller

        return SB3Controller.load(arg, algo=name, preset=preset)
    if ":" in name:
        mod, _, cls = name.partition(":")
        try:
            obj = getattr(importlib.import_module(mod), cls)
        except (ImportError, AttributeError) as e:
            raise ValueError(f"controller {spec!r}: cannot import {cls} from {mod} ({e})") from None
        ctrl = obj(arg) if arg else obj()
        for method in ("reset", "act"):
            if not callable(getattr(ctrl, method, None)):
                raise ValueError(f"controller {spec!r}: has no {method}() method")
        return ctrl
    raise ValueError(f"controller {spec!r}: must be one of {NAMES}, NAME=PATH, or module:Class")


def display_name(spec: str) -> str:
    return spec.partition("=")[0]
