"""The labeller (GA + Nelder-Mead + compass polish, restarts) and the gain-table baseline."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agents.ga import DRIVE_LABELLER, LABELLER, GAConfig, compass_many, nelder_mead_many, tune, tune_many
from agents.gain_table import GainTable, GainTableController, GainTableError, load_table
from dcmotor_env import Scenario, simulate
from dcmotor_env.actions import ActionMap


class Quadratic:
    """A stand-in for ``Fitness``: sum of (u - c)^2 per condition (c outside the box for condition 1)."""

    centres = np.array([[0.3, -0.2, 0.5], [0.1, 1.4, -0.7]])

    def __init__(self) -> None:
        self.evaluations = 0

    def pairs(self, cond: np.ndarray, u: np.ndarray) -> np.ndarray:
        self.evaluations += len(u)
        return np.sum((np.clip(u, -1, 1) - self.centres[cond]) ** 2, axis=1)


def test_nelder_mead_and_compass_find_the_known_minimum_inside_and_on_a_bound() -> None:
    fit = Quadratic()
    cond = np.array([0, 1])
    u0 = np.zeros((2, 3))
    j0 = fit.pairs(cond, u0)
    u, j = nelder_mead_many(fit, cond, u0, j0, step=0.1, iterations=200)  # type: ignore[arg-type]
    np.testing.assert_allclose(u[0], Quadratic.centres[0], atol=1e-3)
    # condition 1's minimum over the box is the centre with Ki clipped to the bound: u = (0.1, 1, -0.7)
    u2, j2 = compass_many(fit, cond, u, j, step=0.02, min_step=1e-6)  # type: ignore[arg-type]
    np.testing.assert_allclose(u2[1], [0.1, 1.0, -0.7], atol=1e-5)
    assert j2[1] == pytest.approx(0.4**2, abs=1e-8) and np.all(j2 <= j)


def test_labeller_matches_differential_evolution_on_trials_1_and_2() -> None:
    # differential evolution (popsize 20, 200 generations, seed 0) reaches 0.009015 / 0.010292 here
    for k, ref in ((1, 0.009015), (2, 0.010292)):
        r = tune(Scenario.trial(k), config=LABELLER, seed=0)
        assert r.objective <= 1.02 * ref, (k, r.objective)
        assert simulate(Scenario.trial(k), r.gains, record="none").objective == pytest.approx(r.objective)


def test_polished_results_do_not_depend_on_grouping_and_beat_the_bare_ga() -> None:
    scs = Scenario.heldout(5, 11)
    seeds = [np.random.SeedSequence(3, spawn_key=(i,)) for i in range(5)]
    together = tune_many(scs, seeds, config=LABELLER)
    alone = [tune_many([s], [ss], config=LABELLER)[0] for s, ss in zip(scs, seeds, strict=True)]
    for x, y in zip(together, alone, strict=True):
        assert np.array_equal(x.gains, y.gains) and x.objective == y.objective
    bare = tune_many(scs, seeds, config=GAConfig(population=32, generations=3, engine="vectorized"))
    assert all(p.objective <= b.objective for p, b in zip(together, bare, strict=True))


def test_labeller_config_validation() -> None:
    for kwargs, needle in (
        ({"polish": -1}, "polish"),
        ({"restarts": 0}, "restarts"),
        ({"polish_step": 2}, "step"),
        ({"hops": ((0, 4, 1),)}, r"hops = \(\(0, 4, 1\),\): must be \(radius, points, starts\)"),
        ({"hops": ((0.1, 4, 5),)}, r"starts in \[1, points\]"),
        ({"hops": ((0.1, 4.0, 1),)}, "hops"),
        ({"hops": "abc"}, "hops = 'abc'"),
    ):
        with pytest.raises(ValueError, match=needle):
            GAConfig(**kwargs)


def test_basin_hops_cross_to_the_better_braking_basin_and_leave_the_paper_labeller_as_it_was() -> None:
    # condition 41 of a realistic --seed 777 dataset, 1674 -> 126 rpm: the drive's labeller without hops
    # ended at J = 0.0384, 1.34x differential evolution's 0.0286 (benchmarks.label_quality), in a basin
    # next to the optimum's; the hops cross over
    from agents.dataset import LabelConfig, condition

    sc, ss = condition(777, 41, LabelConfig(n=100, seed=777, preset="realistic").duration_s)
    assert tune(sc, "realistic", config=replace(DRIVE_LABELLER, hops=()), seed=ss).objective > 1.2 * 0.0286
    assert tune(sc, "realistic", config=DRIVE_LABELLER, seed=ss).objective <= 1.1 * 0.0286
    # pygad (one fitness per condition) hops too: more evaluations, never a worse result
    plain = GAConfig(population=16, generations=2, engine="pygad")
    a, b = (tune(sc, "realistic", config=c, seed=ss) for c in (plain, replace(plain, hops=((0.12, 16, 1),))))
    assert b.evaluations > a.evaluations and b.objective <= a.objective
    # the paper labeller has none, and its settings (so the hashes of its datasets) are unchanged
    assert LABELLER.hops == () and "hops" not in LABELLER.to_dict()
    cfg = LabelConfig(n=3, seed=1, preset="realistic")
    back = LabelConfig.from_settings(json.loads(json.dumps(cfg.settings())))
    assert back == cfg and back.ga.hops == DRIVE_LABELLER.hops and back.config_hash() == cfg.config_hash()


def test_library_points_start_every_population_so_the_result_is_never_worse_than_them() -> None:
    # condition 59 of a --seed 777 dataset: the labeller without the library ended in the slow basin
    # (0.14, 10, 0.00056), J = 0.026, while differential evolution's optimum (1.514, 10, 0.00267) has
    # J = 0.0093; each engine evaluates the library's points, so it can do no worse than the best of them
    from agents.dataset import condition

    sc, ss = condition(777, 59)
    point = (1.514, 10.0, 0.00267)
    j_point = simulate(sc, point, record="none").objective
    plain = replace(LABELLER, seed_points=())
    for cfg in (plain, GAConfig(population=16, generations=2, engine="pygad")):
        assert tune(sc, config=cfg, seed=ss).objective > 2 * j_point  # the miss this fixes
        assert tune(sc, config=replace(cfg, seed_points=(point,)), seed=ss).objective <= j_point
    assert tune(sc, config=LABELLER, seed=ss).objective <= 1.01 * j_point  # the shipped library


def test_seed_points_are_validated_and_survive_a_manifest_round_trip() -> None:
    from agents.dataset import LabelConfig

    for pts, needle in (
        (((1.0, 2.0),), "seed_points = .*3 finite numbers >= 0"),
        (((1.0, -2.0, 0.1),), "seed_points = .*3 finite numbers >= 0"),
        (((1.0, float("nan"), 0.1),), "seed_points = .*3 finite numbers >= 0"),
        ("abc", "seed_points = 'abc'"),
        (((1.0, 1.0, 0.01),) * 4, r"seed_points: 4 gain sets: must be fewer than population \(4\)"),
    ):
        with pytest.raises(ValueError, match=needle):
            GAConfig(population=4, seed_points=pts)  # type: ignore[arg-type]
    cfg = LabelConfig(n=3, seed=1)
    back = LabelConfig.from_settings(json.loads(json.dumps(cfg.settings())))
    assert (
        back == cfg
        and back.config_hash() == cfg.config_hash()
        and back.ga.seed_points == LABELLER.seed_points
    )


def test_library_is_the_k_means_centres_of_the_optima_in_action_coordinates() -> None:
    from benchmarks.label_quality import library

    amap = ActionMap()
    centres = np.array([[0.5, 1.0, -0.7], [-0.2, 1.0, -0.9], [0.8, 0.3, -0.1]])
    rng = np.random.default_rng(0)
    u = np.repeat(centres, 30, axis=0) + rng.normal(0, 0.01, (90, 3))
    lib = np.array(library(amap.to_gains(np.clip(u, -1, 1)), 3))
    got = amap.to_action(lib)
    for c in centres:  # each true centre has a library point within the noise (order is k-means')
        assert np.min(np.max(np.abs(got - c), axis=1)) < 0.01
    assert all(f"{g:.4g}" == repr(g) or float(f"{g:.4g}") == g for g in lib.ravel())


def small_table() -> GainTable:
    amap = ActionMap()
    w0, sp, tl = (500.0, 3000.0), (125.0, 1500.0, 2875.0), (0.0, 0.5)
    # gains linear in action coordinates over the grid: trilinear interpolation is then exact
    grid = np.stack(np.meshgrid(np.arange(2), np.arange(3), np.arange(2), indexing="ij"), axis=-1)
    u = np.stack([0.2 + 0.1 * grid[..., 0], 0.9 - 0.05 * grid[..., 1], -0.6 + 0.02 * grid[..., 2]], axis=-1)
    g = amap.to_gains(u.reshape(-1, 3)).reshape(u.shape)
    return GainTable(w0, sp, tl, g, "paper", {}, gains_change=g * 0.5)


def test_gain_table_interpolates_exactly_and_clamps_to_the_grid() -> None:
    t, amap = small_table(), ActionMap()
    np.testing.assert_allclose(
        t.interpolate(amap, np.array([[500.0, 1500.0, 0.5]])), [t.gains[0, 1, 1]], rtol=1e-6
    )
    mid = t.interpolate(amap, np.array([[1750.0, 812.5, 0.25]]))  # halfway on every axis
    want = amap.to_gains(np.array([[0.25, 0.9 - 0.025, -0.59]]))
    np.testing.assert_allclose(mid, want, rtol=1e-6)
    far = t.interpolate(amap, np.array([[100.0, 5000.0, 9.0]]))
    np.testing.assert_allclose(far, [t.gains[0, 2, 1]], rtol=1e-6)
    np.testing.assert_allclose(
        t.interpolate(amap, np.array([[500.0, 125.0, 0.0]]), change=True),
        [t.gains_change[0, 0, 0]],
        rtol=1e-6,
    )  # type: ignore[index]


def test_gain_table_controller_reads_the_condition_at_each_set_point_change(tmp_path: Path) -> None:
    from dcmotor_env.evaluation import evaluate

    t = small_table()
    (tmp_path / "table.json").write_text(json.dumps(t.to_dict()))
    ctrl = GainTableController.load(tmp_path, preset="paper")
    sc = Scenario(500.0, [[0.0, 1500.0], [0.5, 2875.0]], 0.5, 1.0)
    run = evaluate([("table", ctrl)], [sc])[0]
    # t = 0: omega0 500, set-point 1500, the load read from the steady-state current (exactly 0.5 N m)
    np.testing.assert_allclose(run.gains[0], t.gains[0, 1, 1], rtol=1e-6)
    assert np.all(run.gains[:50] == run.gains[0])
    # at 0.5 s: the speed then (about 1500 rpm), set-point 2875, from the set-point-change table
    w = 1500.0
    want = t.interpolate(ActionMap(), np.array([[w, 2875.0, 0.5]]), change=True)[0]
    np.testing.assert_allclose(run.gains[50], want, rtol=2e-3)
    assert np.all(run.gains[50:] == run.gains[50])


def test_gain_table_files_are_validated(tmp_path: Path) -> None:
    d = small_table().to_dict()
    (tmp_path / "table.json").write_text(json.dumps({**d, "gains": [[1, 2]]}))
    with pytest.raises(GainTableError, match="gains"):
        load_table(tmp_path)
    (tmp_path / "table.json").write_text(json.dumps(d))
    with pytest.raises(GainTableError, match="realistic"):
        load_table(tmp_path, preset="realistic")
    with pytest.raises(GainTableError, match="missing"):
        load_table(tmp_path / "nowhere")


def test_shipped_gain_table_is_a_bench_controller() -> None:
    from agents.registry import parse_specs
    from dcmotor_env.evaluation import evaluate

    runs = evaluate(parse_specs("gain-table,fixed"), [Scenario.trial(1)])
    assert runs[0].objective < runs[1].objective  # the table beats the one fixed gain set on Trial 1


def test_gain_table_without_the_library_records_it_and_labels_as_before(tmp_path: Path) -> None:
    from experiments.gain_table import run

    with_lib = json.loads(run(tmp_path / "a", grid=(2, 2, 2)).read_text())
    without = json.loads(run(tmp_path / "b", grid=(2, 2, 2), library=False).read_text())
    assert without["meta"]["command"].endswith("--no-library")
    assert without["meta"]["labeller"]["seed_points"] == [] and with_lib["meta"]["labeller"]["seed_points"]
