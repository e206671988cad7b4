"""Maps between the agent's action in [-1, 1]^3 and PID gains (Kp, Ki, Kd) within ``GainBounds``.

``"log"`` (default): ``g = lo + (hi - lo) (10^(d u) - 1) / (10^d - 1)`` with ``u = (a + 1) / 2`` and ``d``
decades per gain. It reaches both bounds exactly and gives fine resolution near the low end, where the
stable gains are: the unfiltered derivative is unstable above Kd ~ 0.05, which a linear map over (0, 10)
would leave to about 0.5 % of the Kd range (docs/model.md, "The env's action map, and why it is
logarithmic"). ``"linear"``: ``g = lo + (hi - lo) u``. ``"residual"`` (for reinforcement learning):
``g = clip(g0 10^(d a), lo, hi)``, a multiplicative residual of ``d`` decades either way around the
documented fixed PID ``g0 = NOMINAL_GAINS`` = (2.05, 10, 0.009): the action 0 is a stable controller (J =
0.032 on Trial 1), where most of the default box diverges within a step or two.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dcmotor_env.params import NOMINAL_GAINS, GainBounds
from dcmotor_env.validate import triple

ACTION_MAPS = ("log", "linear", "residual")
#: decades a map may span per gain: beyond about 300 10^d overflows float64 and every gain is NaN; 15 is
#: already float64's resolution
MAX_DECADES = 15.0


@dataclass(frozen=True)
class ActionMap:
    bounds: GainBounds = field(default_factory=GainBounds)
    kind: str = "log"
    decades: tuple[float, float, float] = (3.0, 3.0, 4.0)

    def __post_init__(self) -> None:
        if self.kind not in ACTION_MAPS:
            raise ValueError(f"ActionMap.kind = {self.kind!r}: must be one of {ACTION_MAPS}")
        try:
            d = triple("ActionMap", "decades", self.decades)
        except ValueError:
            d = (0.0, 0.0, 0.0)  # refused below, with the rule
        if not all(0 < x <= MAX_DECADES for x in d):
            raise ValueError(
                f"ActionMap.decades = {self.decades!r}: must be 3 finite numbers in (0, {MAX_DECADES:g}]"
            )
        object.__setattr__(self, "decades", d)
        lo = np.asarray(self.bounds.low)
        span = np.asarray(self.bounds.high) - lo
        c = np.asarray(d) * np.log(10.0)
        # precomputed: the env maps an action every step
        object.__setattr__(self, "_lo", lo)
        object.__setattr__(self, "_span", span)
        object.__setattr__(self, "_c", c)
        object.__setattr__(self, "_scale", span / np.expm1(c))

    def to_gains(self, action: np.ndarray, center: np.ndarray | None = None) -> np.ndarray:
        """Gains for actions of shape (..., 3); actions are clipped to [-1, 1] first. ``center``
        (``"residual"`` only; broadcast against the actions): the gains the action 0 means, instead of
        ``NOMINAL_GAINS`` (residual learning around another controller's gains, ``agents.sb3``)."""
        a = np.asarray(action, dtype=np.float64)
        u = (np.minimum(np.maximum(a, -1.0), 1.0) + 1.0) * 0.5
        if center is not None and self.kind != "residual":
            raise ValueError(
                f"ActionMap.to_gains(center=...): only the residual map has a center, not {self.kind!r}"
            )
        if self.kind == "linear":
            return self._lo + self._span * u  # type: ignore[attr-defined]
        if self.kind == "residual":
            g0 = np.asarray(NOMINAL_GAINS if center is None else center, dtype=np.float64)
            g = g0 * np.exp(self._c * (2.0 * u - 1.0))  # type: ignore[attr-defined]
            return np.minimum(np.maximum(g, self._lo), self._lo + self._span)  # type: ignore[attr-defined]
        return self._lo + self._scale * np.expm1(self._c * u)  # type: ignore[attr-defined]

    def to_action(self, gains: np.ndarray, dtype: type = np.float32) -> np.ndarray:
        """Inverse of :meth:`to_gains` (gains outside the bounds are clipped), as float32 (the action
        space's dtype), or as ``dtype``: the env maps a float64 action in float64, so a controller that
        states its gains (``fixed``, ``ga-oracle``) applies those, not their float32 rounding (Kp = 2.05
        is 2.0499998 through float32, which moves the realistic preset's Trial 1 J by 9 %)."""
        try:  # np.dtype(None) is float64: None is refused as the mistake it likely is
            floating = dtype is not None and np.issubdtype(np.dtype(dtype), np.floating)
        except TypeError:
            floating = False
        if not floating:
            raise ValueError(f"dtype = {dtype!r}: must be a floating dtype (np.float32 or np.float64)")
        lo = np.asarray(self.bounds.low)
        hi = np.asarray(self.bounds.high)
        g = np.clip(np.asarray(gains, dtype=np.float64), lo, hi)
        f = (g - lo) / (hi - lo)
        if self.kind == "linear":
            u = f
        elif self.kind == "residual":
            with np.errstate(divide="ignore"):  # a gain of 0 is the lowest action
                a = np.log(np.maximum(g, 1e-300) / np.asarray(NOMINAL_GAINS)) / self._c  # type: ignore[attr-defined]
            return np.clip(a, -1.0, 1.0).astype(dtype)
        else:
            d = np.asarray(self.decades)
            u = np.log1p(f * np.expm1(d * np.log(10.0))) / (d * np.log(10.0))
        return np.clip(2.0 * u - 1.0, -1.0, 1.0).astype(dtype)
