"""The paper's LSTM gain predictor and the feed-forward (ANN) baseline, in torch, plus numpy inference.

LSTM (paper, Section V.I): LSTM(128) -> LSTM(64) -> Dense(3, softplus), fed the standardised PID features
(e, integral of e, de/dt) every 0.01 s; outputs (Kp, Ki, Kd) at every step. The ANN sees the same features
at one step: Dense(128, relu) -> Dense(64, relu) -> Dense(3, softplus). No env code here.

Targets are compared per gain after dividing by a scale (the training targets' standard deviation, stored
with the model): in raw units Kd (~0.005) would vanish beside Kp and Ki (~1-10), and Kd decides stability.

``NumpyLSTM`` / ``NumpyMLP`` run the same weights without torch, one step at a time (the closed-loop
controller), in float32; they match torch to rounding (tests).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

KINDS = ("lstm", "ann")
HEADS = ("softplus", "action")


@dataclass(frozen=True)
class ModelConfig:
    kind: str = "lstm"
    n_features: int = 3
    hidden: tuple[int, ...] = (128, 64)
    n_out: int = 3
    #: "softplus": positive gains (the paper's head); "action": tanh, the env's action coordinates in [-1, 1]
    head: str = "softplus"
    #: the output layer also sees tanh of the standardised inputs (a skip connection past the hidden
    #: layers, squashed to the hidden layers' range (-1, 1): a derivative spike of 90 std stays bounded)
    skip: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"ModelConfig.kind = {self.kind!r}: must be one of {KINDS}")
        h = tuple(int(x) for x in self.hidden)
        if not h or any(x < 1 for x in h):
            raise ValueError(f"ModelConfig.hidden = {self.hidden!r}: must be positive layer sizes")
        object.__setattr__(self, "hidden", h)
        if self.n_features < 1 or self.n_out < 1:
            raise ValueError("ModelConfig.n_features and n_out must be >= 1")
        if self.head not in HEADS:
            raise ValueError(f"ModelConfig.head = {self.head!r}: must be one of {HEADS}")
        if not isinstance(self.skip, bool):
            raise ValueError(f"ModelConfig.skip = {self.skip!r}: must be true or false")

    @property
    def head_inputs(self) -> int:
        """Inputs of the output layer: the last hidden layer, plus the features with ``skip``."""
        return self.hidden[-1] + (self.n_features if self.skip else 0)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """The config a checkpoint records: every field required (a missing ``head`` must not load as the
        default softplus head under weights trained for another), none unknown, ints as ints."""
        names = {f.name for f in fields(cls)}
        unknown, missing = set(d) - names, names - set(d)
        if unknown:
            raise ValueError(f"ModelConfig: unknown key(s) {sorted(unknown)}")
        if missing:
            raise ValueError(f"ModelConfig: missing key(s) {sorted(missing)}")
        for key in ("n_features", "n_out"):
            if isinstance(d[key], bool) or not isinstance(d[key], int):
                raise ValueError(f"ModelConfig.{key} = {d[key]!r}: must be an int")
        h = d["hidden"]
        if not isinstance(h, (list, tuple)) or any(isinstance(x, bool) or not isinstance(x, int) for x in h):
            raise ValueError(f"ModelConfig.hidden = {h!r}: must be a list of ints")
        return cls(d["kind"], d["n_features"], tuple(h), d["n_out"], d["head"], d["skip"])

    def weight_shapes(self) -> dict[str, tuple[int, ...]]:
        """The shape of each tensor of ``build_torch(self)``'s state dict (what a checkpoint must hold)."""
        sizes = (self.n_features, *self.hidden)
        out: dict[str, tuple[int, ...]] = {}
        for k, (a, b) in enumerate(itertools.pairwise(sizes)):
            if self.kind == "lstm":
                out |= {
                    f"lstm.{k}.weight_ih_l0": (4 * b, a),
                    f"lstm.{k}.weight_hh_l0": (4 * b, b),
                    f"lstm.{k}.bias_ih_l0": (4 * b,),
                    f"lstm.{k}.bias_hh_l0": (4 * b,),
                }
            else:
                out |= {f"body.{2 * k}.weight": (b, a), f"body.{2 * k}.bias": (b,)}
        return out | {"head.weight": (self.n_out, self.head_inputs), "head.bias": (self.n_out,)}


def build_torch(cfg: ModelConfig) -> Any:
    """The torch module for ``cfg`` (imported lazily: inference does not need torch)."""
    import torch
    from torch import nn

    out = nn.functional.softplus if cfg.head == "softplus" else torch.tanh

    class LSTMGainNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            sizes = (cfg.n_features, *cfg.hidden)
            self.lstm = nn.ModuleList(nn.LSTM(a, b, batch_first=True) for a, b in itertools.pairwise(sizes))
            self.head = nn.Linear(cfg.head_inputs, cfg.n_out)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            h = x
            for layer in self.lstm:
                h, _ = layer(h)
            return out(self.head(torch.cat([h, torch.tanh(x)], dim=-1) if cfg.skip else h))

    class MLPGainNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            sizes = (cfg.n_features, *cfg.hidden)
            layers: list[nn.Module] = []
            for a, b in itertools.pairwise(sizes):
                layers += [nn.Linear(a, b), nn.ReLU()]
            self.body = nn.Sequential(*layers)
            self.head = nn.Linear(cfg.head_inputs, cfg.n_out)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            h = self.body(x)
            return out(self.head(torch.cat([h, torch.tanh(x)], dim=-1) if cfg.skip else h))

    return LSTMGainNet() if cfg.kind == "lstm" else MLPGainNet()


def _softplus(x: np.ndarray) -> np.ndarray:
    # torch's softplus (beta 1, threshold 20)
    return np.where(x > 20.0, x, np.log1p(np.exp(np.minimum(x, 20.0))))


def _head(cfg: ModelConfig, z: np.ndarray) -> np.ndarray:
    return _softplus(z) if cfg.head == "softplus" else np.tanh(z)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # = 1 / (1 + exp(-x)), without overflow


class NumpyLSTM:
    """Step-by-step inference of the stacked LSTM on a batch of B sequences (float32)."""

    def __init__(self, cfg: ModelConfig, weights: dict[str, np.ndarray]) -> None:
        self.cfg = cfg
        self.layers = []
        for k in range(len(cfg.hidden)):
            w_ih = weights[f"lstm.{k}.weight_ih_l0"].astype(np.float32)
            w_hh = weights[f"lstm.{k}.weight_hh_l0"].astype(np.float32)
            b = (weights[f"lstm.{k}.bias_ih_l0"] + weights[f"lstm.{k}.bias_hh_l0"]).astype(np.float32)
            self.layers.append((np.ascontiguousarray(w_ih.T), np.ascontiguousarray(w_hh.T), b))
        self.w_out = np.ascontiguousarray(weights["head.weight"].astype(np.float32).T)
        self.b_out = weights["head.bias"].astype(np.float32)
        self.state: list[tuple[np.ndarray, np.ndarray]] = []
        self.reset(1)

    def reset(self, batch: int) -> None:
        self.state = [
            (np.zeros((batch, h), np.float32), np.zeros((batch, h), np.float32)) for h in self.cfg.hidden
        ]

    def step(self, x: np.ndarray) -> np.ndarray:
        """(B, n_features) standardised features -> (B, 3) gains; advances the hidden state."""
        h_in = np.asarray(x, dtype=np.float32)
        new = []
        for (w_ih, w_hh, b), (h, c) in zip(self.layers, self.state, strict=True):
            z = h_in @ w_ih + h @ w_hh + b
            n = h.shape[1]
            i, f, g, o = (
                _sigmoid(z[:, :n]),
                _sigmoid(z[:, n : 2 * n]),
                np.tanh(z[:, 2 * n : 3 * n]),
                _sigmoid(z[:, 3 * n :]),
            )
            c = f * c + i * g
            h = o * np.tanh(c)
            new.append((h, c))
            h_in = h
        self.state = new
        if self.cfg.skip:
            h_in = np.concatenate([h_in, np.tanh(np.asarray(x, dtype=np.float32))], axis=1)
        return _head(self.cfg, h_in @ self.w_out + self.b_out)


class NumpyMLP:
    """Inference of the feed-forward baseline (no state)."""

    def __init__(self, cfg: ModelConfig, weights: dict[str, np.ndarray]) -> None:
        self.cfg = cfg
        self.layers = [
            (
                np.ascontiguousarray(weights[f"body.{2 * k}.weight"].astype(np.float32).T),
                weights[f"body.{2 * k}.bias"].astype(np.float32),
            )
            for k in range(len(cfg.hidden))
        ]
        self.w_out = np.ascontiguousarray(weights["head.weight"].astype(np.float32).T)
        self.b_out = weights["head.bias"].astype(np.float32)

    def reset(self, batch: int) -> None:
        return None

    def step(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float32)
        h = x
        for w, b in self.layers:
            h = np.maximum(h @ w + b, 0.0)
        if self.cfg.skip:
            h = np.concatenate([h, np.tanh(x)], axis=1)
        return _head(self.cfg, h @ self.w_out + self.b_out)


class StackedNets:
    """``k`` networks of one config stepped together, network ``j`` on rows ``x[j]`` of a (k, B, n)
    input. numpy multiplies a stack of matrices slice by slice with the 2-D product each network computes
    alone, and the rest is elementwise, so network ``j``'s outputs are bit for bit those of its own
    ``step`` on ``x[j]``, at a fraction of k separate calls' Python work (the closed-loop phase's
    candidates, ``agents.closed_loop``)."""

    def __init__(self, nets: Sequence[NumpyLSTM | NumpyMLP]) -> None:
        cfg = nets[0].cfg
        if any(n.cfg != cfg or type(n) is not type(nets[0]) for n in nets):
            raise ValueError("StackedNets: the networks must share one model config")
        self.cfg = cfg
        self.lstm = isinstance(nets[0], NumpyLSTM)
        self.layers: list[tuple[np.ndarray, ...]] = [
            tuple(np.stack([layer[i] for layer in layers]) for i in range(len(layers[0])))
            for layers in zip(*(n.layers for n in nets), strict=True)
        ]
        self.w_out = np.stack([n.w_out for n in nets])
        self.b_out = np.stack([n.b_out for n in nets])[:, None, :]
        self.state: list[tuple[np.ndarray, np.ndarray]] = []

    def reset(self, batch: int) -> None:
        k = self.w_out.shape[0]
        self.state = [
            (np.zeros((k, batch, h), np.float32), np.zeros((k, batch, h), np.float32))
            for h in self.cfg.hidden
        ]

    def step(self, x: np.ndarray) -> np.ndarray:
        """(k, B, n_features) standardised features -> (k, B, 3); advances the hidden states."""
        x = np.asarray(x, dtype=np.float32)
        h_in = x
        if self.lstm:
            new = []
            for (w_ih, w_hh, b), (h, c) in zip(self.layers, self.state, strict=True):
                z = h_in @ w_ih + h @ w_hh + b[:, None, :]  # as NumpyLSTM.step, per network
                n = h.shape[2]
                i, f, g, o = (
                    _sigmoid(z[..., :n]),
                    _sigmoid(z[..., n : 2 * n]),
                    np.tanh(z[..., 2 * n : 3 * n]),
                    _sigmoid(z[..., 3 * n :]),
                )
                c = f * c + i * g
                h = o * np.tanh(c)
                new.append((h, c))
                h_in = h
            self.state = new
        else:
            for w, b in self.layers:
                h_in = np.maximum(h_in @ w + b[:, None, :], 0.0)
        if self.cfg.skip:
            h_in = np.concatenate([h_in, np.tanh(x)], axis=2)
        return _head(self.cfg, h_in @ self.w_out + self.b_out)


def check_weights(cfg: ModelConfig, weights: dict[str, np.ndarray]) -> str | None:
    """Why ``weights`` are not the tensors of ``cfg`` (names, shapes, finite values), or None: numpy would
    broadcast a tensor of the wrong shape rather than refuse it."""
    want = cfg.weight_shapes()
    if set(weights) != set(want):
        return f"tensors {sorted(weights)}, the model config needs {sorted(want)}"
    for k, shape in want.items():
        if tuple(weights[k].shape) != shape:
            return f"tensor {k} has shape {tuple(weights[k].shape)}, the model config needs {shape}"
        if weights[k].dtype not in (np.float32, np.float64):  # training writes float32
            return f"tensor {k} is {weights[k].dtype}: must be float32 or float64"
        if not np.all(np.isfinite(weights[k])):
            return f"tensor {k} holds values that are not finite"
    return None


def numpy_model(cfg: ModelConfig, weights: dict[str, np.ndarray]) -> NumpyLSTM | NumpyMLP:
    problem = check_weights(cfg, weights)
    if problem:
        raise ValueError(problem)
    return NumpyLSTM(cfg, weights) if cfg.kind == "lstm" else NumpyMLP(cfg, weights)
