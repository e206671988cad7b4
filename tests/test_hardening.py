"""Issue #33: wrong answers with exit 0, tracebacks and friction that a second hardening round found.
Each test names its item; each failed on a34cca7."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

import dcmotor_env
from agents import checkpoint as ck
from agents.dataset import DatasetError, LabelConfig, check_shard, condition
from agents.lstm import LSTMController
from agents.models import ModelConfig
from agents.training import TrainConfig, TrainingDiverged
from dcmotor_env.env import ActionClipWarning, check_action
from experiments.cli import main
from experiments.heldout import training_overlap

SHIPPED_LSTM = Path("agents/checkpoints/lstm")


def _copy(tmp_path: Path, src: Path = SHIPPED_LSTM) -> Path:
    d = tmp_path / src.name
    shutil.copytree(src, d)
    return d


def _meta(d: Path) -> dict:
    return json.loads((d / ck.META).read_text())


def _write(d: Path, meta: dict) -> None:
    (d / ck.META).write_text(json.dumps(meta))


# 2. a field deleted with its hash, weights of the wrong shape, guard re-saving a broken checkpoint


@pytest.mark.parametrize("field", ["model.head", "target_space.guard"])
def test_2_a_field_deleted_with_its_hash_entries_is_refused(tmp_path: Path, field: str) -> None:
    d = _copy(tmp_path)
    meta = _meta(d)
    top, key = field.split(".")
    del meta[top][key]
    meta["fields_sha256"] = {p: h for p, h in meta["fields_sha256"].items() if not p.startswith(field)}
    _write(d, meta)
    with pytest.raises(ck.CheckpointError, match="removed together with its fields_sha256 entry"):
        LSTMController.load(d)


def test_2_model_config_requires_every_field() -> None:
    full = {"kind": "lstm", "n_features": 3, "hidden": [4], "n_out": 3, "head": "action", "skip": False}
    assert ModelConfig.from_dict(full).head == "action"
    with pytest.raises(ValueError, match=r"missing key\(s\) \['head'\]"):  # was: a softplus head
        ModelConfig.from_dict({k: v for k, v in full.items() if k != "head"})


def _reshaped_weights(d: Path) -> None:
    """Replace the head's weight by one of shape (3, 1), which numpy broadcasts, and re-record its sha256
    (not a hashed field: anyone can recompute it)."""
    w = load_file(str(d / ck.WEIGHTS))
    w["head.weight"] = w["head.weight"][:, :1].copy()
    save_file(w, str(d / ck.WEIGHTS))
    meta = _meta(d)
    meta["weights_sha256"] = ck.hashlib.sha256((d / ck.WEIGHTS).read_bytes()).hexdigest()
    _write(d, meta)


def test_2_weights_of_the_wrong_shape_are_refused(tmp_path: Path) -> None:
    d = _copy(tmp_path)
    _reshaped_weights(d)
    with pytest.raises(
        ck.CheckpointError, match=r"tensor head.weight has shape \(3, 1\), .* needs \(3, 32\)"
    ):
        LSTMController.load(d)


def test_2_guard_refuses_to_re_save_an_invalid_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = _copy(tmp_path)
    _reshaped_weights(d)
    out = tmp_path / "guarded"
    assert main(["guard", "--checkpoint", str(d), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "head.weight" in err
    assert not (out / ck.META).exists()


def test_2_format_2_checkpoints_are_refused_with_the_upgrade_command(tmp_path: Path) -> None:
    d = _copy(tmp_path)
    meta = _meta(d)
    meta["format"] = "dcmotor-pid-checkpoint/2"
    _write(d, meta)
    with pytest.raises(ck.CheckpointError, match=r"python -m agents\.checkpoint"):
        LSTMController.load(d)


# 3. the held-out overlap check works without the training dataset


def _conditions(seed: int, n: int) -> SimpleNamespace:
    """What ``training_overlap`` reads of a dataset of ``n`` conditions labelled with ``seed``."""
    rows = [condition(seed, i)[0] for i in range(n)]
    return SimpleNamespace(
        conditions=np.array([[s.omega0_rpm, s.setpoint_rpm, s.load_torque_nm] for s in rows])
    )


def test_3_the_overlap_check_needs_no_dataset() -> None:
    """`dcmotor label --n 20 --seed 0` draws the first 20 conditions of the shipped LSTM's dataset (the
    conditions depend on the seed and index only): most are its training conditions, and its dataset is
    not shipped. It said 0 (a note) before; now the checkpoint's own record tells."""
    meta = LSTMController.load().meta
    rows = [condition(0, i)[0] for i in range(20)]
    ds = SimpleNamespace(
        conditions=np.array([[s.omega0_rpm, s.setpoint_rpm, s.load_torque_nm] for s in rows])
    )
    test = np.arange(20)
    k = training_overlap(meta, ds, test)  # type: ignore[arg-type]
    assert k is not None and 10 <= k <= 20  # 800 of the 1,000 conditions are its training split
    # another seed's conditions are not its training conditions
    rows = [condition(7, i)[0] for i in range(20)]
    other = SimpleNamespace(
        conditions=np.array([[s.omega0_rpm, s.setpoint_rpm, s.load_torque_nm] for s in rows])
    )
    assert training_overlap(meta, other, test) == 0  # type: ignore[arg-type]


@pytest.mark.parametrize("edit", [("split", "seed", 5), ("training_conditions", "sha256_16", [])])
def test_3_what_the_overlap_check_reads_cannot_be_edited(tmp_path: Path, edit: tuple) -> None:
    d = _copy(tmp_path)
    meta = _meta(d)
    meta[edit[0]][edit[1]] = edit[2]
    _write(d, meta)
    with pytest.raises(ck.CheckpointError, match=rf"field {edit[0]}\.{edit[1]}"):
        LSTMController.load(d)


# 5. complex actions


@pytest.mark.parametrize("action", [np.array([0.1 + 0.5j, 0.0, 0.0]), [0.1, 1j, 0.0], ["0.1", "0", "0"]])
def test_5_complex_or_text_actions_are_refused(action: object) -> None:
    env = gym.make("DCMotorPID-v0")
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # not numpy's ComplexWarning: a ValueError
        with pytest.raises(ValueError, match="must be real numbers"):
            env.step(action)
    venv = dcmotor_env.DCMotorPIDVectorEnv(2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="must be real numbers"):
        venv.step(np.array([action, [0.0, 0.0, 0.0]]))


# 7. OS errors, a closed pipe and a killed worker


@pytest.mark.parametrize(
    "exc",
    [
        PermissionError(13, "Permission denied", "/ro/results.json"),
        OSError(28, "No space left on device", "/full/results.json"),
    ],
)
def test_7_os_errors_are_one_line_and_exit_2(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path, exc: OSError
) -> None:
    import experiments.cli

    def fail(*a: object, **k: object) -> None:  # where bench writes its results
        raise exc

    monkeypatch.setattr(experiments.cli, "cmd_bench", fail)
    argv = ["bench", "--scenarios", "trials", "--controllers", "fixed", "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"dcmotor bench: {exc.filename}: {exc.strerror}"


def test_7_a_killed_worker_is_one_line_and_exit_2(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    from joblib.externals.loky.process_executor import TerminatedWorkerError

    import experiments.cli

    def die(*a: object, **k: object) -> None:
        raise TerminatedWorkerError("A worker process managed by the executor was unexpectedly terminated.")

    monkeypatch.setattr(experiments.cli, "cmd_label", die)
    assert main(["label", "--n", "3", "--seed", "0", "--out", str(tmp_path / "d"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "a worker process died" in err and "rerun the same command" in err


def test_7_a_closed_pipe_is_quiet() -> None:
    """`dcmotor ... | head -1`: the reader closes the pipe; no BrokenPipeError traceback."""
    code = (
        "import experiments.cli as c\n"
        "def many(a):\n"
        "    for i in range(200000): print('line', i)\n"
        "    return 0\n"
        "c.cmd_gain_table = many\n"
        "raise SystemExit(c.main(['gain-table', '--out', 'unused']))\n"
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert p.stdout is not None and p.stdout.readline().startswith(b"line 0")
    p.stdout.close()
    _, err = p.communicate(timeout=60)
    assert p.returncode == 141 and b"Traceback" not in err and b"BrokenPipe" not in err, err


# 8. limits checked before any work; strict files


def test_8_huge_settings_are_refused_at_once() -> None:
    with pytest.raises(ValueError, match=r"TrainConfig.lr = 1e\+300: must be in \(0, 1\]"):
        TrainConfig(lr=1e300)
    with pytest.raises(ValueError, match=r"TrainConfig.hidden = \(100000000,\): must be at most"):
        TrainConfig(hidden=(100_000_000,))
    with pytest.raises(
        ValueError, match=r"LabelConfig.n = 100000000000000: must be an int in \[1, 1000000\]"
    ):
        LabelConfig(n=10**14, seed=0)


@pytest.mark.parametrize(
    "argv",
    [
        ["label", "--n", "3", "--seed", "0", "--out", "", "--no-progress"],
        ["train", "--model", "lstm", "--data", "nowhere", "--out", " "],
        ["bench", "--scenarios", "trials", "--controllers", "fixed", "--out", ""],
    ],
)
def test_8_a_blank_out_is_refused_and_writes_nothing(
    argv: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)  # Path("") is the current folder: the dataset went there
    assert main(argv) == 2
    assert "must name a folder" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_8_shards_with_no_decisions_or_absurd_features_are_refused() -> None:
    from agents.dataset import METRIC_NAMES

    def shard(t: int, value: float = 1.0) -> dict[str, np.ndarray]:
        n = 2
        return {
            "index": np.arange(n),
            "omega0_rpm": np.zeros(n),
            "setpoint_rpm": np.full(n, 1000.0),
            "load_torque_nm": np.zeros(n),
            "gains": np.ones((n, 3)),
            "objective": np.ones(n),
            "ga_objective": np.ones(n),
            "ga_evaluations": np.ones(n),
            "diverged": np.zeros(n),
            "metrics": np.zeros((n, len(METRIC_NAMES))),
            "features": np.full((n, t, 3), value),
            "ga_history": np.zeros((n, 2)),
        }

    check_shard(Path("s.npz"), shard(3))
    with pytest.raises(DatasetError, match=r"must hold T >= 1 decisions"):
        check_shard(Path("s.npz"), shard(0))
    with pytest.raises(DatasetError, match=r"feature error_rad_s = 1e\+300 .* must be at most"):
        check_shard(Path("s.npz"), shard(3, 1e300))


def test_8_checkpoint_metadata_is_strict_json(tmp_path: Path) -> None:
    d = _copy(tmp_path)
    w, meta = ck.load(d)
    with pytest.raises(ValueError, match="not JSON compliant"):
        ck.save(
            tmp_path / "x", w, {**meta, "normalization": {**meta["normalization"], "std": [float("inf")]}}
        )
    assert not (tmp_path / "x" / ck.META).exists()


def test_8_a_diverging_learning_rate_stops_with_a_named_error(tmp_path: Path) -> None:
    """lr 1 on the paper recipe: the loss overflows within an epoch; torch's own error was a traceback."""
    import torch

    from agents import training

    class Boom:
        def item(self) -> float:
            return float("inf")

    p = SimpleNamespace(
        cfg=TrainConfig(epochs=1, lr=1.0),
        model=torch.nn.Linear(1, 1),
        opt=None,
        gen=torch.Generator().manual_seed(0),
        fit_idx=np.arange(4),
        val_idx=np.arange(1),
        ds=SimpleNamespace(scenarios=lambda idx: []),
        loss_of=lambda idx: Boom(),
    )
    p.opt = SimpleNamespace(zero_grad=lambda: None)
    with pytest.raises(
        TrainingDiverged, match=r"training diverged at epoch 0: the loss is inf .* lower --lr"
    ):
        training.imitation(p)  # type: ignore[arg-type]


# 12. gains passed as an action


def test_12_gains_passed_as_an_action_warn() -> None:
    with pytest.warns(ActionClipWarning, match=r"actions are not gains"):
        check_action(np.array([2.05, 10.0, 0.009]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_action(np.array([1.2, -1.3, 0.0]))  # a Gaussian policy's action a little past the box


def test_12_a_controller_whose_act_returns_gains_warns_in_the_harness() -> None:
    from dcmotor_env.evaluation import evaluate

    class ReturnsGains:
        def reset(self, seed: int | None = None) -> None:
            pass

        def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
            return np.array([2.05, 10.0, 0.009])

    with pytest.warns(ActionClipWarning):
        evaluate(
            [("mine", ReturnsGains())], [dcmotor_env.Scenario(0.0, 1000.0, 0.0, 0.05)], "paper", workers=1
        )


# 13. a tiny dataset


def test_13_a_tiny_dataset_warns(small_label: Path) -> None:
    from agents import training
    from agents.dataset import LabelDataset

    ds = LabelDataset.load(small_label)
    with pytest.warns(training.FewConditionsWarning, match=r"12 conditions leave \d+ to fit on"):
        training.prepare(TrainConfig(epochs=1, hidden=(4,)), ds, str(small_label))


def test_13_the_train_summary_warns_of_a_model_that_did_not_learn() -> None:
    from experiments.cli import train_summary

    res = {"val_loss": 2.9e13, "closed_loop": {"val_geomean_ratio_after": 999.99}, "train_seconds": 1}
    lines = train_summary(res, "out")
    warned = [ln for ln in lines if ln.startswith("warning:")]
    assert len(warned) == 2 and "2.9e+13" in warned[0] and "999.99" in warned[1]
    assert not [ln for ln in train_summary({"val_loss": 0.05}, "out") if ln.startswith("warning:")]


def test_13_cli_warnings_are_one_line(
    small_label: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["train", "--model", "ann", "--data", str(small_label), "--out", str(tmp_path / "m")]
    assert main([*argv, "--epochs", "1", "--hidden", "4", "--no-progress"]) == 0
    err = [ln for ln in capsys.readouterr().err.splitlines() if "FewConditions" in ln or "fit on" in ln]
    assert len(err) == 1 and err[0].startswith("dcmotor train: warning: --data"), err


# 10, 11. an RL newcomer's first page


def test_10_11_the_quick_start_shows_the_rl_settings_and_a_full_speed_sb3_script() -> None:
    readme = Path("README.md").read_text()
    quick = readme[readme.index("## Quick start") : readme.index("## Headline results")]
    for needed in (
        "torch.set_num_threads(1)",
        "DCMotorSB3VecEnv(16, env_kwargs=",
        '"action_map": "residual"',
        '"reward_j_scale": 1e-3',
        "random actions diverge",
    ):
        assert needed in quick, needed
    assert "Random actions" in dcmotor_env.DCMotorPIDEnv.__doc__  # type: ignore[operator]


# what a red-team of the fixes above found


def test_2_upgrade_refuses_a_later_checkpoint_whose_format_was_set_back(tmp_path: Path) -> None:
    """Setting ``format`` back to 1 after deleting the guard made `python -m agents.checkpoint` re-hash
    the edit as clean."""
    d = _copy(tmp_path)
    meta = _meta(d)
    del meta["target_space"]["guard"]
    meta["format"] = ck.OLD_FORMAT
    _write(d, meta)
    with pytest.raises(ck.CheckpointError, match="which that format never wrote"):
        ck.upgrade(d)
    assert _meta(d) == meta  # nothing re-saved


def test_2_phase_weights_must_be_one_float_network(tmp_path: Path) -> None:
    from agents.phase import PhaseScheduler

    src = Path("agents/checkpoints/realistic/phase")
    for name, edit in (
        ("stacked", lambda v: np.stack([v, 0.5 * v])),
        ("float16", lambda v: v.astype(np.float16)),
    ):
        d = _copy(tmp_path / name, src)
        w = {k: edit(v) for k, v in load_file(str(d / ck.WEIGHTS)).items()}
        save_file(w, str(d / ck.WEIGHTS))
        meta = _meta(d)
        meta["weights_sha256"] = ck.hashlib.sha256((d / ck.WEIGHTS).read_bytes()).hexdigest()
        _write(d, meta)
        with pytest.raises(ck.CheckpointError, match=r"stacked networks|must be float32 or float64"):
            PhaseScheduler.load(d)


def test_5_complex_values_in_object_arrays_and_through_a_residual_base_are_refused() -> None:
    from agents.sb3_vec import DCMotorSB3VecEnv

    obj = np.array([np.complex64(0.1 + 0.5j), 0.0, 0.0], dtype=object)
    with pytest.raises(ValueError, match="must be real numbers"):
        check_action(obj)
    rl = {"action_map": "residual", "action_decades": [1, 1, 1]}
    venv = DCMotorSB3VecEnv(2, residual_base="gain-table", env_kwargs=rl)
    venv.reset()
    with pytest.raises(ValueError, match="must be real numbers"):
        venv.step_async(np.array([[0.1 + 0.5j, 0, 0]] * 2))


def test_6_a_net_arch_of_many_layers_is_refused_before_building() -> None:
    from agents.sb3_zip import MAX_NET_LAYERS, SB3LoadError, policy_parameters

    with pytest.raises(SB3LoadError, match=rf"100000 layers; the limit is {MAX_NET_LAYERS}"):
        policy_parameters("ppo", {"net_arch": [1] * 100_000}, 5, 3)


def test_8_network_and_ga_sizes_and_seeds_are_bounded() -> None:
    from agents.ga import GAConfig

    with pytest.raises(ValueError, match=r"a network of up to 470,003,715 parameters; at most 10,000,000"):
        TrainConfig(hidden=(4096,) * 4)
    with pytest.raises(ValueError, match=r"TrainConfig.seed = .*: must be below 2\*\*63"):
        TrainConfig(seed=10**23)
    for name in ("population", "generations", "restarts"):
        with pytest.raises(ValueError, match=rf"GAConfig.{name} = 100000000000: must be at most"):
            GAConfig(**{name: 10**11})


def test_8_label_audit_is_bounded(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["label", "--n", "2", "--seed", "0", "--out", str(tmp_path / "d"), "--audit", str(10**14)]
    assert main([*argv, "--no-progress"]) == 2
    assert "audit = 100000000000000: must be at most 1000000" in capsys.readouterr().err
    assert not list((tmp_path / "d").glob("shards/*"))


@pytest.mark.parametrize(
    "argv",
    [
        ["reproduce"],
        ["gain-table", "--preset", "paper"],
        ["heldout", "--data", "DATA", "--controllers", "fixed"],
    ],
)
def test_4_every_command_that_writes_a_folder_locks_it(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str], small_label: Path
) -> None:
    from dcmotor_env.files import folder_lock

    out = tmp_path / "o"
    argv = [str(small_label) if a == "DATA" else a for a in argv]
    with folder_lock(out):
        assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "another dcmotor process is writing to it" in err
    assert sorted(p.name for p in out.iterdir()) == [".dcmotor.lock"]


def test_7_a_failing_background_thread_is_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """SB3's TensorBoard writer thread on a full disk printed a thread traceback."""
    import threading

    import experiments.cli

    def writer_fails(a: object) -> int:
        def boom() -> None:
            raise OSError(28, "No space left on device")

        t = threading.Thread(target=boom)
        t.start()
        t.join()
        return 0

    monkeypatch.setattr(experiments.cli, "cmd_gain_table", writer_fails)
    hook = threading.excepthook
    assert main(["gain-table", "--out", "unused"]) == 0
    err = capsys.readouterr().err.strip()
    assert (
        err == "dcmotor gain-table: warning: a background thread failed: [Errno 28] No space left on device"
    )
    assert threading.excepthook is hook  # restored after the command
