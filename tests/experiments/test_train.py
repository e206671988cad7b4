from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from agents import checkpoint as ck
from agents import dataset
from agents.ga import GAConfig
from agents.lstm import LSTMController
from agents.mlp import ANNController
from agents.training import TrainConfig
from dcmotor_env.evaluation import evaluate
from experiments import label
from experiments.train import train

pytest.importorskip("torch")


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("data")
    label.run(
        d,
        dataset.LabelConfig(n=20, seed=2, shard_size=5, ga=GAConfig(population=8, generations=3)),
        workers=1,
        progress=False,
    )
    return d


SMALL = {"hidden": (8, 4), "epochs": 4, "eval_every": 2, "n_eval": 2}


def test_training_is_deterministic_and_self_describing(data: Path, tmp_path: Path) -> None:
    r1 = train(data, tmp_path / "a", TrainConfig(**SMALL), progress=False)
    train(data, tmp_path / "b", TrainConfig(**SMALL), progress=False)
    wa, meta = ck.load(tmp_path / "a")
    wb, _ = ck.load(tmp_path / "b")
    for k in wa:
        np.testing.assert_array_equal(wa[k], wb[k], err_msg=k)
    assert meta["preset"] == "paper" and meta["model_kind"] == "lstm"
    for key in ("normalization", "feature_spec", "dataset", "split", "env_id", "results", "train_config"):
        assert key in meta
    from agents.dataset import LabelDataset

    assert meta["dataset"]["config_hash"] == LabelDataset.load(data).config_hash
    assert np.isfinite(r1["test_loss"]) and r1["epochs_run"] == 4
    tags = set()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "a" / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"train/loss", "val/loss", "val/rel_err_kd", "charts/closed_loop_objective"} <= tags


def test_resume_equals_uninterrupted(data: Path, tmp_path: Path) -> None:
    cfg = TrainConfig(**SMALL)
    train(data, tmp_path / "full", cfg, progress=False)
    part = train(data, tmp_path / "cut", cfg, progress=False, stop_after=2)
    assert part == {"interrupted_after_epoch": 1}
    train(data, tmp_path / "cut", cfg, progress=False, resume=True)
    wa, _ = ck.load(tmp_path / "full")
    wb, _ = ck.load(tmp_path / "cut")
    for k in wa:
        np.testing.assert_array_equal(wa[k], wb[k], err_msg=k)
    with pytest.raises(ValueError, match="other settings"):
        train(data, tmp_path / "cut", TrainConfig(**{**SMALL, "lr": 0.01}), progress=False, resume=True)


def test_controllers_from_trained_checkpoints(data: Path, tmp_path: Path) -> None:
    train(data, tmp_path / "lstm", TrainConfig(**SMALL), progress=False)
    train(data, tmp_path / "ann", TrainConfig(kind="ann", **SMALL), progress=False)
    lstm = LSTMController.load(tmp_path / "lstm", preset="paper")
    ann = ANNController.load(tmp_path / "ann")
    with pytest.raises(ck.CheckpointError, match="'realistic' is required"):
        LSTMController.load(tmp_path / "lstm", preset="realistic")
    with pytest.raises(ck.CheckpointError, match="model_kind"):
        ANNController.load(tmp_path / "lstm")
    sc = dataset.condition(2, 3)[0]
    a, b = evaluate([("a", lstm)], [sc, sc])  # reset clears the hidden state: the same episode again
    assert a.objective == b.objective and np.isfinite(a.objective)
    assert np.isfinite(evaluate([("ann", ann)], [sc])[0].objective)
    # batched with the vector env: the same decisions as one env at a time
    n = 3
    venv = gym.make_vec("DCMotorPID-v0", num_envs=n, vectorization_mode="vector_entry_point", scenario=sc)
    obs, info = venv.reset(seed=0)
    lstm.reset()
    actions = []
    for _ in range(5):
        act = lstm.act(obs, info)
        actions.append(act)
        obs, _, _, _, info = venv.step(act)
    env = gym.make("DCMotorPID-v0", scenario=sc)
    obs1, info1 = env.reset(seed=0)
    lstm.reset()
    for t in range(5):
        a1 = lstm.act(obs1, info1)
        np.testing.assert_allclose(actions[t][0], a1, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(actions[t][2], a1, rtol=1e-5, atol=1e-6)
        obs1, _, te, tr, info1 = env.step(a1)
        if te or tr:  # an untrained net may diverge the motor; the vector env then autoresets
            break


def test_extended_recipe_and_dagger_round(data: Path, tmp_path: Path) -> None:
    cfg = TrainConfig(recipe="extended", dagger_rounds=1, dagger_epochs=1, **SMALL)
    res = train(data, tmp_path / "ext", cfg, progress=False)
    ctrl = LSTMController.load(tmp_path / "ext")
    assert ctrl.spec == "extended" and ctrl.model_config.head == "action"
    assert np.isfinite(res["test_loss"]) and (tmp_path / "ext" / "dagger.json").exists()
    sc = dataset.condition(2, 4)[0]
    gains = evaluate([("x", ctrl)], [sc])[0].gains
    lo, hi = np.array([0, 0, 0]), np.array([10, 10, 10])
    assert np.all((gains >= lo) & (gains <= hi))


def test_shipped_checkpoints_load_and_drive_the_env() -> None:
    from dcmotor_env import Scenario

    for cls in (LSTMController, ANNController):
        ctrl = cls.load(preset="paper")
        assert ctrl.meta["dataset"]["config_hash"] and ctrl.meta["split"]["n_test"] == 200
        assert np.isfinite(evaluate([("x", ctrl)], [Scenario.trial(1)])[0].objective)


def test_heldout_summaries_against_the_labels(data: Path, tmp_path: Path) -> None:
    from agents.dataset import LabelDataset
    from experiments.cli import main

    assert main(["heldout", "--data", str(data), "--controllers", "fixed", "--n-fit", "4"]) == 0
    from experiments.heldout import run

    summ = run(data, ["fixed"], n_fit=4, workers=1, out=tmp_path)
    ds = LabelDataset.load(data)
    n_test = len(ds.split(0).test)
    assert set(summ) == {"ga-oracle", "fixed-best", "fixed"}
    assert summ["ga-oracle"]["all"]["geomean_ratio"] == pytest.approx(1.0)
    assert summ["fixed"]["all"]["n"] == n_test and (tmp_path / "heldout.md").exists()


def test_heldout_refuses_test_conditions_a_checkpoint_trained_on(data: Path, tmp_path: Path) -> None:
    """Another --split-seed puts training conditions into the test set; heldout said nothing and
    reported them as held out."""
    from agents.dataset import LabelDataset
    from experiments.heldout import run, training_overlap

    train(data, tmp_path / "m", TrainConfig(**SMALL), progress=False)
    spec = [f"m=lstm={tmp_path / 'm'}"]
    assert run(data, spec, n_fit=4, workers=1)["m"]["all"]["n"] == len(LabelDataset.load(data).split(0).test)
    ds = LabelDataset.load(data)
    other = ds.split(1).test
    seen = set(ds.split(0).train.tolist())
    k = sum(int(i) in seen for i in other)
    assert k > 0
    with pytest.raises(ValueError, match=rf"{k} of the {other.size} test conditions .* trained or selected"):
        run(data, spec, n_fit=4, split_seed=1, workers=1)
    _, meta = ck.load(tmp_path / "m")
    assert training_overlap(meta, ds, other) == k
    # the checkpoint records its training conditions' hashes: the check needs no dataset (#33)
    gone = {**meta, "dataset": {**meta["dataset"], "path": str(tmp_path / "nowhere")}}
    assert training_overlap(gone, ds, other) == k
    # one of an earlier version, without them and without its dataset: a note, not an error
    old = {key: v for key, v in gone.items() if key != "training_conditions"}
    assert training_overlap(old, ds, other) is None


def test_adaptive_recipe_with_closed_loop_phase(data: Path, tmp_path: Path) -> None:
    from agents.closed_loop import ClosedLoopConfig

    # without profiles the validation set is the conditions alone (re-scored below)
    cl = ClosedLoopConfig(generations=3, batch=4, popsize=4, val_every=1, n_val=2, profile_share=0.0)
    cfg = TrainConfig(recipe="adaptive", closed_loop=cl, **SMALL)
    res = train(data, tmp_path / "a", cfg, progress=False)
    ctrl = LSTMController.load(tmp_path / "a")
    assert ctrl.spec == "adaptive" and ctrl.model_config.n_features == 6
    summ = json.loads((tmp_path / "a" / "closed_loop.json").read_text())
    assert summ["generations_run"] == 3 and len(summ["history"]) == 4
    # the kept head is the best on validation, the imitation head included
    assert summ["val_geomean_ratio_after"] <= summ["val_geomean_ratio_before"]
    assert summ["val_geomean_ratio_after"] == min(v for _, v in summ["history"])
    assert res["closed_loop"]["generations_run"] == 3
    # the checkpoint's head is the selected one: re-scoring the validation conditions gives that figure
    from agents.dataset import LabelDataset

    ds = LabelDataset.load(data)
    split = ds.split(0)
    rng = np.random.default_rng(np.random.SeedSequence([0, 1]))
    tr = rng.permutation(split.train)
    val = np.sort(tr[: max(1, round(0.1 * tr.size))])[:2]
    runs = evaluate([("a", ctrl)], ds.scenarios(val))
    j = np.array([r.objective for r in runs]) / ds.arrays["objective"][val]
    got = float(np.exp(np.mean(np.clip(np.log(j), -cl.clip_log_ratio, cl.clip_log_ratio))))
    assert got == pytest.approx(summ["val_geomean_ratio_after"], rel=1e-9)


def test_closed_loop_trains_on_profiles_too(data: Path, tmp_path: Path) -> None:
    from agents.closed_loop import ClosedLoopConfig, training_profiles

    cl = ClosedLoopConfig(generations=2, batch=8, popsize=4, val_every=1, n_val=4, n_profiles=6)
    train(data, tmp_path / "p", TrainConfig(recipe="adaptive", closed_loop=cl, **SMALL), progress=False)
    summ = json.loads((tmp_path / "p" / "closed_loop.json").read_text())
    assert summ["n_val_profiles"] == 1 and summ["n_train_profiles"] == 5
    p = training_profiles(3, 0)
    assert all(not s.is_step and len(s.load_profile) == 3 and s.duration_s == 1.5 for s in p)
    assert p == training_profiles(3, 0) and p != training_profiles(3, 1)


def test_profile_references_are_the_fixed_gains_or_the_ga_oracle() -> None:
    from agents.closed_loop import ClosedLoopConfig, profile_references, training_profiles
    from agents.fixed import FixedController

    p = training_profiles(4, 3)
    fixed = profile_references(p, "paper", "fixed", 0)
    assert fixed.tolist() == [r.objective for r in evaluate([("f", FixedController())], p)]
    oracle = profile_references(p, "paper", "oracle", 0)
    assert np.array_equal(oracle, profile_references(p, "paper", "oracle", 0))  # seeded
    # the GA's constant gains for the whole profile beat the documented fixed gains (J about 10x lower on
    # these profiles): the reference the worst-10 % term needs to see where profiles stand
    assert np.all(oracle <= fixed) and np.exp(np.mean(np.log(oracle / fixed))) < 0.5
    with pytest.raises(ValueError, match=r"profile_reference = 'ga': must be one of \('fixed', 'oracle'\)"):
        ClosedLoopConfig(profile_reference="ga")


def test_operating_profiles_move_the_set_point_by_at_most_the_change() -> None:
    from agents.closed_loop import ClosedLoopConfig, training_profiles

    for p in training_profiles(200, 4, segments=5, change_rpm=600.0):
        sp = np.array([v for _, v in p.setpoint_profile])
        assert np.all((sp >= 0.0) & (sp <= 3000.0))
        # a reflection at the range's edge only shortens a move
        assert np.all(np.abs(np.diff(sp)) <= 600.0 + 1e-9)
    moves = np.concatenate([np.diff([v for _, v in p.setpoint_profile]) for p in training_profiles(200, 4)])
    assert np.abs(moves).max() > 2000.0  # the default draws each set-point over the whole range
    with pytest.raises(ValueError, match=r"profile_change_rpm = -1.0: must be a number in \[0, 3000\]"):
        ClosedLoopConfig(profile_change_rpm=-1.0)


def test_closed_loop_weights_do_not_depend_on_the_workers(data: Path, tmp_path: Path) -> None:
    from agents.closed_loop import ClosedLoopConfig

    # the candidates of a generation are scored in worker processes: same fitness, same weights
    cl = ClosedLoopConfig(generations=2, batch=6, popsize=5, val_every=1, n_val=3, n_profiles=4)
    cfg = TrainConfig(recipe="adaptive", closed_loop=cl, **SMALL)
    train(data, tmp_path / "one", cfg, progress=False, workers=1)
    train(data, tmp_path / "two", cfg, progress=False, workers=2)
    train(data, tmp_path / "dask", cfg, progress=False, workers=2, backend="dask")  # a LocalCluster
    w1, _ = ck.load(tmp_path / "one")
    h1 = json.loads((tmp_path / "one" / "closed_loop.json").read_text())["history"]
    for other in ("two", "dask"):
        w2, _ = ck.load(tmp_path / other)
        assert all(np.array_equal(w1[k], w2[k]) for k in w1), other
        assert h1 == json.loads((tmp_path / other / "closed_loop.json").read_text())["history"]
    with pytest.raises(ValueError, match="--scheduler tcp://x:1: needs --backend dask"):
        train(data, tmp_path / "bad", cfg, progress=False, scheduler="tcp://x:1")
    with pytest.raises(ValueError, match="workers = 0"):
        train(data, tmp_path / "bad", cfg, progress=False, workers=0)
    # a forced start: CMA-ES starts from the fixed-PID head; the kept head is still the best on validation
    from dataclasses import replace

    train(data, tmp_path / "f", replace(cfg, closed_loop=replace(cl, start="fixed")), progress=False)
    summ = json.loads((tmp_path / "f" / "closed_loop.json").read_text())
    assert summ["start"] == "fixed"
    assert summ["val_geomean_ratio_before"] == summ["start_val_geomean_ratio"]["fixed"]
    assert summ["val_geomean_ratio_after"] == min(
        min(v for _, v in summ["history"]), *summ["start_val_geomean_ratio"].values()
    )
    with pytest.raises(ValueError, match="start"):
        train(data, tmp_path / "g", replace(cfg, closed_loop=replace(cl, start="nowhere")), progress=False)


def test_gain_bounds_hold_every_gain_the_scheduler_applies(data: Path, tmp_path: Path) -> None:
    from dcmotor_env.params import GainBounds
    from dcmotor_env.scenario import Scenario

    box = GainBounds((0.0, 0.0, 1e-3), (10.0, 10.0, 0.05))
    train(data, tmp_path / "b", TrainConfig(recipe="adaptive", gain_bounds=box, **SMALL), progress=False)
    ctrl = LSTMController.load(tmp_path / "b")
    am = ctrl.meta["target_space"]["action_map"]
    assert (am["low"], am["high"]) == ([0.0, 0.0, 1e-3], [10.0, 10.0, 0.05])
    runs = evaluate([("b", ctrl)], [*Scenario.heldout(8, 3), Scenario.trial(3)])
    g = np.concatenate([r.gains for r in runs])
    assert np.all(g >= np.array(box.low) - 1e-12) and np.all(g <= np.array(box.high) + 1e-12)
    with pytest.raises(ValueError, match="gain_bounds"):
        TrainConfig(recipe="paper", gain_bounds=box)


def test_a_skip_head_sees_the_inputs_and_trains_in_closed_loop(data: Path, tmp_path: Path) -> None:
    from agents.closed_loop import ClosedLoopConfig

    cl = ClosedLoopConfig(generations=2, batch=4, popsize=4, val_every=1, n_val=2, profile_share=0.0)
    cfg = TrainConfig(recipe="adaptive", head_skip=True, closed_loop=cl, **SMALL)
    train(data, tmp_path / "s", cfg, progress=False)
    ctrl = LSTMController.load(tmp_path / "s")
    w, _ = ck.load(tmp_path / "s")
    assert ctrl.model_config.skip and w["head.weight"].shape == (3, 4 + 6)
    # the inputs reach the gains directly: zero the hidden part of the head and the gains still move
    w["head.weight"][:, :4] = 0.0
    c = LSTMController(w, ctrl.meta)
    f = np.array([[10.0, 0.1, 5.0, 100.0, 90.0, 3.0], [-10.0, 0.5, -5.0, 50.0, 60.0, 10.0]])
    g = c.gains(f)
    assert not np.allclose(g[0], g[1])
    with pytest.raises(ValueError, match="head_skip"):
        TrainConfig(head_skip=1)  # type: ignore[arg-type]


def test_train_refuses_to_overwrite_a_finished_checkpoint(data: Path, tmp_path: Path) -> None:
    from experiments.cli import main

    train(data, tmp_path / "c", TrainConfig(**SMALL), progress=False)
    before = (tmp_path / "c" / "model.safetensors").read_bytes()
    with pytest.raises(ValueError, match="--force"):
        train(data, tmp_path / "c", TrainConfig(**SMALL), progress=False)
    argv = ["train", "--model", "lstm", "--data", str(data), "--out", str(tmp_path / "c"), "--epochs", "1"]
    assert main([*argv, "--no-progress"]) == 2
    assert (tmp_path / "c" / "model.safetensors").read_bytes() == before  # nothing lost
    train(data, tmp_path / "c", TrainConfig(**SMALL), progress=False, force=True)


def test_train_sb3_bad_settings_are_clear_errors(tmp_path: Path) -> None:
    from experiments.cli import main

    for extra in (["--n-eval", "0"], ["--seed", "-1"]):
        argv = ["train-sb3", "--algo", "ppo", "--timesteps", "10", "--out", str(tmp_path / "s"), *extra]
        assert main(argv) == 2
    assert not (tmp_path / "s" / "model.json").exists()


@pytest.mark.parametrize("kind", ["lstm", "ann"])
def test_constant_head_applies_exactly_the_given_gains(kind: str, data: Path, tmp_path: Path) -> None:
    """The closed-loop phase may start from a head that ignores the network (a stable constant PID)."""
    from agents.training import constant_head, controller

    out = tmp_path / kind
    train(data, out, TrainConfig(kind=kind, recipe="adaptive", **{**SMALL, "epochs": 1}), progress=False)
    weights, meta = ck.load(out)
    ctrl = controller(kind, weights, meta)
    g = (2.05, 10.0, 0.009)
    run = evaluate([("c", controller(kind, {**weights, **constant_head(ctrl, weights, g)}, meta))],
                   [__import__("dcmotor_env").Scenario.trial(3)], workers=1)[0]  # fmt: skip
    np.testing.assert_allclose(run.gains, np.tile(g, (len(run.gains), 1)), rtol=2e-3)


def test_rollout_inputs_are_what_the_controller_saw() -> None:
    # Regression: `rollout` (DAgger's data) once traced a hand-typed copy of the info keys, without the
    # measured speed and the current: the adaptive spec could not be rebuilt, and on a drive with an
    # encoder the speed input would have been the true speed instead of the measured one.
    from agents.learned import INFO_KEYS, feature_rows
    from agents.training import rollout
    from dcmotor_env import Scenario

    ctrl = LSTMController.load("agents/checkpoints/realistic/lstm", preset="realistic")
    scs = [Scenario.trial(1)]
    feats, obj = rollout(ctrl, scs, "realistic")
    runs = evaluate([("x", ctrl)], scs, "realistic", trace_keys=INFO_KEYS[ctrl.spec])
    want = feature_rows({k: runs[0].trace[k] for k in INFO_KEYS[ctrl.spec]}, ctrl.spec)
    np.testing.assert_array_equal(feats[0], want)
    assert obj[0] == runs[0].objective
    # the speed input is the encoder's reading, not the true speed
    true = evaluate([("x", ctrl)], scs, "realistic", trace_keys=("omega_rpm",))[0].trace["omega_rpm"]
    assert not np.array_equal(feats[0][:, 4], np.asarray(true) * np.pi / 30)


def test_log_ratios_are_clipped_both_ways() -> None:
    """A condition where J reaches 0 (a tiny step met within a substep) gave log(1e-300 / J_label), about
    -690, and one such validation condition made a geometric mean of 108 ratios 0.0008: the kept head
    was that exploit, not the best controller."""
    import math

    from agents.closed_loop import log_ratios

    lr = log_ratios(np.array([0.0, 2.0, 1e9]), np.array([6e-4, 1.0, 1.0]), math.log(1000.0))
    np.testing.assert_allclose(lr, [-math.log(1000.0), math.log(2.0), math.log(1000.0)])


def test_gain_box_flags_bad_input_is_one_line_and_exit_2(data: Path, tmp_path: Path, capsys) -> None:
    from experiments.cli import main

    base = ["train", "--model", "ann", "--data", str(data), "--out", str(tmp_path / "x"), "--no-progress"]
    for extra, msg in (
        (["--recipe", "adaptive", "--gain-high", "10,10,a"], "--gain-high '10,10,a'"),
        (["--recipe", "adaptive", "--gain-high", "10,10,-1"], "GainBounds.high[kd] = -1.0"),
        (["--recipe", "paper", "--gain-high", "10,10,0.05"], "gain_bounds"),
    ):
        assert main([*base, *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "x" / "model.safetensors").exists()


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        # each once accepted (red-team), to fail later or never
        ({"hidden": (-3,)}, r"hidden = \(-3,\): must be one or more layer sizes"),
        ({"hidden": ()}, r"hidden = \(\): must be"),
        ({"kind": "foo"}, r"kind = 'foo': must be one of \('lstm', 'ann'\)"),
        ({"seed": -1}, r"seed = -1: must be an int >= 0"),
        ({"dagger_rounds": -1}, r"dagger_rounds = -1: must be an int >= 0"),
        ({"epochs": 1.5}, r"epochs = 1.5: must be an int >= 1"),
        ({"test_fraction": 1.0}, r"test_fraction = 1.0: must be in \(0, 1\)"),
    ],
)
def test_bad_train_config_is_named(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        TrainConfig(**kw)
    from agents.closed_loop import ClosedLoopConfig

    # an unknown start is refused before training, not after the imitation phase
    with pytest.raises(ValueError, match=r"start = 'foo': must be one of"):
        TrainConfig(closed_loop=ClosedLoopConfig(start="foo"))


def test_settle_horizon_ramps_the_penalty_of_a_step_that_settles_late() -> None:
    import dataclasses

    from agents.closed_loop import settling_ramp, training_objectives, training_profiles
    from agents.fixed import FixedController
    from dcmotor_env.metrics import UNDEFINED_TERM_PENALTY, eq21
    from dcmotor_env.scenario import Scenario

    # a downward step to 17 rpm under a large load: the integral, wound down by the braking, recovers
    # the slower the smaller Ki, and with Ki 0 (P only, 0.37 rpm off, the band 0.34) it never settles.
    # In 1.5 s none of these settles, so eq. 21 gives each the penalty: flat in Ki
    sc = Scenario(omega0_rpm=708.0, setpoint_rpm=17.0, load_torque_nm=0.44, duration_s=1.5)
    ctrls = [FixedController((10.0, ki, 0.0083)) for ki in (0.0, 0.55, 1.5)]
    got, settle = [], []
    for c in ctrls:
        (r,) = evaluate([("c", c)], [sc])
        assert not np.isfinite(r.metrics["settling_time_s"]) and r.objective > UNDEFINED_TERM_PENALTY
        got.append(float(training_objectives(c, [r], [True], 6.0)[0]))
        # the closed form: the run on to 6 s settles at t_s; the settling term is the ramp at t_s,
        # the other three terms the 1.5-s run's own
        (long,) = evaluate([("c", c)], [dataclasses.replace(sc, duration_s=6.0)])
        t_s = long.metrics["settling_time_s"]
        settle.append(t_s)
        m = r.metrics
        want = eq21(
            m["rise_time_s"],
            settling_ramp(t_s, 1.5, 6.0),
            m["overshoot_pct"],
            m["steady_state_error_rpm"],
            np.ones(4),
            False,
        )
        assert got[-1] == pytest.approx(want, rel=1e-12)
        assert float(training_objectives(c, [r], [False], 6.0)[0]) == r.objective  # not shaped: eq. 21
    assert not np.isfinite(settle[0]) and 1.5 < settle[2] < settle[1] < 6.0
    # P only pays the whole penalty; a larger Ki settles sooner and costs less: a slope for CMA-ES
    assert (
        got[0] == pytest.approx(evaluate([("c", ctrls[0])], [sc])[0].objective) and got[0] > got[1] > got[2]
    )
    # the ramp is continuous at both ends
    assert settling_ramp(1.5, 1.5, 6.0) == 1.5 and settling_ramp(6.0, 1.5, 6.0) == UNDEFINED_TERM_PENALTY
    assert settling_ramp(float("inf"), 1.5, 6.0) == UNDEFINED_TERM_PENALTY
    # a settled step and a profile are eq. 21
    up = Scenario(omega0_rpm=0.0, setpoint_rpm=1000.0, load_torque_nm=0.1, duration_s=1.5)
    runs = evaluate([("g", FixedController())], [up, training_profiles(1, 0)[0]])
    assert np.isfinite(runs[0].metrics["settling_time_s"])
    assert training_objectives(FixedController(), runs, [True, True], 6.0).tolist() == [
        r.objective for r in runs
    ]


def test_closed_loop_extra_conditions_train_and_validate(data: Path, tmp_path: Path) -> None:
    from dataclasses import replace

    from agents.closed_loop import ClosedLoopConfig

    cl = ClosedLoopConfig(
        generations=2,
        batch=8,
        popsize=4,
        val_every=1,
        n_val=4,
        n_profiles=0,
        extra_data=str(data),
        extra_share=0.25,
        settle_horizon_s=3.0,
    )
    train(data, tmp_path / "x", TrainConfig(recipe="adaptive", closed_loop=cl, **SMALL), progress=False)
    summ = json.loads((tmp_path / "x" / "closed_loop.json").read_text())
    # 20 extra conditions: the first 16 train, the last 4 join validation; both recorded
    assert (summ["n_train_extra"], summ["n_val_extra"]) == (16, 4)
    assert summ["config"]["extra_share"] == 0.25 and summ["config"]["settle_horizon_s"] == 3.0
    assert (
        summ["extra_dataset"]["config_hash"]
        == json.loads((data / "manifest.json").read_text())["config_hash"]
    )
    # without them, the record is the one older checkpoints have
    assert "extra_data" not in ClosedLoopConfig().to_dict()
    with pytest.raises(
        ValueError, match=r"settle_horizon_s = 2.0: must be 0 \(off\) or a number of seconds in \[3, 60\]"
    ):
        ClosedLoopConfig(settle_horizon_s=2.0)
    with pytest.raises(ValueError, match=r"extra_share = 0.1: must be 0 without extra_data and > 0 with it"):
        ClosedLoopConfig(extra_share=0.1)
    with pytest.raises(ValueError, match=r"extra_share = 0.7: with profile_share 0.35 it leaves no"):
        ClosedLoopConfig(extra_data=str(data), extra_share=0.7, profile_share=0.35)
    with pytest.raises(ValueError, match=r"--closed-loop-extra .*nowhere: not a `dcmotor label` folder"):
        train(
            data,
            tmp_path / "y",
            TrainConfig(
                recipe="adaptive", closed_loop=replace(cl, extra_data=str(tmp_path / "nowhere")), **SMALL
            ),
            progress=False,
        )
    assert not (tmp_path / "y").exists()  # refused before anything was written
    # labelled for another plant: refused before the imitation phase, not after its minutes
    other = tmp_path / "realistic"
    label.run(
        other,
        dataset.LabelConfig(n=3, seed=1, preset="realistic", ga=GAConfig(population=8, generations=2)),
        workers=1,
        progress=False,
    )
    with pytest.raises(ValueError, match=r"labelled for preset 'realistic', the training data for 'paper'"):
        train(
            data,
            tmp_path / "z",
            TrainConfig(recipe="adaptive", closed_loop=replace(cl, extra_data=str(other)), **SMALL),
            progress=False,
        )
    assert not (tmp_path / "z" / "checkpoint.json").exists()


def test_closed_loop_of_the_whole_network_moves_every_weight(data: Path, tmp_path: Path) -> None:
    from agents import checkpoint as ck
    from agents.closed_loop import ClosedLoopConfig, head_vector, trained_keys, with_head

    cl = ClosedLoopConfig(generations=2, batch=4, popsize=4, val_every=1, n_val=2, profile_share=0.0)
    base = TrainConfig(recipe="adaptive", kind="ann", closed_loop=cl, **SMALL)
    train(data, tmp_path / "head", base, progress=False)
    whole = dataclasses.replace(base, closed_loop=dataclasses.replace(cl, train="all"))
    train(data, tmp_path / "all", whole, progress=False)
    w_head, m_head = ck.load(tmp_path / "head")
    w_all, m_all = ck.load(tmp_path / "all")
    rec_all, rec_head = (m["results"]["closed_loop"] for m in (m_all, m_head))
    assert rec_all["config"]["train"] == "all" and "train" not in rec_head["config"]  # old records stay
    # CMA-ES searched every weight, against the output layer alone
    assert rec_all["searched"] == sum(v.size for v in w_all.values())
    assert rec_head["searched"] == w_head["head.weight"].size + w_head["head.bias"].size
    body = [k for k in w_all if not k.startswith("head.")]
    summ = json.loads((tmp_path / "all" / "closed_loop.json").read_text())
    if summ["val_geomean_ratio_after"] < min(summ["start_val_geomean_ratio"].values()):
        # a generation's mean was kept: the hidden layers moved too (the head phase leaves them alone)
        assert any(not np.array_equal(w_head[k], w_all[k]) for k in body)
    keys = trained_keys(w_all, "all")
    assert set(keys) == set(w_all) and keys[-2:] == ("head.weight", "head.bias")
    theta = head_vector(w_all, keys)
    assert theta.size == sum(v.size for v in w_all.values())
    back = with_head(w_all, theta, keys)
    assert all(np.array_equal(back[k], w_all[k]) for k in w_all)
    with pytest.raises(ValueError, match=r"ClosedLoopConfig\.train = 'body': must be one of"):
        ClosedLoopConfig(train="body")


def test_heldout_against_the_schedule_and_time_optimal_references(data: Path, tmp_path: Path) -> None:
    from experiments.cli import main

    argv = ["heldout", "--data", str(data), "--controllers", "fixed", "--n-fit", "4", "--out", str(tmp_path)]
    assert main([*argv, "--references", "schedule,time-optimal", "--workers", "1"]) == 0
    body = json.loads((tmp_path / "heldout.json").read_text())
    sched = body["references"]["schedule"]
    # the schedule search starts from the labels' gains and keeps them unless it does better
    assert sched["n_defined"] == body["controllers"]["ga-oracle"]["all"]["n"]
    assert sched["controllers"]["ga-oracle"]["all"]["geomean_ratio"] >= 1.0
    assert "## Against the schedule oracle" in (tmp_path / "heldout.md").read_text()
    assert "time-optimal" in body["references"]
