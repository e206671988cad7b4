"""The kernel itself: compiled variants, metrics levels and the on-disk cache."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from dcmotor_env import Scenario, simulate
from dcmotor_env.batch import MotorBatch
from dcmotor_env.params import PRESETS, PlantConfig

CHILD = """
import json, sys, numpy as np
from dcmotor_env import simulate, kernel
level, n = sys.argv[1], int(sys.argv[2])
g = np.tile([2.05, 10.0, 0.009], (n, 1))
r = simulate("trial1", g, batch=True, record="none", features=False, stats=level)
out = {"objective": float(r.objective[0])}
if level == "full":
    out["iae"] = r.metrics[0]["iae"]
fn = kernel._KERNELS[("dc", "ideal", {"objective": 1, "full": 2}[level], n >= kernel.PARALLEL_MIN_MOTORS)]
out["cache_hits"] = sum(fn.stats.cache_hits.values())
print(json.dumps(out))
"""


def _child(env: dict, level: str, n: int) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, level, str(n)], env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_cached_variants_do_not_collide(tmp_path) -> None:
    # Regression: the serial and parallel variants once shared one cache entry (same function name and
    # line), so a new process loaded the serial machine code for parallel calls (half the throughput).
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    first = _child(env, "objective", 1)  # compiles and caches the objective-only serial variant
    full = _child(env, "full", 1)  # another level: not that entry
    assert full["iae"] > 0.0 and full["cache_hits"] == 0
    assert full["objective"] == pytest.approx(first["objective"], rel=1e-12)
    par = _child(env, "full", 300)  # the parallel variant must compile its own code, not load the serial
    assert par["cache_hits"] == 0
    assert par["objective"] == full["objective"]
    again = _child(env, "full", 300)  # and its own entry is then reused
    assert again["cache_hits"] >= 1


def test_objective_level_equals_full_level() -> None:
    rng = np.random.default_rng(3)
    scs = Scenario.heldout(40, 9)
    gains = np.column_stack([rng.uniform(0, 6, 40), rng.uniform(0, 10, 40), rng.uniform(0, 0.08, 40)])
    a = simulate(scs, gains, batch=True, record="none", features=False, stats="objective")
    b = simulate(scs, gains, batch=True, record="none", features=False, stats="full")
    np.testing.assert_array_equal(a.objective, b.objective)
    np.testing.assert_array_equal(a.diverged, b.diverged)
    with pytest.raises(RuntimeError, match="full"):
        _ = a.metrics


def test_serial_and_parallel_agree() -> None:
    scs = Scenario.heldout(300, 2)
    gains = np.tile([1.5, 8.0, 0.004], (300, 1))
    big = simulate(scs, gains, batch=True, record="none", features=False)
    for k in (0, 150, 299):
        assert simulate(scs[k], gains[k], record="none").objective == big.objective[k]


def test_split_calls_equal_one_call() -> None:
    sc = Scenario.trial(3, seed=4)
    one = MotorBatch(PRESETS["realistic"], 1)
    one.reset([sc])
    one.advance(np.array([[2.0, 9.0, 0.01]]), sc.n_substeps)
    many = MotorBatch(PRESETS["realistic"], 1)
    many.reset([sc])
    for chunk in (1, 99, 100, 9800, 37, sc.n_substeps - 10037):
        many.advance(np.array([[2.0, 9.0, 0.01]]), chunk)
    np.testing.assert_array_equal(one.x, many.x)
    np.testing.assert_array_equal(one.acc, many.acc)


@pytest.mark.parametrize("preset", ["paper", "realistic"])
@pytest.mark.parametrize("stats", ["objective", "full"])
def test_restart_from_equals_reset(preset: str, stats: str) -> None:
    # The GA restarts its conditions by copying a batch reset once (Fitness): every motor must then be,
    # and run, bit for bit as one reset on its scenario and motor, whatever the other motors' profiles.
    plant = PRESETS[preset]
    scs = [*Scenario.heldout(3, 5), Scenario.trial(3, seed=1), Scenario.trial(1)]
    mps = [
        replace(plant.motor, ra=plant.motor.ra * (1.0 + 0.05 * k), j=plant.motor.j * (1.0 - 0.03 * k))
        for k in range(5)
    ]
    start = MotorBatch(plant, len(scs), stats=stats)
    start.reset(scs, motor_params=mps)
    before = {k: v.copy() for k, v in vars(start).items() if isinstance(v, np.ndarray)}
    before_motors = start.model.motors.copy()
    rows = np.array([4, 0, 3, 3, 1, 2, 0])
    gains = np.tile([[2.0, 9.0, 0.01], [0.5, 3.0, 0.002]], (4, 1))[: rows.size]
    fast = MotorBatch(plant, rows.size, stats=stats)
    fast.reset([scs[0]] * rows.size)
    fast.advance(gains, 500)  # a used batch: nothing of its last run may leak into the restart
    fast.restart_from(start, rows)
    slow = MotorBatch(plant, rows.size, stats=stats)
    slow.reset([scs[int(r)] for r in rows], motor_params=[mps[int(r)] for r in rows])
    for name in ("x", "ks", "n_segments", "n_substeps", "gains"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name), err_msg=name)
    # the plant's records: coefficients, motor constants, noise keys
    np.testing.assert_array_equal(fast.model.motors, slow.model.motors)
    for name in ("sp_t", "sp_v", "tl_t", "tl_v", "acc"):  # slow's arrays may be narrower (its own widest)
        w = getattr(slow, name).shape[1]
        np.testing.assert_array_equal(getattr(fast, name)[:, :w], getattr(slow, name), err_msg=name)
    n_sub = max(s.n_substeps for s in scs)
    fast.advance(gains, n_sub)
    slow.advance(gains, n_sub)
    np.testing.assert_array_equal(fast.x, slow.x)
    np.testing.assert_array_equal(fast.ks, slow.ks)
    np.testing.assert_array_equal(fast.objective(), slow.objective())
    if stats == "full":
        for m in range(rows.size):
            assert fast.segment_metrics(m) == slow.segment_metrics(m)
    for k, v in before.items():  # the copies never write into start
        np.testing.assert_array_equal(getattr(start, k), v, err_msg=k)
    np.testing.assert_array_equal(start.model.motors, before_motors)


def test_restart_from_refusals() -> None:
    plant = PRESETS["paper"]
    scs = Scenario.heldout(3, 5)
    start = MotorBatch(plant, 3, stats="objective")
    with pytest.raises(ValueError, match="not advanced"):  # built, never reset
        MotorBatch(plant, 2, stats="objective").restart_from(start, [0, 1])
    start.reset(scs)
    mb = MotorBatch(plant, 2, stats="objective")
    mb.restart_from(start, [2, 0])
    with pytest.raises(ValueError, match="rows"):
        mb.restart_from(start, [0, 1, 2])
    with pytest.raises(ValueError, match="same plant"):
        MotorBatch(PRESETS["realistic"], 1, stats="objective").restart_from(start, [0])
    with pytest.raises(ValueError, match="same plant"):
        MotorBatch(plant, 1, stats="full").restart_from(start, [0])
    noisy = PlantConfig(name="noisy", speed_noise_std_rpm=10.0)
    with pytest.raises(ValueError, match="noise"):
        MotorBatch(noisy, 1, stats="objective").restart_from(MotorBatch(noisy, 1, stats="objective"), [0])
    start.reset(scs[:1], idx=[1])  # a partial reset of a fresh batch leaves it fresh
    mb.restart_from(start, [1, 1])
    start.advance(np.zeros((3, 3)), 1)
    with pytest.raises(ValueError, match="not advanced"):
        mb.restart_from(start, [0, 1])
    start.reset(scs[:1], idx=[0])  # a partial reset does not undo the others' run
    with pytest.raises(ValueError, match="not advanced"):
        mb.restart_from(start, [0, 1])
    start.reset(scs)
    mb.restart_from(start, [0, 1])


def test_batch_contract() -> None:
    with pytest.raises(ValueError, match="stats"):
        MotorBatch(PRESETS["paper"], 2, stats="some")
    with pytest.raises(ValueError, match="at least one"):
        MotorBatch(PRESETS["paper"], 0)


def test_variant_names_carry_the_metrics_source_digest() -> None:
    # Regression: numba keys a cache entry by the kernel file's timestamp, so a change to the metrics it
    # inlines (a new accumulator slot) once ran stale machine code; the digest in the name prevents it.
    import hashlib
    from pathlib import Path

    from dcmotor_env import kernel, metrics, motor

    digest = hashlib.sha256(Path(metrics.__file__).read_bytes()).hexdigest()[:10]
    # and the plant's substep, which the kernel inlines too
    plant_digest = hashlib.sha256(Path(motor.__file__).read_bytes()).hexdigest()[:10]
    for fn in kernel._KERNELS.values():
        assert fn.py_func.__name__.endswith(f"_{plant_digest}_{digest}")
