"""Where the shipped artifacts live, which preset's artifacts a plant uses, and whether an artifact was made
for the plant of a run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dcmotor_env.params import PRESETS, PlantConfig, describe_differences, get_preset

#: where the shipped artifacts live (agents/checkpoints/README.md)
SHIPPED_ROOT = Path(__file__).resolve().parent / "checkpoints"


def shipped_artifact(name: str, preset: str | None) -> str | None:
    """Where the shipped artifact of ``name`` for ``preset`` lives: ``agents/checkpoints/NAME`` for the
    paper preset (None: the loader's default), ``agents/checkpoints/PRESET/NAME`` for another. The
    loaders call it when given no path, so ``load(preset=...)`` picks the preset's own artifact."""
    if preset in (None, "paper"):
        return None
    return str(SHIPPED_ROOT / str(preset) / name)


def base_preset(name: str | None) -> str | None:
    """The preset whose artifacts the plant ``name`` uses: a variant that the robustness suite makes of a
    preset (``paper:inertia J +20%``) uses the preset's."""
    return None if name is None else name.split(":", 1)[0]


def artifact_preset(plant: PlantConfig) -> str:
    """The preset whose shipped artifacts ``plant`` is offered: its own (``base_preset`` of its name) when
    that is a preset, else the preset that differs from it in the fewest fields (then ``plant_check``
    names those fields). A name decides which artifact is tried, never whether it runs."""
    own = base_preset(plant.name)
    if own in PRESETS:
        return own
    return min(PRESETS, key=lambda k: (len(PRESETS[k].differences(plant)), k != "realistic"))


def recorded_plant(record: Any, name: str) -> PlantConfig | None:
    """The plant an artifact records (``PlantConfig.to_dict()``), or the preset ``name`` for one that
    records none (the paper preset's oldest artifacts); None when neither is usable."""
    if isinstance(record, dict):
        try:
            return PlantConfig.from_dict(record)
        except (TypeError, ValueError):
            return None
    return get_preset(name) if name in PRESETS else None


class PlantMismatch(ValueError):
    """A learned artifact made for another plant than the run's (``--allow-plant-mismatch`` runs it)."""


def plant_check(
    what: str, record: Any, name: str, plant: PlantConfig, allow: bool
) -> list[tuple[str, Any, Any]]:
    """The fields (dotted paths, the run's value, the artifact's) in which the plant ``what`` was made for
    differs from the run's ``plant``: ``PlantMismatch`` (one line naming each) unless ``allow``."""
    made = recorded_plant(record, name)
    if made is None:
        raise PlantMismatch(f"{what}: records no usable plant settings (plant = {record!r:.60}); retrain it")
    diffs = plant.differences(made)
    if diffs and not allow:
        run = f"(also named {plant.name!r})" if plant.name == made.name else repr(plant.name)
        raise PlantMismatch(
            f"{what}: made for plant {made.name!r}, and this run's plant {run} differs from it in"
            f" {len(diffs)} field(s): "
            + describe_differences(diffs, "here", "in the artifact")
            + "; train one for this plant, or pass --allow-plant-mismatch to run it anyway"
        )
    return diffs
