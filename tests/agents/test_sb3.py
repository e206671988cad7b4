from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from agents.sb3 import SB3Controller, SB3LoadError, write_metadata
from agents.sb3_vec import DCMotorSB3VecEnv
from dcmotor_env.evaluation import evaluate
from dcmotor_env.scenario import Scenario
from experiments.train_sb3 import train_sb3

pytest.importorskip("stable_baselines3")


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("ppo")
    train_sb3("ppo", 1200, d, seed=3, n_eval=2, eval_freq=600)
    return d


def test_smoke_training_writes_zip_metadata_and_logs(trained: Path) -> None:
    meta = json.loads((trained / "model.json").read_text())
    assert meta["algo"] == "ppo" and meta["env_kwargs"] == {"preset": "paper"} and meta["seed"] == 3
    assert meta["timesteps"] >= 1200 and len(meta["sha256"]) == 64
    assert list((trained / "tb").rglob("events.out.tfevents*"))
    monitor = list((trained / "monitor").glob("*.monitor.csv"))
    assert monitor and "objective" in monitor[0].read_text().splitlines()[1]


def test_save_load_gives_identical_deterministic_actions(trained: Path) -> None:
    a = SB3Controller.load(trained / "model.zip")
    b = SB3Controller.load(trained)
    obs = np.random.default_rng(0).uniform(-3, 3, (16, 5)).astype(np.float32)
    np.testing.assert_array_equal(a.act(obs, {}), b.act(obs, {}))
    run = evaluate([("ppo", a)], [__import__("dcmotor_env").Scenario.trial(1)])[0]
    assert np.isfinite(run.objective)


def test_same_seed_same_result(trained: Path, tmp_path: Path) -> None:
    again = train_sb3("ppo", 1200, tmp_path, seed=3, n_eval=2, eval_freq=600)
    first = json.loads((trained / "model.json").read_text())
    a, b = SB3Controller.load(trained), SB3Controller.load(tmp_path)
    obs = np.random.default_rng(1).uniform(-3, 3, (16, 5)).astype(np.float32)
    np.testing.assert_array_equal(a.act(obs, {}), b.act(obs, {}))
    assert again["eval"]["objective_median"] == first["eval"]["objective_median"]


def test_sha256_mismatch_or_missing_metadata_is_refused(trained: Path, tmp_path: Path) -> None:
    shutil.copy(trained / "model.zip", tmp_path / "model.zip")
    with pytest.raises(SB3LoadError, match="unverified"):
        SB3Controller.load(tmp_path / "model.zip")
    shutil.copy(trained / "model.json", tmp_path / "model.json")
    with (tmp_path / "model.zip").open("ab") as f:
        f.write(b"tampered")
    with pytest.raises(SB3LoadError, match="sha256"):
        SB3Controller.load(tmp_path / "model.zip")
    with pytest.raises(SB3LoadError, match="preset"):
        SB3Controller.load(trained, preset="realistic")


@pytest.mark.parametrize("algo", ["a2c", "td3", "sac"])
def test_other_algorithms_train_and_load(algo: str, tmp_path: Path) -> None:
    meta = train_sb3(algo, 300, tmp_path, seed=1, n_eval=1, eval_freq=300)
    assert meta["algo"] == algo and meta["timesteps"] >= 300
    ctrl = SB3Controller.load(tmp_path)
    assert ctrl.act(np.zeros(5, dtype=np.float32), {}).shape == (3,)


class _Payload:
    """Unpickling this object creates the file ``marker``: what a crafted SB3 zip would do."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (Path.touch, (self.marker,))


def _malicious_copy(trained: Path, out: Path, marker: Path, entry: str) -> Path:
    """A copy of the trained zip whose ``entry`` ('data' or 'policy.pth') unpickles ``_Payload``, with its
    sha256 written into a matching model.json (an attacker controls both files)."""
    import base64
    import pickle
    import zipfile

    from dcmotor_env.files import sha256_file

    out.mkdir()
    src = zipfile.ZipFile(trained / "model.zip")
    with zipfile.ZipFile(out / "model.zip", "w") as dst:
        for name in src.namelist():
            blob = src.read(name)
            if name == entry == "data":
                data = json.loads(blob)
                data["policy_class"] = {
                    ":serialized:": base64.b64encode(pickle.dumps(_Payload(marker))).decode()
                }
                blob = json.dumps(data).encode()
            elif name == entry:
                blob = pickle.dumps(_Payload(marker))
            dst.writestr(name, blob)
    meta = json.loads((trained / "model.json").read_text())
    meta["sha256"] = sha256_file(out / "model.zip")
    write_metadata(out / "model.json", meta)  # sealed again: the seal detects edits, it is no signature
    return out


def test_a_crafted_pickle_in_data_never_runs(trained: Path, tmp_path: Path) -> None:
    from stable_baselines3 import PPO

    marker = tmp_path / "pwned"
    bad = _malicious_copy(trained, tmp_path / "bad", marker, "data")
    ctrl = SB3Controller.load(bad)  # the serialized entries are never read: the load is safe
    assert not marker.exists()
    good = SB3Controller.load(trained)
    obs = np.random.default_rng(2).uniform(-3, 3, (8, 5)).astype(np.float32)
    np.testing.assert_array_equal(ctrl.act(obs, {}), good.act(obs, {}))
    # the zip is a real attack: SB3's own loader runs the payload (then fails on what it returned)
    with pytest.raises(TypeError):
        PPO.load(bad / "model.zip", device="cpu")
    assert marker.exists()


def test_a_crafted_pickle_in_the_weights_is_refused(trained: Path, tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    bad = _malicious_copy(trained, tmp_path / "bad", marker, "policy.pth")
    with pytest.raises(SB3LoadError, match=r"policy\.pth"):
        SB3Controller.load(bad)
    assert not marker.exists()


def test_metadata_and_zip_contents_are_validated(trained: Path, tmp_path: Path) -> None:
    shutil.copy(trained / "model.zip", tmp_path / "model.zip")
    meta = json.loads((trained / "model.json").read_text())
    for edit, match in (
        ({"algo": "dqn"}, "algo"),
        ({"env_kwargs": "paper"}, "env_kwargs"),
        ({"env_kwargs": {"preset": "nope"}}, "env_kwargs"),
    ):
        (tmp_path / "model.json").write_text(json.dumps({**meta, **edit}))
        with pytest.raises(SB3LoadError, match=match):
            SB3Controller.load(tmp_path)
    (tmp_path / "model.zip").write_bytes(b"not a zip")
    write_metadata(
        tmp_path / "model.json",
        {**meta, "sha256": __import__("dcmotor_env.files").files.sha256_file(tmp_path / "model.zip")},
    )
    with pytest.raises(SB3LoadError, match="not an SB3 model zip"):
        SB3Controller.load(tmp_path)


def test_eval_is_logged_at_its_step_and_rounding_is_stated(tmp_path: Path, capsys) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    meta = train_sb3("ppo", 1000, tmp_path, seed=0, n_eval=1, eval_freq=600, n_envs=2,
                     hyperparams={"n_steps": 150, "batch_size": 60})  # fmt: skip
    err = capsys.readouterr().err
    assert "whole rollouts of n_steps x n_envs = 300 steps: --timesteps 1000 runs 1200" in err
    assert meta["timesteps_requested"] == 1000 and meta["timesteps"] == 1200
    assert meta["hyperparameters"]["n_steps"] == 150 and "eval objective geomean" in err
    ea = EventAccumulator(str(next((tmp_path / "tb").iterdir())))
    ea.Reload()
    for tag, key in (("eval/objective_geomean", "history"), ("eval/objective_median", "history_median")):
        steps = [e.step for e in ea.Scalars(tag)]
        assert steps == [s for s, _ in meta["eval"][key]]  # not one evaluation late
    # the model kept is the one with the best geometric mean (the selection criterion)
    assert meta["eval"]["criterion"] == "objective_geomean"
    assert meta["eval"]["objective_geomean"] == min(
        j for _, j in meta["eval"]["history"] + [(0, meta["eval"]["final_objective_geomean"])]
    )


def test_hyperparams_are_checked_and_parsed() -> None:
    from experiments.sb3_config import parse_hyperparams
    from experiments.train_sb3 import check_hyperparams

    assert parse_hyperparams(["n_steps:150", "policy_kwargs:{\"net_arch\": [32]}", "ent_coef:auto"]) == {
        "n_steps": 150, "policy_kwargs": {"net_arch": [32]}, "ent_coef": "auto"}  # fmt: skip
    with pytest.raises(ValueError, match="--hyperparams n_stepz: not a PPO argument"):
        check_hyperparams("ppo", {"n_stepz": 1})
    with pytest.raises(ValueError, match="must be key:value"):
        parse_hyperparams(["n_steps"])


def test_progress_bar_works(tmp_path: Path) -> None:
    meta = train_sb3("a2c", 40, tmp_path, seed=0, n_eval=1, eval_freq=40, progress=True,
                     hyperparams={"n_steps": 10})  # fmt: skip
    assert meta["timesteps"] == 40


def test_a_model_trained_with_another_action_map_acts_through_its_gains(tmp_path: Path) -> None:
    """A PPO trained on the residual map, benched in the default env: its actions are converted through
    the gains they mean (the same gains as in its own env)."""
    import gymnasium as gym

    from dcmotor_env.actions import ActionMap
    from dcmotor_env.controller import Task

    kw = {"action_map": "residual", "action_decades": [1, 1, 1]}
    meta = train_sb3("ppo", 300, tmp_path, seed=0, n_eval=1, eval_freq=300, n_envs=2,
                     hyperparams={"n_steps": 150, "batch_size": 60}, env_kwargs=kw)  # fmt: skip
    assert meta["env_kwargs"] == {"preset": "paper", **kw}
    ctrl = SB3Controller.load(tmp_path)
    own = gym.make("DCMotorPID-v0", **kw).unwrapped
    obs = np.random.default_rng(3).uniform(-3, 3, (6, 5)).astype(np.float32)
    raw, _ = ctrl.model.predict(obs, deterministic=True)
    ctrl.reset(0, Task(None, None, ActionMap(), (1.0, 1.0, 1.0, 1.0), ()))  # type: ignore[arg-type]
    np.testing.assert_allclose(ActionMap().to_gains(ctrl.act(obs, {})), own.action_to_gains(raw), rtol=1e-5)
    with pytest.raises(ValueError, match="--env-kwargs preset"):
        train_sb3("ppo", 300, tmp_path / "x", env_kwargs={"preset": "paper"})


def test_recurrent_ppo_trains_loads_and_keeps_its_lstm_state(tmp_path: Path) -> None:
    """RecurrentPPO (sb3-contrib): trained, loaded without unpickling, benched by name; its LSTM state
    carries over the steps of an episode and is cleared at the next reset."""
    meta = train_sb3("recurrentppo", 300, tmp_path, seed=0, n_eval=1, eval_freq=300, n_envs=2,
                     hyperparams={"n_steps": 150, "batch_size": 60, "n_epochs": 1})  # fmt: skip
    assert meta["algo"] == "recurrentppo"
    ctrl = SB3Controller.load(tmp_path, algo="recurrentppo")
    obs = np.zeros((3, 5), dtype=np.float32)
    ctrl.reset(0)
    first = [ctrl.act(obs, {}) for _ in range(3)]
    ctrl.reset(0)
    again = [ctrl.act(obs, {}) for _ in range(3)]
    np.testing.assert_array_equal(np.array(first), np.array(again))
    assert not np.array_equal(first[0], first[2])  # the state moved on between steps
    runs = evaluate([("rppo", ctrl)], [__import__("dcmotor_env").Scenario.trial(1)])
    assert np.isfinite(runs[0].objective)
    from agents.registry import ControllerSpec

    assert ControllerSpec.parse(f"recurrentppo={tmp_path}").name == "recurrentppo"


class _Zero:
    """A policy whose action is always 0: around a residual base, that base's own gains."""

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        o = np.asarray(obs)
        return np.zeros((*o.shape[:-1], 3), dtype=np.float32), None


RESIDUAL = {"action_map": "residual", "action_decades": [1, 1, 1], "reward_j_scale": 1e-3}


@pytest.mark.parametrize("bounds", [None, [[0.0, 0.0, 1e-3], [10.0, 10.0, 0.05]]])
def test_a_residual_policy_at_zero_is_its_base_in_training_and_in_the_benchmark(bounds) -> None:
    """Residual learning around the gain table: the action 0 means the table's gains, both where the
    policy trains (the batched VecEnv, across staggered auto-resets that restart single envs) and where
    it is benched (SB3Controller in the harness's default env); with the env's default box both give the
    gain table's own objective, and with another box (the training env's map differs from the
    benchmark's) training and benchmark still agree."""
    from agents.gain_table import GainTableController
    from agents.sb3 import load_base

    # different durations: the envs end and auto-reset at different steps
    scen = [Scenario(s.omega0_rpm, s.setpoint_rpm, s.load_torque_nm, d)
            for s, d in zip(Scenario.heldout(4, 31), (0.3, 0.5, 0.8, 1.5), strict=True)]  # fmt: skip
    # a mid-run set-point change exercises the table of set-point changes too
    scen.append(Scenario(600.0, ((0.0, 1800.0), (0.6, 900.0)), 0.3, 1.2))
    kw = {**RESIDUAL, **({} if bounds is None else {"gain_bounds": bounds})}
    venv = DCMotorSB3VecEnv(len(scen), residual_base="gain-table", **kw)
    ctrl = SB3Controller(_Zero(), {}, action_map=venv.policy_map, base=load_base("gain-table", "paper"))

    def bench(sc):
        return [r.objective for r in evaluate([("r", ctrl)], sc)]

    if bounds is None:
        table = [r.objective for r in evaluate([("t", GainTableController.load())], scen)]
        np.testing.assert_allclose(bench(scen), table, rtol=1e-6)
    venv.set_options([s.to_dict() for s in scen])
    venv.reset()
    episodes: list[list] = [[s] for s in scen]  # per env: scenario, objective, scenario, objective, ...
    zero = np.zeros((len(scen), 3), dtype=np.float32)
    for _ in range(400):
        _, _, dones, infos = venv.step(zero)
        for i in np.flatnonzero(dones):
            episodes[i] += [infos[i]["objective"], venv.venv.scenarios[i]]
    got = [j for e in episodes for j in e[1::2]]
    ran = [s for e in episodes for s in e[0:-1:2]]
    assert len(ran) >= 2 * len(scen) and len({round(s.duration_s, 2) for s in ran}) > 2
    np.testing.assert_allclose(got, bench(ran), rtol=1e-6)


def test_residual_base_is_recorded_checked_and_refused_where_it_cannot_work(tmp_path: Path) -> None:
    from experiments.cli import main

    meta = train_sb3("ppo", 300, tmp_path, seed=0, n_eval=2, eval_freq=300, n_envs=2,
                     hyperparams={"n_steps": 150, "batch_size": 60}, env_kwargs=RESIDUAL,
                     residual_base="gain-table")  # fmt: skip
    assert meta["residual_base"]["controller"] == "gain-table"
    ctrl = SB3Controller.load(tmp_path)
    assert ctrl.base is not None
    j = [r.objective for r in evaluate([("p", ctrl)], [Scenario.trial(1)])]
    assert j[0] < 1.0  # a stable controller on Trial 1
    good = (tmp_path / "model.json").read_text()
    for bad, match in (
        ("0" * 64, "trained around"),  # a policy trained around another table
        (5, "64 hex digits"),
        (None, "64 hex digits"),
    ):
        m = json.loads(good)
        m["residual_base"]["sha256"] = bad
        write_metadata(tmp_path / "model.json", m)  # sealed: the loader's own checks refuse it
        with pytest.raises(SB3LoadError, match=match):
            SB3Controller.load(tmp_path)
    # one rule (agents.sb3.residual_problem) for the loader, the vector env and training
    g = json.loads(good)
    for key, value, match in (
        ("env_kwargs", {**g["env_kwargs"], "action_map": "log"}, "needs the residual action map"),
        ("residual_base", {**g["residual_base"], "controller": "fixed"}, "must be one of"),
    ):
        m = json.loads(good)
        m[key] = value
        write_metadata(tmp_path / "model.json", m)
        with pytest.raises(SB3LoadError, match=match):
            SB3Controller.load(tmp_path)
    with pytest.raises(ValueError, match=r"needs the residual action map .* not 'log'"):
        DCMotorSB3VecEnv(2, residual_base="gain-table")
    with pytest.raises(ValueError, match="must be one of"):
        DCMotorSB3VecEnv(2, residual_base="fixed", action_map="residual")
    (tmp_path / "model.json").write_text(good)
    # the table at --residual-base-table is recorded by path, and the model loads beside it
    other = tmp_path / "table"
    shutil.copytree(Path(__file__).resolve().parents[2] / "agents" / "checkpoints" / "gain-table", other)
    meta = train_sb3("ppo", 300, tmp_path / "p", seed=0, n_eval=1, eval_freq=300, n_envs=2,
                     hyperparams={"n_steps": 150, "batch_size": 60}, env_kwargs=RESIDUAL,
                     residual_base="gain-table", residual_base_path=other)  # fmt: skip
    assert meta["residual_base"]["path"] == str(other.resolve())
    assert SB3Controller.load(tmp_path / "p").base.path == other / "table.json"  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="action_map:residual"):
        train_sb3("ppo", 300, tmp_path / "x", residual_base="gain-table")
    assert (
        main(["train-sb3", "--algo", "ppo", "--out", str(tmp_path / "y"), "--residual-base", "gain-table"])
        == 2
    )
