"""Controllers by name, and the controller specs of a benchmark run.

Names: ``fixed``, ``gain-table``, ``ga-oracle``, ``schedule-oracle``, ``lstm``, ``ann``, ``phase``, ``ppo``,
``sac``, ``td3``, ``a2c``, ``recurrentppo``, or
``module:Class`` for a user's own. A spec is ``[LABEL=]NAME[=ARG]``:

* ``lstm`` - the shipped LSTM, labelled ``lstm``;
* ``lstm=runs/x`` - the LSTM checkpoint in ``runs/x``, labelled ``lstm[x]`` (the folder's name);
* ``mine=lstm=runs/x`` - the same, labelled ``mine`` (the first field is a label when a name follows it);
* ``fixed=2.05,10,0.009`` - constant gains (Kp, Ki, Kd), labelled ``fixed[2.05,10,0.009]``;
* ``mypkg.ctrl:MyPID`` or ``mine=mypkg.ctrl:MyPID=ARG`` - a user's class (``ARG`` is passed to it).

In a comma-separated list the numbers after ``fixed=`` belong to it (``fixed=2.05,10,0.009,lstm`` is two
specs). Two specs with one label are an error that says how to set labels.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.artifacts import base_preset

NAMES = (
    "fixed",
    "gain-table",
    "ga-oracle",
    "schedule-oracle",
    "lstm",
    "ann",
    "phase",
    "ppo",
    "sac",
    "td3",
    "a2c",
    "recurrentppo",
)
SB3_NAMES = ("ppo", "sac", "td3", "a2c", "recurrentppo")
_LABEL = re.compile(r"^[^\s=|`]+$")
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def _is_name(field: str) -> bool:
    return field in NAMES or (":" in field and "/" not in field)


@dataclass(frozen=True)
class ControllerSpec:
    """One controller of a run: its label (unique in the run), registry name and optional argument; built in
    the worker that runs it (``dcmotor_env.controller.ControllerFactory``)."""

    label: str
    name: str
    arg: str | None = None
    #: run a learned artifact on a plant other than the one it was made for (``--allow-plant-mismatch``;
    #: the built controller's ``plant_mismatch`` lists the fields)
    allow_plant_mismatch: bool = False

    def __post_init__(self) -> None:
        if not _is_name(self.name):
            raise ValueError(
                f"controller {self.name!r}: must be one of {', '.join(NAMES)}, NAME=PATH, or module:Class"
            )
        if self.name == "fixed" and self.arg is not None:
            parts = self.arg.split(",")
            if len(parts) != 3 or not all(_NUMBER.match(x.strip()) for x in parts):
                raise ValueError(
                    f"controller 'fixed={self.arg}': fixed=Kp,Ki,Kd takes three numbers,"
                    " e.g. fixed=2.05,10,0.009"
                )
        if self.label in NAMES and self.label != self.name:
            raise ValueError(
                f"controller label {self.label!r} is the name of another controller: choose another label"
                f" for {self.spec!r}"
            )
        if not self.label or not _LABEL.match(self.label):
            raise ValueError(
                f"controller label {self.label!r}: must be non-empty without spaces, '=', '|' or '`'"
            )

    @property
    def spec(self) -> str:
        """``NAME[=ARG]`` (without the label), as ``make_controller`` takes it."""
        return self.name if self.arg is None else f"{self.name}={self.arg}"

    @property
    def user(self) -> bool:
        """A user's own ``module:Class``: its errors are reported as the user's, with its label."""
        return ":" in self.name

    def build(self, preset: Any = "paper") -> Any:
        return make_controller(self.spec, preset, allow_plant_mismatch=self.allow_plant_mismatch)

    def batched(self) -> bool:
        """Whether it acts on a vector env's batch: the registry's controllers other than the GA oracle;
        a user's class says so itself (``batched = True``)."""
        if self.name in NAMES:
            return self.name not in ("ga-oracle", "schedule-oracle")
        return bool(getattr(user_class(self.name), "batched", False))

    @classmethod
    def parse(cls, text: str) -> ControllerSpec:
        """``[LABEL=]NAME[=ARG]`` (see the module docstring)."""
        text = text.strip()
        if not text:
            raise ValueError("controller spec '': empty (use NAME, NAME=ARG or LABEL=NAME[=ARG])")
        if text.startswith("=") or text.endswith("="):  # "=fixed" and "fixed=" ran as plain fixed
            raise ValueError(f"controller spec {text!r}: an empty label or argument around '='")
        first, _, rest = text.partition("=")
        if _is_name(first) and not _is_name(rest.partition("=")[0]):
            name, arg, label = first, rest or None, None
        elif rest:
            label = first
            name, _, arg_s = rest.partition("=")
            arg = arg_s or None
            if not _is_name(name):
                raise ValueError(
                    f"controller spec {text!r}: {first!r} is not a controller name, so it must be a label"
                    f" followed by one ({', '.join(NAMES)} or module:Class), got {name!r}"
                )
        else:
            raise ValueError(
                f"controller {text!r}: must be one of {', '.join(NAMES)}, NAME=PATH, or module:Class"
            )
        return cls(label or default_label(name, arg), name, arg)


def default_label(name: str, arg: str | None) -> str:
    """``name`` for the shipped artifact; ``name[folder]`` for another; ``name[Kp,Ki,Kd]`` for gains."""
    if arg is None:
        return name
    if name == "fixed" or ":" in name:  # gains, or a user class's argument (not a path: =0.1 is not 0)
        return f"{name}[{arg}]"
    p = Path(arg)
    short = p.parent.name if p.suffix == ".zip" and p.stem == "model" else p.stem if p.suffix else p.name
    return f"{name}[{short or arg}]"


def split_specs(values: str | Iterable[str]) -> list[str]:
    """Comma-separated spec lists (one string or several, e.g. from a repeated ``--controllers``);
    number fields after ``fixed=`` are joined back to it."""
    items = [values] if isinstance(values, str) else list(values)
    out: list[str] = []
    for item in items:
        for tok in item.split(","):
            tok = tok.strip()
            prev = out[-1] if out else ""
            gains_open = "fixed=" in prev and prev.rsplit("=", 1)[1].count(",") < 2
            # a fixed= spec takes 3 fields: the next ones are its own even when not numbers ("nan", a
            # typo), so that its error shows them instead of a second spec's
            if gains_open and tok:
                out[-1] = f"{prev},{tok}"
            elif tok:
                out.append(tok)
    return out


def parse_specs(values: str | Iterable[str | ControllerSpec]) -> list[ControllerSpec]:
    """The controllers of a run (spec strings, comma lists or specs), with distinct labels (a duplicate
    label is an error)."""
    items = [values] if isinstance(values, str) else list(values)
    specs = [
        x if isinstance(x, ControllerSpec) else ControllerSpec.parse(s)
        for x in items
        for s in ([""] if isinstance(x, ControllerSpec) else split_specs(x))
    ]
    if not specs:
        raise ValueError("--controllers: no controller given")
    seen: dict[str, ControllerSpec] = {}
    for s in specs:
        if s.label in seen:
            raise ValueError(
                f"controller label {s.label!r} is used by {seen[s.label].spec!r} and {s.spec!r}:"
                f" give one a label of its own, e.g. mine={s.spec}"
            )
        seen[s.label] = s
    return specs


#: the registry's names whose controllers are artifacts made for one plant
LEARNED = ("gain-table", "lstm", "ann", "phase", *SB3_NAMES)


def make_controller(spec: str, preset: Any = "paper", *, allow_plant_mismatch: bool = False) -> Any:
    """Build the controller ``NAME[=ARG]`` stands for on the plant ``preset`` (a preset name or a
    ``PlantConfig``). A learned artifact (``LEARNED``; without ARG the one shipped for the preset closest
    to the plant, ``artifacts.artifact_preset``) is refused with ``PlantMismatch`` when the plant it
    records differs from this one in any field but the name, unless ``allow_plant_mismatch``; the
    controller's ``plant_mismatch`` then lists the fields. ``preset`` None: no plant check."""
    name, _, path = spec.partition("=")
    arg = path or None
    if name in LEARNED and preset is not None:
        from agents.artifacts import artifact_preset, plant_check
        from dcmotor_env.params import get_preset

        plant = get_preset(preset)
        # an artifact given by path is judged by its recorded plant alone, not by its preset's name
        ctrl = _learned(name, arg, None if arg else artifact_preset(plant))
        record, made_for = artifact_plant(ctrl)
        where = f"controller {spec!r}" + ("" if arg else f" (shipped for {made_for!r})")
        ctrl.plant_mismatch = plant_check(where, record, made_for, plant, allow_plant_mismatch)
        return ctrl
    preset_name = preset if isinstance(preset, str) else getattr(preset, "name", None)
    if name == "fixed":
        from agents.fixed import NOMINAL_GAINS, FixedController

        if arg:
            try:
                gains = tuple(float(x) for x in arg.split(","))
            except ValueError:
                gains = ()
            if len(gains) != 3:
                raise ValueError(f"controller {spec!r}: fixed=Kp,Ki,Kd takes three numbers, got {arg!r}")
            from agents.fixed import check_in_bounds
            from dcmotor_env.params import get_preset

            try:  # the bench's env has the plant's gain box
                ctrl = FixedController(gains)
                check_in_bounds(ctrl.gains, get_preset(preset if preset is not None else "paper").box)
            except ValueError as e:
                raise ValueError(f"controller {spec!r}: {e}") from None
            return ctrl
        return FixedController(NOMINAL_GAINS)
    if name in LEARNED:
        return _learned(name, arg, base_preset(preset_name))
    if name == "ga-oracle":
        from agents.ga import GAOracleController, labeller

        if arg:
            raise ValueError(f"controller {spec!r}: ga-oracle takes no argument")
        return GAOracleController(labeller(preset)) if preset is not None else GAOracleController()
    if name == "schedule-oracle":
        from agents.schedule import ScheduleOracleController

        if arg:
            raise ValueError(f"controller {spec!r}: schedule-oracle takes no argument")
        return ScheduleOracleController()
    if ":" in name:
        cls = name.partition(":")[2]
        obj = user_class(name)
        try:
            ctrl = obj(arg) if arg else obj()
        except Exception as e:  # a user's constructor: report it as bad input, not a crash of ours
            raise ValueError(f"controller {spec!r}: {cls}() raised {type(e).__name__}: {e}") from None
        for method in ("reset", "act"):
            if not callable(getattr(ctrl, method, None)):
                raise ValueError(f"controller {spec!r}: has no {method}() method")
        return ctrl
    raise ValueError(f"controller {spec!r}: must be one of {', '.join(NAMES)}, NAME=PATH, or module:Class")


def _learned(name: str, arg: str | None, preset: str | None) -> Any:
    """The artifact ``name`` at ``arg`` (None: the one shipped for ``preset``)."""
    if name == "gain-table":
        from agents.gain_table import GainTableController

        return GainTableController.load(arg, preset=preset)
    if name == "lstm":
        from agents.lstm import LSTMController

        return LSTMController.load(arg, preset=preset)
    if name == "ann":
        from agents.mlp import ANNController

        return ANNController.load(arg, preset=preset)
    if name == "phase":
        from agents.phase import PhaseScheduler

        return PhaseScheduler.load(arg, preset=preset)
    from agents.sb3 import SB3Controller

    return SB3Controller.load(arg, algo=name, preset=preset)


def artifact_plant(ctrl: Any) -> tuple[Any, str]:
    """(the plant record, the preset name) a learned controller's artifact carries."""
    table = getattr(ctrl, "table", None)
    if table is not None:  # a gain table
        return table.meta.get("plant"), str(table.preset)
    meta = ctrl.meta
    if "env_kwargs" in meta:  # an SB3 model
        return meta.get("plant"), str(meta["env_kwargs"].get("preset", "paper"))
    return meta.get("plant"), str(meta.get("preset", "paper"))


def user_class(name: str) -> type:
    """The class ``module:Class`` names (imported, not instantiated); anything else is refused."""
    mod, _, cls = name.partition(":")
    if not mod or not cls:
        raise ValueError(f"controller {name!r}: module:Class needs both a module and a class")
    try:
        obj = getattr(importlib.import_module(mod), cls)
    except (ImportError, AttributeError) as e:
        raise ValueError(
            f"controller {name!r}: cannot import {cls} from {mod} ({e}); is its module installed or on"
            " PYTHONPATH?"
        ) from None
    if not isinstance(obj, type):
        raise ValueError(f"controller {name!r}: {cls} is not a class")
    return obj
