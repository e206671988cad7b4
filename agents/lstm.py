"""The paper's LSTM gain scheduler as a controller (see ``agents.learned``)."""

from __future__ import annotations

from agents.learned import LearnedGainController


class LSTMController(LearnedGainController):
    """``LSTMController.load(path=None)``: the shipped checkpoint, or a ``dcmotor train --model lstm``
    folder."""

    kind = "lstm"
