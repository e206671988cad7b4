"""The phase scheduler: its fitness is the harness's eq. 21, it schedules by phase after each change, and
``dcmotor train-phase`` writes a checkpoint every command can load."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agents import dataset
from agents.fixed import FixedController
from agents.ga import GAConfig
from agents.phase import (
    FEATURES,
    PhaseConfig,
    PhaseFitness,
    PhaseScheduler,
    meta_for,
    start_vector,
    train_phase,
    unflatten,
)
from dcmotor_env.actions import ActionMap
from dcmotor_env.controller import Task
from dcmotor_env.evaluation import evaluate
from dcmotor_env.params import get_preset
from dcmotor_env.scenario import Scenario, load_steps, random_profiles
from experiments import label

PLANT = get_preset("realistic")
GAINS = (0.236, 9.09, 0.00084)


def _scheduler(theta: np.ndarray, cfg: PhaseConfig) -> PhaseScheduler:
    return PhaseScheduler({k: v[0] for k, v in unflatten(theta, cfg).items()}, meta_for(cfg, PLANT, {}, {}))


def test_fitness_is_the_harness_objective_on_steps_and_profiles() -> None:
    cfg = PhaseConfig(hidden=4)
    rng = np.random.default_rng(0)
    th = start_vector(cfg, GAINS, rng)[None] + rng.normal(0, 0.03, (3, 7 * 4 + 4 + 4 * 9 + 9))
    odd = Scenario(500, [[0, 1500], [0.333, 700], [0.6, 2000]], [[0, 0.1], [0.5, 0.3]], duration_s=0.8)
    for scs in (
        [Scenario(1000, 2000, 0.1, duration_s=0.8), Scenario(2500, 300, 0.4, duration_s=0.8)],
        random_profiles(3, 5, segment_s=0.3),
        load_steps(3, 2, duration_s=0.8, window_s=(0.2, 0.6)),  # the load changes between decisions
        [odd, odd],
    ):
        j = PhaseFitness(scs, PLANT, cfg)(th)
        runs = evaluate([(f"c{i}", _scheduler(th[i], cfg)) for i in range(3)], scs, PLANT, workers=0)
        # bit for bit: the fitness holds gains over the decisions where none changes, the env does not
        np.testing.assert_array_equal(j, np.array([r.objective for r in runs]).reshape(3, -1))


def test_the_start_is_the_constant_pid_it_starts_from() -> None:
    cfg = PhaseConfig()
    ctrl = _scheduler(start_vector(cfg, GAINS, np.random.default_rng(0)), cfg)
    scs = [Scenario.trial(1), Scenario.trial(3)]
    a, b = (evaluate([(n, c)], scs, PLANT) for n, c in (("p", ctrl), ("f", FixedController(GAINS))))
    for x, y in zip(a, b, strict=True):
        assert x.objective == pytest.approx(y.objective, rel=1e-9)


def test_phases_follow_each_setpoint_change() -> None:
    cfg = PhaseConfig(phases=3, hidden=0)
    theta = np.zeros(7 * 9 + 9)
    theta[-9:] = np.linspace(-0.8, 0.8, 9)  # phase p's action: entries 3p..3p+2 of the bias
    ctrl = _scheduler(theta, cfg)
    ctrl.reset(task=Task(None, PLANT, ActionMap()))
    want = ActionMap().to_gains(theta[-9:].reshape(3, 3))
    seen = []
    for sp in (1000, 1000, 1000, 1000, 2000, 2000):
        info = {"setpoint_rpm": np.array([sp]), "measured_omega_rpm": np.array([900.0]), "current_a": [5.0]}
        seen.append(ctrl.decide_gains(np.zeros((1, 5)), info)[0])
    phase = [0, 1, 2, 2, 0, 1]  # held at the last phase until the set-point changes
    np.testing.assert_allclose(np.array(seen), want[phase], rtol=1e-12)


def test_weights_and_config_are_checked() -> None:
    cfg = PhaseConfig(hidden=0)
    meta = meta_for(cfg, PLANT, {}, {})
    with pytest.raises(Exception, match="weight shapes do not match"):
        PhaseScheduler({"w": np.zeros((7, 8)), "b": np.zeros(9)}, meta)
    with pytest.raises(Exception, match="must be finite"):
        PhaseScheduler({"w": np.full((7, 9), np.nan), "b": np.zeros(9)}, meta)
    bad = {**meta, "model": {**meta["model"], "features": list(FEATURES[:3])}}
    with pytest.raises(Exception, match="field model"):
        PhaseScheduler({"w": np.zeros((7, 9)), "b": np.zeros(9)}, bad)
    for kw, needle in (
        ({"phases": 0}, "PhaseConfig.phases = 0: must be an int >= 1"),
        ({"sigma": -1.0}, "PhaseConfig.sigma = -1.0: must be a finite number > 0"),
        ({"n_val_profiles": 5, "n_profiles": 2}, "PhaseConfig.n_val_profiles = 5: must be <= n_profiles"),
        ({"n_val_load_steps": 5, "n_load_steps": 2}, "n_val_load_steps = 5: must be <= n_load_steps"),
        ({"n_load_steps": -1}, "PhaseConfig.n_load_steps = -1: must be an int >= 0"),
    ):
        with pytest.raises(ValueError, match=needle):
            PhaseConfig(**kw)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("data")
    label.run(
        d,
        dataset.LabelConfig(
            n=16, seed=3, shard_size=8, preset="realistic", ga=GAConfig(population=8, generations=2)
        ),
        workers=1,
        progress=False,
    )
    return d


def test_train_phase_writes_a_checkpoint_the_bench_loads(data: Path, tmp_path: Path) -> None:
    from experiments.cli import main

    argv = ["train-phase", "--data", str(data), "--out", str(tmp_path / "p"), "--no-progress"]
    small = ["--generations", "3", "--popsize", "4", "--n-val", "3", "--val-every", "1", "--hidden", "2"]
    few = ["--n-profiles", "2", "--n-val-profiles", "1", "--n-load-steps", "3", "--n-val-load-steps", "1"]
    assert main([*argv, *small, *few]) == 0
    summ = json.loads((tmp_path / "p" / "closed_loop.json").read_text())
    assert (summ["n_train_load_steps"], summ["n_val_load_steps"]) == (2, 1)
    assert summ["generations_run"] == 3 and summ["searched"] == 7 * 2 + 2 + 2 * 9 + 9
    # the kept weights are the best on validation, the start (a constant PID) included
    assert summ["val_geomean_ratio_after"] == min(v for _, v in summ["history"])
    ctrl = PhaseScheduler.load(tmp_path / "p", preset="realistic")
    assert ctrl.meta["dataset"]["config_hash"] and ctrl.meta["split"]["n_test"] > 0
    out = tmp_path / "b"
    assert main(["bench", "--preset", "realistic", "--controllers", f"phase={tmp_path / 'p'}",
                 "--scenarios", "trials", "--out", str(out), "--no-progress"]) == 0  # fmt: skip
    assert "phase[p]" in (out / "report.md").read_text()
    with pytest.raises(Exception, match="made for preset"):
        PhaseScheduler.load(tmp_path / "p", preset="paper")
    # a finished checkpoint is not overwritten without --force
    assert main([*argv, *small, *few]) == 2


def test_train_phase_uses_only_the_training_split(data: Path, tmp_path: Path) -> None:
    cfg = PhaseConfig(
        generations=1, popsize=4, n_val=3, n_profiles=0, n_val_profiles=0, n_load_steps=0, n_val_load_steps=0
    )
    res = train_phase(data, tmp_path / "p", cfg, log=lambda s: None)
    ds = dataset.LabelDataset.load(data)
    split = ds.split(0)
    assert res["n_train_conditions"] + res["n_val_conditions"] == split.train.size


def test_candidates_scored_on_dask_give_the_same_weights(data: Path, tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    from agents import checkpoint as ck

    cfg = PhaseConfig(
        hidden=2,
        generations=2,
        popsize=4,
        n_val=3,
        val_every=1,
        n_profiles=2,
        n_val_profiles=1,
        n_load_steps=2,
        n_val_load_steps=1,
    )
    train_phase(data, tmp_path / "one", cfg, log=lambda s: None)
    train_phase(data, tmp_path / "dask", cfg, workers=2, backend="dask", log=lambda s: None)
    train_phase(data, tmp_path / "loky", cfg, workers=2, log=lambda s: None)
    a = ck.load(tmp_path / "one")[0]
    for other in ("dask", "loky"):
        b = ck.load(tmp_path / other)[0]
        assert set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a), other
    with pytest.raises(ValueError, match="--scheduler tcp://x:1: needs --backend dask"):
        train_phase(data, tmp_path / "x", cfg, scheduler="tcp://x:1")
