"""Integral recovery: a supervisory rule on top of a learned gain scheduler (docs/metrics.md,
"Fragile references").

On a downward step the shipped LSTM brakes and then switches the integral off (Ki about 1e-4): the
integral wound down while braking could otherwise only recover through an undershoot. What remains is a
P loop, and under a large load at a set-point of a few rpm its error stays just outside eq. 21's 2 %
band, so the step never settles (J about 1e3, the oracle's constant gains 5-300). The integral must come
back, and it recovers in about Kp / Ki seconds (the error it drives is Ki |I| / Kp and integrates into I),
so Kp must come down while Ki goes up.

``IntegralGuard`` says when: for ``persist`` decisions in a row the network's Ki is below ``ki_off``, the
error is outside the band but within ``width`` bands, and at its present rate of change it would not
reach the band within ``horizon_s``. From then until the set-point changes, the gains are
``Kp = min(Kp, kp)`` and ``Ki = max(Ki, ki)`` (Kd unchanged). It reads only what the PID measures (the
error and its derivative in ``info["features"]``) and the set-point. Its defaults were chosen on training
conditions (docs/results/guard.md); a checkpoint records it in ``target_space.guard``.
"""

from __future__ import annotations

import importlib
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from dcmotor_env.metrics import SETTLE_BAND
from dcmotor_env.params import RAD_S_PER_RPM
from dcmotor_env.validate import finite, positive, reject_unknown


@dataclass(frozen=True)
class IntegralGuard:
    #: Ki while recovering
    ki: float = 10.0
    #: the largest Kp while recovering (the integral recovers in about kp / ki seconds)
    kp: float = 3.0
    #: the network's Ki below which the integral counts as switched off
    ki_off: float = 0.1
    #: fires only while |error| is within this many 2 % bands (not during the transient)
    width: float = 10.0
    #: ... and only if at its present rate the error would not reach the band within this time [s]
    horizon_s: float = 0.1
    #: decisions in a row that the loop must look stuck before the guard fires
    persist: int = 10

    def __post_init__(self) -> None:
        own = "IntegralGuard"
        for name in ("ki", "kp", "ki_off", "horizon_s"):
            object.__setattr__(self, name, positive(own, name, getattr(self, name)))
        w = finite(own, "width", self.width)
        if w <= 1.0:
            raise ValueError(f"{own}.width = {self.width!r}: must be > 1 (bands)")
        object.__setattr__(self, "width", w)
        p = self.persist
        if isinstance(p, bool) or not isinstance(p, (int, np.integer)) or p < 1:
            raise ValueError(f"{own}.persist = {p!r}: must be an int >= 1 (decisions)")
        object.__setattr__(self, "persist", int(p))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Any) -> IntegralGuard:
        if not isinstance(d, dict):
            raise ValueError(f"IntegralGuard: {d!r} must be a JSON object")
        reject_unknown("IntegralGuard", d, {f.name for f in fields(cls)})
        return cls(**d)


class GuardState:
    """``IntegralGuard`` applied to a batch of rows over an episode (one row per env)."""

    def __init__(self, guard: IntegralGuard) -> None:
        self.guard = guard
        self.reset()

    def reset(self) -> None:
        self._count = np.zeros(0, dtype=np.int64)
        self._on = np.zeros(0, dtype=bool)
        self._sp = np.zeros(0)

    def apply(self, gains: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """(B, 3) gains the network chose -> the gains to apply, advancing the state by one decision."""
        g = self.guard
        f = np.atleast_2d(np.asarray(info["features"], dtype=np.float64))
        sp = np.atleast_1d(np.asarray(info["setpoint_rpm"], dtype=np.float64)) * RAD_S_PER_RPM
        if self._on.shape != sp.shape:  # a new batch: every row starts a new episode
            self._count = np.zeros(sp.shape, dtype=np.int64)
            self._on = np.zeros(sp.shape, dtype=bool)
            self._sp = sp.copy()
        changed = sp != self._sp
        self._on &= ~changed
        self._count[changed] = 0
        self._sp = sp.copy()
        err, rate = np.abs(f[:, 0]), np.abs(f[:, 2])
        band = SETTLE_BAND * np.abs(sp)
        stuck = (
            (gains[:, 1] < g.ki_off)
            & (err > band)
            & (err < g.width * band)
            & (rate * g.horizon_s < err - band)
        )
        self._count = np.where(stuck, self._count + 1, 0)
        self._on |= self._count >= g.persist
        out = np.array(gains, dtype=np.float64, copy=True)
        out[:, 0] = np.where(self._on, np.minimum(out[:, 0], g.kp), out[:, 0])
        out[:, 1] = np.where(self._on, np.maximum(out[:, 1], g.ki), out[:, 1])
        return out


def attach(source: str | os.PathLike[str], out: str | os.PathLike[str], guard: IntegralGuard | None) -> Path:
    """Write to ``out`` the learned checkpoint ``source`` with ``guard`` in its ``target_space.guard``
    (None: without one, the network alone): the same weights, re-saved so that the field is hashed as
    the rest. ``out`` must be ``source`` itself or a folder without a checkpoint."""
    from agents import checkpoint as ck
    from dcmotor_env.files import output_folder

    weights, meta = ck.load(source)
    if meta["model_kind"] not in ("lstm", "ann"):
        raise ck.CheckpointError(f"{source}: holds a {meta['model_kind']!r} model, not a learned scheduler")
    # every check a load makes (model config, weight shapes, features, action map), so that re-saving,
    # which hashes the fields afresh, never makes a broken checkpoint look clean; by name, as
    # agents.learned imports this module
    learned = importlib.import_module("agents.learned")
    learned.LearnedGainController(weights, meta, Path(source))
    dst = output_folder(out)
    if (dst / ck.META).exists() and dst.resolve() != Path(source).resolve():
        # its results.json and closed_loop.json would stay beside weights they do not describe
        raise ValueError(f"--out {dst}: holds another checkpoint; use an empty folder or --checkpoint itself")
    ts = {k: v for k, v in meta["target_space"].items() if k != "guard"}
    if guard is not None:
        ts["guard"] = guard.to_dict()
    return ck.save(out, weights, {**meta, "target_space": ts})
