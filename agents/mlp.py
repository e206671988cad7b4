"""The feed-forward (ANN) baseline as a controller (see ``agents.learned``)."""

from __future__ import annotations

from agents.learned import LearnedGainController


class ANNController(LearnedGainController):
    """``ANNController.load(path=None)``: the shipped checkpoint, or a ``dcmotor train --model ann``
    folder."""

    kind = "ann"
