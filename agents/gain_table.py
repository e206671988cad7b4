"""A classical gain-scheduling baseline: GA-optimal constant gains on a grid of operating conditions,
interpolated at the condition of each set-point segment.

At the start of every set-point segment (t = 0, and each time the set-point changes) the controller reads
the operating condition it is in: the speed now (omega0 of the segment), the new set-point, and the load
torque estimated from the measured current as in steady state, ``TL = kt i - b w`` (exact at t = 0,
where the motor runs in steady state; at a later change it is the load the motor was holding). It
interpolates the table trilinearly in the env's action coordinates (log-spaced gains), clamped to the
grid, and holds those gains until the next change. This is what a controls engineer would build first.

There are two tables on one grid, because a step does not start the same way in the two places: at
t = 0 the PID starts at rest (integral 0, no derivative kick; ``gains``), while a set-point change during
operation meets a loop in steady state (the integral holding the load) and kicks the derivative
(``gains_change``, tuned on a 0.5 s hold at omega0 followed by the step).

The table is ``table.json`` (strict JSON): the three grid axes, the gains at every grid point, the preset
and the settings of the labeller that made it (``dcmotor gain-table``, ``experiments.gain_table``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from agents.artifacts import SHIPPED_ROOT, shipped_artifact
from agents.fixed import check_in_bounds
from agents.learned import measured_speed_rpm
from dcmotor_env.actions import ActionMap
from dcmotor_env.controller import GainController, Task
from dcmotor_env.files import loads_strict, sha256_file
from dcmotor_env.motor import load_estimate_nm
from dcmotor_env.params import get_preset, plant_mismatch

SHIPPED = SHIPPED_ROOT / "gain-table"
FORMAT = "dcmotor-pid-gain-table/1"
AXES = ("omega0_rpm", "setpoint_rpm", "load_torque_nm")


class GainTableError(ValueError):
    """A table file that cannot be used (missing, malformed, made for another preset)."""


@dataclass(frozen=True)
class GainTable:
    """Gains (Kp, Ki, Kd) at every point of a grid over (omega0 [rpm], set-point [rpm], load [N m])."""

    omega0_rpm: tuple[float, ...]
    setpoint_rpm: tuple[float, ...]
    load_torque_nm: tuple[float, ...]
    gains: np.ndarray  # (n_omega0, n_setpoint, n_load, 3): steps from rest (t = 0)
    preset: str
    meta: dict[str, Any]
    gains_change: np.ndarray | None = None  # the same grid: set-point changes during operation

    def __post_init__(self) -> None:
        shape = []
        for name in AXES:
            ax = np.asarray(getattr(self, name), dtype=float)
            if ax.ndim != 1 or ax.size < 1 or not np.all(np.isfinite(ax)) or np.any(np.diff(ax) <= 0):
                raise GainTableError(f"GainTable.{name}: must be a non-empty, strictly increasing list")
            shape.append(ax.size)
        g = np.asarray(self.gains, dtype=float)
        if g.shape != (*shape, 3) or not np.all(np.isfinite(g)) or np.any(g < 0):
            raise GainTableError(
                f"GainTable.gains: must be finite, >= 0, of shape {(*shape, 3)}, got {g.shape}"
            )
        object.__setattr__(self, "gains", g)
        if self.gains_change is not None:
            gc = np.asarray(self.gains_change, dtype=float)
            if gc.shape != g.shape or not np.all(np.isfinite(gc)) or np.any(gc < 0):
                raise GainTableError(f"GainTable.gains_change: must be finite, >= 0, of shape {g.shape}")
            object.__setattr__(self, "gains_change", gc)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "preset": self.preset,
            **{name: list(getattr(self, name)) for name in AXES},
            "gains": self.gains.tolist(),
            **({} if self.gains_change is None else {"gains_change": self.gains_change.tolist()}),
            "meta": self.meta,
        }

    @classmethod
    def from_dict(cls, d: Any, source: str = "table") -> GainTable:
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise GainTableError(f"{source}: not a {FORMAT} file")
        missing = [k for k in (*AXES, "gains", "preset") if k not in d]
        if missing:
            raise GainTableError(f"{source}: missing {missing}")
        try:
            ax = [tuple(float(x) for x in d[k]) for k in AXES]
            return cls(
                ax[0],
                ax[1],
                ax[2],
                np.asarray(d["gains"], dtype=float),
                str(d["preset"]),
                dict(d.get("meta", {})),
                None if d.get("gains_change") is None else np.asarray(d["gains_change"], dtype=float),
            )
        except (TypeError, ValueError) as e:
            raise GainTableError(f"{source}: {e}") from None

    def interpolate(self, amap: ActionMap, cond: np.ndarray, change: bool = False) -> np.ndarray:
        """(B, 3) conditions (omega0 rpm, set-point rpm, load N m) -> (B, 3) gains, trilinear in action
        coordinates, each coordinate clamped to the grid; ``change``: the set-point-change table."""
        table = self.gains_change if change and self.gains_change is not None else self.gains
        u = amap.to_action(table.reshape(-1, 3)).reshape(table.shape)
        lo_idx, frac = [], []
        for k, name in enumerate(AXES):
            ax = np.asarray(getattr(self, name))
            x = np.clip(cond[:, k], ax[0], ax[-1])
            i = np.clip(np.searchsorted(ax, x, side="right") - 1, 0, max(ax.size - 2, 0))
            width = np.where(ax.size > 1, ax[np.minimum(i + 1, ax.size - 1)] - ax[i], 1.0)
            lo_idx.append(i)
            frac.append(np.where(ax.size > 1, (x - ax[i]) / np.where(width > 0, width, 1.0), 0.0))
        out = np.zeros((cond.shape[0], 3))
        for c0 in (0, 1):
            for c1 in (0, 1):
                for c2 in (0, 1):
                    w = (
                        (frac[0] if c0 else 1 - frac[0])
                        * (frac[1] if c1 else 1 - frac[1])
                        * (frac[2] if c2 else 1 - frac[2])
                    )
                    i0 = np.minimum(lo_idx[0] + c0, table.shape[0] - 1)
                    i1 = np.minimum(lo_idx[1] + c1, table.shape[1] - 1)
                    i2 = np.minimum(lo_idx[2] + c2, table.shape[2] - 1)
                    out += w[:, None] * u[i0, i1, i2]
        return amap.to_gains(out)


def load_table(
    path: str | os.PathLike[str] | None = None, preset: str | None = None
) -> tuple[GainTable, Path]:
    p = Path(path if path is not None else shipped_artifact("gain-table", preset) or SHIPPED)
    if p.is_dir():
        p = p / "table.json"
    if not p.is_file():
        raise GainTableError(f"{p}: missing (make one with `dcmotor gain-table --out DIR`)")
    try:
        d = loads_strict(p.read_text())
    except (OSError, ValueError) as e:
        raise GainTableError(f"{p}: not valid JSON ({e})") from None
    table = GainTable.from_dict(d, str(p))
    if preset is not None and table.preset != preset:
        raise GainTableError(f"{p}: made for preset {table.preset!r}, not {preset!r}")
    stale = plant_mismatch(table.meta.get("plant"), table.preset)
    if stale:
        raise GainTableError(f"{p}: {stale}")
    return table, p


class GainTableController(GainController):
    """``gain-table``: the table's gains for each set-point segment's condition (see the module doc)."""

    batched: ClassVar[bool] = True

    def __init__(self, table: GainTable, path: Path | None = None) -> None:
        self.table = table
        self.path = path
        self.meta = {"sha256": sha256_file(path)} if path is not None else {}
        self.action_map = ActionMap()
        from agents.artifacts import recorded_plant

        # the plant it was made for (its load estimate); an env's reset gives the run's
        self._plant = recorded_plant(table.meta.get("plant"), table.preset) or get_preset("paper")
        self._sp: np.ndarray | None = None
        self._gains: np.ndarray | None = None
        self._fresh: np.ndarray | None = None  # envs whose next condition is a step from rest

    @classmethod
    def load(
        cls, path: str | os.PathLike[str] | None = None, *, preset: str | None = None
    ) -> GainTableController:
        table, p = load_table(path, preset)
        return cls(table, p)

    def reset(self, seed: int | None = None, task: Task | None = None) -> None:
        if task is not None:
            self.action_map = task.action_map
            self._plant = task.plant
        what = f"gain table {self.path or ''}".rstrip()
        for tbl in (self.table.gains, self.table.gains_change):
            if tbl is not None:  # as for fixed=: gains the env would clip are refused, not run as others
                rows = tbl.reshape(-1, 3)
                for extreme in (rows.min(axis=0), rows.max(axis=0)):
                    check_in_bounds(extreme, self.action_map.bounds, what=what)
        self._sp, self._gains, self._fresh = None, None, None

    def restart(self, mask: np.ndarray) -> None:
        """Envs ``mask`` (of a batch under way) began a new episode: their next ``act`` reads their
        condition as a step from rest (a VecEnv's auto-reset, where the other envs carry on)."""
        if self._fresh is not None:
            self._fresh |= np.asarray(mask, dtype=bool)

    def decide_gains(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        sp = np.atleast_1d(np.asarray(info["setpoint_rpm"], dtype=np.float64))
        w = np.atleast_1d(np.asarray(measured_speed_rpm(info), dtype=np.float64))
        i_a = np.atleast_1d(np.asarray(info["current_a"], dtype=np.float64))
        if self._sp is None or self._gains is None or self._fresh is None or self._sp.shape != sp.shape:
            self._fresh = np.ones(sp.shape, dtype=bool)
            self._gains = self.action_map.to_gains(np.zeros((sp.size, 3)))
            self._sp = sp
        new = self._fresh | (sp != self._sp)
        if new.any():
            load = load_estimate_nm(self._plant, w, i_a)
            cond = np.column_stack([w, sp, load])
            for change, rows in ((False, new & self._fresh), (True, new & ~self._fresh)):
                if rows.any():
                    g = self.table.interpolate(self.action_map, cond[rows], change=change)
                    self._gains[rows] = g
        self._sp = sp.copy()
        self._fresh[:] = False
        g = self._gains.copy()
        return g if np.asarray(obs).ndim == 2 else g[0]
