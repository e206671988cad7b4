"""Controllers that map the paper's PID features to gains with a trained network (LSTM or ANN).

Every 0.01 s they read ``info["features"]`` (e [rad/s], integral of e [rad], de/dt [rad/s^2]; shape (3,),
or (N, 3) from the vector env), standardise them with the training split's statistics stored in the
checkpoint, step the network, and return the action whose gains are the network's output. The LSTM keeps
its hidden state across decisions and ``reset`` clears it. Inference is numpy (no torch needed).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from agents import checkpoint as ck
from agents.artifacts import SHIPPED_ROOT
from agents.guard import GuardState, IntegralGuard
from agents.models import ModelConfig, NumpyLSTM, NumpyMLP, StackedNets, numpy_model
from dcmotor_env.actions import ActionMap
from dcmotor_env.controller import GainController, Task
from dcmotor_env.params import RAD_S_PER_RPM, GainBounds

#: Inputs a checkpoint may be trained on. "paper": the paper's three PID features. "extended": those plus
#: the set-point and the speed (rad/s), which say which operating condition the gains are for.
FEATURE_SPECS: dict[str, dict[str, Any]] = {
    "paper": {
        "names": ["error_rad_s", "integral_rad", "derivative_rad_s2"],
        "source": "info['features']",
        "period_s": 0.01,
    },
    "extended": {
        "names": ["error_rad_s", "integral_rad", "derivative_rad_s2", "setpoint_rad_s", "speed_rad_s"],
        "source": "info['features'], info['setpoint_rpm'], info['omega_rpm']",
        "period_s": 0.01,
    },
    # "adaptive": plus the armature current, which every drive measures: at t = 0 it reveals the load
    # torque (TL = kt i - b w in steady state), which the PID features cannot
    "adaptive": {
        "names": [
            "error_rad_s",
            "integral_rad",
            "derivative_rad_s2",
            "setpoint_rad_s",
            "speed_rad_s",
            "current_a",
        ],
        "source": "info['features'], info['setpoint_rpm'], info['omega_rpm'], info['current_a']",
        "period_s": 0.01,
    },
}
#: the info entries each feature spec reads (what a rollout must record to rebuild the inputs)
INFO_KEYS: dict[str, tuple[str, ...]] = {
    "paper": ("features",),
    "extended": ("features", "setpoint_rpm", "measured_omega_rpm"),
    "adaptive": ("features", "setpoint_rpm", "measured_omega_rpm", "current_a"),
}


def measured_speed_rpm(info: dict[str, Any]) -> Any:
    """The speed the drive measured (``info["measured_omega_rpm"]``; the true ``omega_rpm`` equals it
    without a sensor model, and stands in for it in an info dict that lacks it)."""
    return info["measured_omega_rpm"] if "measured_omega_rpm" in info else info["omega_rpm"]


def feature_rows(info: dict[str, Any], spec: str) -> np.ndarray:
    """(B, n) raw inputs of feature spec ``spec`` from an env info dict (single or vector env)."""
    f = np.atleast_2d(np.asarray(info["features"], dtype=np.float64))
    if spec == "paper":
        return f
    sp = np.atleast_1d(np.asarray(info["setpoint_rpm"], dtype=np.float64)) * RAD_S_PER_RPM
    w = np.atleast_1d(np.asarray(measured_speed_rpm(info), dtype=np.float64)) * RAD_S_PER_RPM
    if spec == "extended":
        return np.column_stack([f, sp, w])
    i_a = np.atleast_1d(np.asarray(info["current_a"], dtype=np.float64))
    return np.column_stack([f, sp, w, i_a])


SHIPPED = SHIPPED_ROOT


def _checked_features(features: np.ndarray, n: int, k: int) -> np.ndarray:
    """``features`` as float32 rows, refused unless finite, ``n`` wide and in ``k`` equal shares."""
    f = np.atleast_2d(np.asarray(features, dtype=np.float32))
    if f.shape[1] != n or f.shape[0] % k or not np.all(np.isfinite(f)):
        rows = "B" if k == 1 else f"{k} x B"
        raise ValueError(f"features of shape {f.shape}: must be finite ({rows}, {n})")
    return f


class LearnedGainController(GainController):
    kind: ClassVar[str] = ""
    #: acts on a batch of envs (the harness runs it through the vector env)
    batched: ClassVar[bool] = True

    def __init__(
        self, weights: dict[str, np.ndarray], meta: dict[str, Any], path: Path | None = None
    ) -> None:
        self.meta = meta
        self.path = path
        try:
            self.model_config = ModelConfig.from_dict(meta["model"])
        except (KeyError, TypeError, ValueError) as e:
            raise ck.CheckpointError(
                f"{path}: field model = {meta.get('model')!r} is invalid ({e})"
            ) from None
        # (the base class, of no kind, takes either: ``agents.guard.attach`` checks a checkpoint with it)
        want = self.kind or self.model_config.kind
        if self.model_config.kind != want or meta.get("model_kind") != want:
            raise ck.CheckpointError(f"{path}: holds a {self.model_config.kind!r} model, not {want!r}")
        if self.model_config.n_out != 3:
            raise ck.CheckpointError(
                f"{path}: field model.n_out = {self.model_config.n_out!r}: must be 3 (the gains)"
            )
        try:
            self.net: NumpyLSTM | NumpyMLP = numpy_model(self.model_config, weights)
        except ValueError as e:
            raise ck.CheckpointError(f"{path}: weights do not match the model config: {e}") from None
        specs = [k for k, v in FEATURE_SPECS.items() if v == meta.get("feature_spec")]
        if not specs:
            raise ck.CheckpointError(f"{path}: unknown feature spec {meta.get('feature_spec')!r}")
        self.spec = specs[0]
        if len(FEATURE_SPECS[self.spec]["names"]) != self.model_config.n_features:
            raise ck.CheckpointError(f"{path}: feature spec and model input size disagree")
        norm = meta["normalization"]
        n_in = self.model_config.n_features
        for key in ("mean", "std"):
            v = np.asarray(norm.get(key), dtype=object)
            ok = v.shape == (n_in,) and all(isinstance(x, (int, float)) and np.isfinite(x) for x in v)
            if not ok or (key == "std" and min(v) <= 0):
                raise ck.CheckpointError(
                    f"{path}: field normalization.{key} = {norm.get(key)!r}: must be {n_in} finite numbers"
                    + (" > 0" if key == "std" else "")
                )
        self.mean = np.asarray(norm["mean"], dtype=np.float32)
        self.std = np.asarray(norm["std"], dtype=np.float32)
        # the action coordinates an "action" head was trained in (they map to gains)
        ts = meta.get("target_space", {})
        am = ts.get("action_map") if isinstance(ts, dict) else None
        try:
            self.target_map = (
                ActionMap(GainBounds(tuple(am["low"]), tuple(am["high"])), am["kind"], tuple(am["decades"]))
                if am
                else ActionMap()
            )
        except (KeyError, TypeError, ValueError) as e:  # an edited checkpoint.json
            raise ck.CheckpointError(
                f"{path}: field target_space.action_map = {am!r}: must hold low, high, kind, decades ({e})"
            ) from None
        try:
            self.guard = (
                IntegralGuard.from_dict(ts["guard"]) if isinstance(ts, dict) and "guard" in ts else None
            )
        except (TypeError, ValueError) as e:
            raise ck.CheckpointError(f"{path}: field target_space.guard = {ts['guard']!r}: {e}") from None
        self._guard = GuardState(self.guard) if self.guard else None
        self.action_map = ActionMap()
        self._batch = 0

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str] | None = None,
        *,
        preset: str | None = None,
    ) -> LearnedGainController:
        """Load a checkpoint folder (None: the shipped one). ``preset`` refuses one made for another."""
        weights, meta, d = ck.load_shipped(cls.kind, path, preset)
        return cls(weights, meta, d)

    @property
    def preset(self) -> str:
        return str(self.meta["preset"])

    def reset(self, seed: int | None = None, task: Task | None = None) -> None:
        if task is not None:
            self.action_map = task.action_map
        self._batch = 0
        if self._guard:
            self._guard.reset()

    def gains(self, features: np.ndarray) -> np.ndarray:
        """(B, n_features) raw inputs -> (B, 3) gains, advancing the state."""
        f = _checked_features(features, self.model_config.n_features, 1)
        if f.shape[0] != self._batch:
            self.net.reset(f.shape[0])
            self._batch = f.shape[0]
        return self._head_gains(self.net.step((f - self.mean) / self.std))

    def _head_gains(self, out: np.ndarray) -> np.ndarray:
        """The network's outputs -> gains: a softplus head gives the gains, an "action" head the action
        coordinates it was trained in (``target_map``). The one definition, also for the stack."""
        out = out.astype(np.float64)
        return out if self.model_config.head == "softplus" else self.target_map.to_gains(out)

    def decide_gains(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        g = self.gains(feature_rows(info, self.spec))
        g = self._guard.apply(g, info) if self._guard else g
        return g if np.asarray(info["features"]).ndim == 2 else g[0]

    @classmethod
    def stacked(cls, ctrls: Sequence[LearnedGainController]) -> StackedGainControllers | None:
        """One batched controller for ``ctrls`` side by side (controller ``j`` on the ``j``-th of k equal
        shares of the rows), whose actions are bit for bit theirs; None unless they differ in their
        weights and normalisation only. Build it after the controllers' ``reset``."""
        c0 = ctrls[0]
        same = all(
            type(c) is type(c0)
            and (c.model_config, c.spec, c.target_map, c.action_map, c.guard)
            == (c0.model_config, c0.spec, c0.target_map, c0.action_map, c0.guard)
            for c in ctrls
        )
        # a subclass that changes how a decision is made is not what the stack computes
        own = all(
            getattr(type(c0), f) is getattr(LearnedGainController, f)
            for f in ("act", "decide_gains", "gains", "_head_gains", "reset")
        )
        return StackedGainControllers(ctrls) if same and own and len(ctrls) > 1 else None


class StackedGainControllers(GainController):
    """``k`` learned controllers of one model config acting together (``LearnedGainController.stacked``):
    the feature rows, normalisation, networks (``StackedNets``) and action maps run once for all k
    shares, so the per-decision Python work is about that of one controller."""

    batched: ClassVar[bool] = True

    def __init__(self, ctrls: Sequence[LearnedGainController]) -> None:
        c0 = self.c0 = ctrls[0]
        self.k = len(ctrls)
        self.spec, self.model_config = c0.spec, c0.model_config
        self.net = StackedNets([c.net for c in ctrls])
        self.mean = np.stack([c.mean for c in ctrls])[:, None, :]
        self.std = np.stack([c.std for c in ctrls])[:, None, :]
        self._batch = 0
        self.action_map = c0.action_map
        self._guard = GuardState(c0.guard) if c0.guard else None

    def reset(self, seed: int | None = None) -> None:
        self._batch = 0
        if self._guard:
            self._guard.reset()

    def decide_gains(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        n = self.model_config.n_features
        f = _checked_features(feature_rows(info, self.spec), n, self.k)
        b = f.shape[0] // self.k
        if b != self._batch:
            self.net.reset(b)
            self._batch = b
        # as LearnedGainController.gains and act, per share
        out = self.net.step((f.reshape(self.k, b, n) - self.mean) / self.std).reshape(self.k * b, -1)
        g = self.c0._head_gains(out)
        return self._guard.apply(g, info) if self._guard else g
