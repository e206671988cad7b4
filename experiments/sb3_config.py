"""The settings of ``dcmotor train-sb3`` (``experiments.train_sb3.train_sb3``'s arguments), in a module
that imports neither SB3 nor torch: the CLI builds its flags from :class:`SB3Config` without them."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from typing import Any

from agents.registry import SB3_NAMES
from agents.sb3 import RESIDUAL_BASES
from dcmotor_env.params import PRESETS, PlantConfig

#: ``train_sb3``'s progress default: off, one line per evaluation on stderr (on: SB3's progress bar)
PROGRESS = False


def parse_hyperparams(items: list[str], flag: str = "--hyperparams") -> dict[str, Any]:
    """``["n_steps:150", "learning_rate:1e-4", "policy_kwargs:{\"net_arch\":[64,64]}"]`` -> dict (values
    parsed as JSON, else kept as strings), as RL Zoo's ``--hyperparams``."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition(":")
        if not sep or not key:
            raise ValueError(f"{flag} {item!r}: must be key:value")
        try:
            out[key] = json.loads(raw)
        except ValueError:
            out[key] = raw
    return out


@dataclass(frozen=True)
class SB3Config:
    """What ``dcmotor train-sb3`` trains: ``train_sb3``'s arguments (the one source of their defaults
    and of the command's flags)."""

    #: SB3 algorithm
    algo: str = field(metadata={"choices": SB3_NAMES})
    #: environment steps (None: the hyperparameter file's n_timesteps)
    timesteps: int | None = None
    #: RL Zoo hyperparameter file (None: agents/hyperparams/ALGO.yml)
    conf_file: str | None = None
    #: plant preset, or a ``PlantConfig`` (``--plant FILE``)
    preset: str | PlantConfig = field(default="paper", metadata={"choices": tuple(PRESETS)})
    #: training seed
    seed: int = 0
    #: evaluate every this many steps
    eval_freq: int = 15_000
    #: held-out evaluation conditions
    n_eval: int = 10
    #: motors in the batched VecEnv (None: as many as the hyperparameter file says)
    n_envs: int | None = None
    #: override the file's hyperparameters (RL Zoo syntax, KEY:VALUE with VALUE read as JSON)
    hyperparams: dict[str, Any] | None = field(
        default=None, metadata={"nargs": "*", "metavar": "KEY:VALUE", "parse": parse_hyperparams}
    )
    #: env options, e.g. action_map:residual action_decades:[1,1,1]
    env_kwargs: dict[str, Any] | None = field(
        default=None, metadata={"nargs": "*", "metavar": "KEY:VALUE", "parse": parse_hyperparams}
    )
    #: learn a residual around this controller's gains (needs env_kwargs action_map:residual)
    residual_base: str | None = field(default=None, metadata={"choices": RESIDUAL_BASES})
    #: the gain table for residual_base (None: the shipped one of the preset)
    residual_base_path: str | None = field(default=None, metadata={"metavar": "PATH"})

    def kwargs(self) -> dict[str, Any]:
        """``train_sb3``'s keyword arguments but ``algo`` and ``timesteps``."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("algo", "timesteps")}
