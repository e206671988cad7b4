"""Memory of long scenarios (issue #33 item 9: one 3,600 s scenario peaked at 7.3 GB in ``dcmotor bench``).

What a run must keep grows with its length: 24 bytes of gains a decision (100 a second), plus any trace
asked for. The harness kept 64 copies of the gains (one per env of its vector-env block, padding
included), and ``_episodes`` a list of small arrays (~200 bytes a decision); a scenario figure simulated
and drew all 36 million 1e-4 s samples of a 3,600 s run. Peaks are measured as growth between a short and
a long scenario (tracemalloc traces numpy's allocations), or as resident memory in a child process for
the figure (its record buffer is a memory map, which tracemalloc does not see).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.fixed import FixedController
from dcmotor_env.evaluation import evaluate
from dcmotor_env.render import gain_steps
from dcmotor_env.scenario import Scenario
from dcmotor_env.simulate import _profile_trace, simulate, simulate_overview

G = (2.05, 10.0, 0.009)
GAIN_ROW_BYTES = 3 * 8  # one decision's gains, float64


class _Single(FixedController):
    """Fixed gains through ``gym.make`` (the harness's one-episode-at-a-time path)."""

    batched = False


def _long(duration_s: float) -> Scenario:
    """A set-point change half-way, a load change at a quarter."""
    half, quarter = round(duration_s / 2, 2), round(duration_s / 4, 2)
    return Scenario(500.0, [[0.0, 1500.0], [half, 1000.0]], [[0.0, 0.2], [quarter, 0.4]], duration_s)


def _peak(fn: Callable[[], Any]) -> int:
    """Peak bytes numpy and Python allocate while ``fn`` runs (its result included)."""
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _growth(run: Callable[[Scenario], Any], short_s: float, long_s: float) -> tuple[int, int]:
    """(peak of the long scenario - peak of the short one, decisions between them)."""
    run(_long(short_s))  # compiled kernels and caches first
    short = _peak(lambda: run(_long(short_s)))
    long = _peak(lambda: run(_long(long_s)))
    return long - short, round((long_s - short_s) * 100)


@pytest.mark.parametrize(
    ("name", "ctrl", "keys", "row_bytes"),
    [
        ("batched", FixedController, (), GAIN_ROW_BYTES),
        ("batched", FixedController, ("features", "omega_rpm"), GAIN_ROW_BYTES + 4 * 8),
        ("single", _Single, (), GAIN_ROW_BYTES),
        ("single", _Single, ("features", "omega_rpm"), GAIN_ROW_BYTES + 4 * 8),
    ],
)
def test_evaluation_memory_grows_by_what_a_run_keeps(
    name: str, ctrl: type[FixedController], keys: tuple[str, ...], row_bytes: int
) -> None:
    # the batched path simulates 64 envs (the padded block), so it gets the shorter scenario
    long_s = 20.0 if name == "batched" else 40.0
    grow, steps = _growth(lambda sc: evaluate([("f", ctrl())], [sc], trace_keys=keys), 2.0, long_s)
    need = steps * row_bytes
    # before: 64 rows per decision on the batched path (20x need), ~200 bytes a value on the single one
    assert grow < 3 * need + 200_000, f"{name} {keys}: grew {grow / 1e6:.2f} MB for {need / 1e6:.2f} MB kept"


def test_simulate_substep_record_has_no_temporaries_beyond_its_traces() -> None:
    sc = _long(20.0)
    n = sc.n_substeps
    simulate(_long(2.0), G, features=False)
    peak = _peak(lambda: simulate(sc, G, features=False))
    # speed, current, voltage, set-point, load and time: 48 bytes a sample (before: ~64, index temporaries)
    assert peak < 48 * n * 1.05 + 1_000_000


CHILD = textwrap.dedent(
    """
    import resource, sys
    import numpy as np
    from dcmotor_env.scenario import Scenario
    from experiments.figures import scenario_figure

    def figure(duration_s):
        sc = Scenario(500.0, [[0.0, 1500.0], [duration_s / 3, 900.0], [duration_s / 2, 2000.0]], 0.2,
                      duration_s)
        n = sc.n_steps
        wobble = np.tile([2.05, 10.0, 0.009], (n, 1)) * (1 + 0.2 * np.sin(np.arange(n) / 7.0))[:, None]
        scenario_figure(sys.argv[1], sc, "paper", {"fixed": np.tile([2.05, 10.0, 0.009], (n, 1)),
                                                   "wobble": wobble})

    scale = 1 if sys.platform == "darwin" else 1024  # ru_maxrss: bytes on macOS, KiB on Linux
    figure(1.5)  # imports, compiled kernels, matplotlib's caches
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale
    figure(float(sys.argv[2]))
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale - base)
    """
)


def test_scenario_figure_of_a_long_run_stays_small(tmp_path: Path) -> None:
    pytest.importorskip("resource")  # POSIX
    duration_s = 360.0
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(tmp_path / "long.png"), str(duration_s)],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    grow = int(out.stdout.split()[-1])
    # one full-resolution copy of the traces of one run (48 bytes a 1e-4 s sample): 173 MB here; before,
    # the figure grew by ~10 of those (two runs' traces, matplotlib's paths of them, the despiked voltage)
    one_copy = 48 * round(duration_s / 1e-4)
    assert grow < one_copy / 3, f"grew {grow / 1e6:.0f} MB (one copy of the traces: {one_copy / 1e6:.0f} MB)"


# -- the overview is the run, where it keeps a sample ------------------------------------------------
@pytest.mark.parametrize("preset", ["paper", "realistic"])
def test_overview_keeps_samples_of_the_run_exactly(preset: str) -> None:
    sc = Scenario(800.0, [[0.0, 1000.0], [7.3, 2000.0], [15.0001, 300.0]], [[0.0, 0.1], [3.0, 0.4]], 30.0)
    n = sc.n_steps
    gains = np.tile(G, (n, 1)) * np.linspace(0.8, 1.2, n)[:, None]
    full = simulate(sc, gains, preset, features=False)
    windows = [(0.0, 0.06), (7.3, 7.36), (15.0001, 15.0601)]
    ov = simulate_overview(sc, gains, preset, windows, max_samples=1000, bins=300)
    j = np.rint(ov.t_s / 1e-4).astype(np.int64) - 1
    assert np.all(np.diff(j) > 0) and ov.t_s.size < 300 * 8 + 3 * 602
    for key in ("t_s", "omega_rpm", "current_a", "voltage_v", "setpoint_rpm", "load_torque_nm"):
        np.testing.assert_array_equal(getattr(ov, key), getattr(full, key)[j], err_msg=key)
    assert ov.objective == full.objective and ov.metrics == full.metrics
    for key in ("omega_rpm", "current_a", "voltage_v"):  # every peak, at its time
        assert getattr(ov, key).max() == getattr(full, key).max()
        assert getattr(ov, key).min() == getattr(full, key).min()
    for a, b in windows:  # the zooms in full
        sel = (full.t_s >= a - 1e-9) & (full.t_s <= b + 1e-9)
        assert np.isin(np.flatnonzero(sel), j).all()


def test_overview_of_a_diverged_run_keeps_where_it_froze() -> None:
    sc = Scenario(800.0, 1500.0, 0.2, 30.0)
    gains = np.tile(G, (sc.n_steps, 1))
    gains[1000:] = 10.0  # diverges after 10 s
    full = simulate(sc, gains, features=False)
    ov = simulate_overview(sc, gains, windows=[(0.0, 0.06)], max_samples=1000, bins=300)
    assert full.diverged and ov.diverged and ov.objective == full.objective

    def frozen_from(w: np.ndarray, i: np.ndarray, v: np.ndarray) -> int:
        moving = np.flatnonzero((w[1:] != w[:-1]) | (i[1:] != i[:-1]) | (v[1:] != v[:-1]))
        return int(moving[-1] + 1)

    k_full = frozen_from(full.omega_rpm, full.current_a, full.voltage_v)
    k_ov = frozen_from(ov.omega_rpm, ov.current_a, ov.voltage_v)
    assert ov.t_s[k_ov] == full.t_s[k_full]


def test_overview_of_a_short_run_is_simulate() -> None:
    sc = Scenario.trial(3)
    a = simulate_overview(sc, G, windows=[(0.0, 0.06)])
    b = simulate(sc, G, features=False)
    assert a.t_s.shape == (sc.n_substeps,)
    for key in ("t_s", "omega_rpm", "current_a", "voltage_v", "setpoint_rpm", "load_torque_nm"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))


@pytest.mark.parametrize("record", ["substep", "control"])
def test_setpoint_and_load_traces_are_the_values_in_force(record: str) -> None:
    sc = Scenario(500.0, [[0.0, 1500.0], [0.0137, 900.0], [0.02, 1200.0]], [[0.0, 0.1], [0.0199, 0.3]], 0.05)
    r = simulate(sc, G, record=record)
    every = 1 if record == "substep" else 100
    j = (np.arange(r.t_s.size) + 1) * every - 1  # the last substep of each sample
    np.testing.assert_array_equal(r.setpoint_rpm, _profile_trace(sc.setpoint_profile, j, 1e-4))
    np.testing.assert_array_equal(r.load_torque_nm, _profile_trace(sc.load_profile, j, 1e-4))


def test_gain_steps_overview() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(50_000) * 0.01
    steady = np.repeat(rng.uniform(1, 2, (50, 3)), 1000, axis=0)  # 50 distinct rows: drawn exactly
    ts, gs = gain_steps(t, steady, 500.0, max_rows=100)
    assert ts.size == 51
    held = np.searchsorted(ts, t, side="right") - 1  # the row a step plot shows at each time
    np.testing.assert_array_equal(gs[held], steady)
    noisy = rng.uniform(0, 1, (50_000, 3))
    ts, gs = gain_steps(t, noisy, 500.0, max_rows=800)
    assert ts.size <= 801 and np.isin(ts[:-1], t).all()
    np.testing.assert_array_equal(gs.max(axis=0), noisy.max(axis=0))
    np.testing.assert_array_equal(gs.min(axis=0), noisy.min(axis=0))
    ts, gs = gain_steps(t[:10], noisy[:10], 0.1, max_rows=800)  # within the limit: every row
    np.testing.assert_array_equal(gs[:-1], noisy[:10])
