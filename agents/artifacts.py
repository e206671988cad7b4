"""Where the shipped artifacts live, and which preset's artifacts a plant uses."""

from __future__ import annotations

from pathlib import Path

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
    preset (``paper:J +20%``) uses the preset's."""
    return None if name is None else name.split(":", 1)[0]
