"""``dcmotor gain-table``: the classical gain-scheduling baseline's table (``agents.gain_table``).

    dcmotor gain-table --preset paper --out agents/checkpoints/gain-table

Labels every point of a grid over (omega0, set-point, load) with the labeller's constant gains (the same
GA and polish as ``dcmotor label``, one seed per grid point) and writes ``table.json`` (strict JSON,
atomic). The default grid: omega0 500-3000 rpm in 6 points, set-point 125-2875 rpm in 12, load 0-0.5 N m
in 3 (216 conditions over the paper's ranges; outside the grid the nearest edge is used).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import dcmotor_env
from agents.dataset import LabelConfig
from agents.ga import GAConfig, tune_many
from agents.gain_table import GainTable
from dcmotor_env.files import atomic_write_text
from dcmotor_env.params import PlantConfig, get_preset
from dcmotor_env.scenario import DEFAULT_DURATION_S, Scenario

OMEGA0_RPM = tuple(np.linspace(500.0, 3000.0, 6).tolist())
#: set-points midway between the omega0 grid's multiples of 250 rpm: no grid point is a step of less than
#: 125 rpm, whose optimum sits on the derivative's stability edge (Kd ~ 0.052) and would pull interpolated
#: neighbours towards it
SETPOINT_RPM = tuple(np.linspace(125.0, 2875.0, 12).tolist())
LOAD_NM = (0.0, 0.25, 0.5)
HOLD_S = 0.5


def build(
    preset: str | PlantConfig = "paper",
    *,
    omega0_rpm: Sequence[float] = OMEGA0_RPM,
    setpoint_rpm: Sequence[float] = SETPOINT_RPM,
    load_torque_nm: Sequence[float] = LOAD_NM,
    ga: GAConfig | None = None,
    seed: int = 0,
    command: str = "",
) -> GainTable:
    cfg = ga or LabelConfig(n=1, seed=seed).labeller
    grid = [(w, s, t) for w in omega0_rpm for s in setpoint_rpm for t in load_torque_nm]
    shape = (len(omega0_rpm), len(setpoint_rpm), len(load_torque_nm), 3)
    scs = [Scenario(w, s, t, DEFAULT_DURATION_S) for w, s, t in grid]
    # a set-point change during operation: HOLD_S at omega0 (the loop settles, the integral holds the
    # load), then the step; the hold segment's own eq. 21 is ~0, so the mean is the step's
    scs_change = [Scenario(w, [[0.0, w], [HOLD_S, s]], t, HOLD_S + DEFAULT_DURATION_S) for w, s, t in grid]
    seeds = np.random.SeedSequence(seed).spawn(2 * len(scs))
    t0 = time.perf_counter()
    res = tune_many(scs, seeds[: len(scs)], preset, config=cfg)
    res_c = tune_many(scs_change, seeds[len(scs) :], preset, config=cfg)
    gains = np.array([r.gains for r in res]).reshape(shape)
    gains_change = np.array([r.gains for r in res_c]).reshape(shape)
    meta: dict[str, Any] = {
        "command": command,
        "labeller": cfg.to_dict(),
        "seed": seed,
        "objective": np.array([r.objective for r in res]).reshape(shape[:3]).tolist(),
        "objective_change": np.array([r.objective for r in res_c]).reshape(shape[:3]).tolist(),
        "hold_s": HOLD_S,
        "plant": get_preset(preset).to_dict(),
        "seconds": round(time.perf_counter() - t0, 1),
        "package_version": dcmotor_env.__version__,
    }
    name = get_preset(preset).name
    return GainTable(
        tuple(omega0_rpm), tuple(setpoint_rpm), tuple(load_torque_nm), gains, name, meta, gains_change
    )


def run(
    out: str | Path,
    preset: str | PlantConfig = "paper",
    seed: int = 0,
    *,
    grid: tuple[int, int, int] | None = None,
    library: bool = True,
    stable: bool = True,
) -> Path:
    """Build and write the table; ``grid`` (points per axis, over the default ranges) shrinks it (tests);
    ``library=False``: the labeller without its library of basins (``dcmotor gain-table --no-library``);
    ``stable=False``: unstable closed loops accepted (``--allow-unstable``)."""
    from dataclasses import replace

    from dcmotor_env.files import folder_lock, output_folder

    # the plant's labeller; a bad seed is refused here, before --out is created
    lab = LabelConfig(n=1, seed=seed, preset=preset).labeller
    out = output_folder(out)
    with folder_lock(out):  # one writer per folder: a second run on --out is refused
        where = f"--preset {preset}" if isinstance(preset, str) else f"--plant FILE (plant {preset.name!r})"
        cmd = (
            f"dcmotor gain-table {where} --seed {seed} --out {out}"
            + ("" if library else " --no-library")
            + ("" if stable else " --allow-unstable")
        )
        ga = replace(lab, seed_points=lab.seed_points if library else (), stable_only=stable)
        axes: dict[str, Any] = {}
        if grid is not None:
            axes = {
                "omega0_rpm": tuple(np.linspace(OMEGA0_RPM[0], OMEGA0_RPM[-1], grid[0]).tolist()),
                "setpoint_rpm": tuple(np.linspace(SETPOINT_RPM[0], SETPOINT_RPM[-1], grid[1]).tolist()),
                "load_torque_nm": tuple(np.linspace(LOAD_NM[0], LOAD_NM[-1], grid[2]).tolist()),
            }
        table = build(preset, seed=seed, command=cmd, ga=ga, **axes)
        path = out / "table.json"
        atomic_write_text(path, json.dumps(table.to_dict(), indent=1, allow_nan=False) + "\n")
        return path
