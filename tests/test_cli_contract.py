"""The CLI's error contract: bad input is one line on stderr naming the argument, the value and the rule,
exit status 2, and nothing already on disk is lost; an internal error keeps its traceback. One test per
reproducer that once gave a traceback (issue: hardening)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agents.ga import GAConfig
from experiments import label
from experiments.cli import main


class BadInit:
    def __init__(self) -> None:
        raise RuntimeError("cannot open the drive")


class BadAct:
    def reset(self, seed=None, task=None) -> None:
        return None

    def act(self, obs, info):
        raise KeyError("gains")


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("data")
    cfg = label.LabelConfig(n=6, seed=3, shard_size=3, ga=GAConfig(population=8, generations=2, polish=0))
    label.run(d, cfg, workers=1, progress=False)
    return d


def one_line_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    assert err.startswith(f"dcmotor {argv[0]}: "), err
    for n in needles:
        assert n in err, err
    return err


def test_out_naming_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str], data: Path) -> None:
    f = tmp_path / "afile"
    f.write_text("keep me")
    for argv in (
        ["label", "--n", "3", "--seed", "0", "--out", str(f), "--no-progress"],
        ["train", "--model", "lstm", "--data", str(data), "--out", str(f), "--no-progress"],
        ["train-sb3", "--algo", "ppo", "--timesteps", "10", "--out", str(f)],
        ["bench", "--controllers", "fixed", "--scenarios", "trials", "--out", str(f), "--no-progress"],
        ["reproduce", "--out", str(f), "--no-progress"],
        ["gain-table", "--out", str(f)],
    ):
        one_line_exit_2(argv, capsys, f"--out {f}", "a file is in the way")
    assert f.read_text() == "keep me"


def test_unreachable_scheduler(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["label", "--n", "3", "--seed", "0", "--out", str(tmp_path / "d"), "--backend", "dask"]
    one_line_exit_2([*argv, "--scheduler", "no such::", "--no-progress"], capsys, "--scheduler no such::")


def test_train_on_too_few_conditions(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "d2"
    label.run(
        d,
        label.LabelConfig(n=2, seed=0, ga=GAConfig(population=8, generations=2, polish=0)),
        workers=1,
        progress=False,
    )
    argv = ["train", "--model", "lstm", "--data", str(d), "--out", str(tmp_path / "t"), "--no-progress"]
    one_line_exit_2(argv, capsys, f"--data {d}: 2 conditions", "at least 3")


def test_train_on_nan_features(tmp_path: Path, capsys: pytest.CaptureFixture[str], data: Path) -> None:
    import shutil

    d = tmp_path / "d"
    shutil.copytree(data, d)
    shard = label.shard_path(d, 1)
    with np.load(shard) as z:
        arrays = {k: z[k] for k in z.files if k != "config_hash"}
        h = str(z["config_hash"])
    arrays["features"][0, 3, 2] = np.nan
    label.write_shard(shard, arrays, h)
    argv = ["train", "--model", "lstm", "--data", str(d), "--out", str(tmp_path / "t"), "--no-progress"]
    one_line_exit_2(argv, capsys, "shard-000001.npz: features of condition 3 is not finite")


def trained(data: Path, out: Path, epochs: int, capsys: pytest.CaptureFixture[str]) -> list[str]:
    """A small LSTM trained into ``out`` through the CLI; returns the argv that made it."""
    argv = ["train", "--model", "lstm", "--data", str(data), "--out", str(out), "--hidden", "4"]
    argv += ["--epochs", str(epochs), "--no-progress"]
    assert main(argv) == 0
    capsys.readouterr()
    return argv


def test_resume_truncated_or_other_settings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], data: Path
) -> None:
    out = tmp_path / "t"
    argv = trained(data, out, 2, capsys)
    (out / "results.json").unlink()  # as if killed after the last epoch
    state = out / "resume.pt"
    blob = state.read_bytes()
    one_line_exit_2(
        [*argv, "--resume", "--epochs", "3", "--lr", "0.01"], capsys, "epochs: 2 in the folder, 3 now"
    )
    state.write_bytes(blob[: len(blob) // 2])
    one_line_exit_2([*argv, "--resume"], capsys, f"{state}: unreadable", "delete it to start over")
    assert state.read_bytes() == blob[: len(blob) // 2]  # nothing deleted for the user


def test_train_refuses_to_overwrite_a_finished_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], data: Path
) -> None:
    out = tmp_path / "t"
    argv = trained(data, out, 1, capsys)
    before = (out / "model.safetensors").read_bytes()
    one_line_exit_2(argv, capsys, "--force")
    assert (out / "model.safetensors").read_bytes() == before


@pytest.mark.parametrize(
    ("extra", "needle"), [(["--n-eval", "0"], "--n-eval 0"), (["--seed", "-1"], "--seed -1")]
)
def test_train_sb3_bad_numbers(tmp_path: Path, capsys: pytest.CaptureFixture[str], extra, needle) -> None:
    argv = ["train-sb3", "--algo", "ppo", "--timesteps", "10", "--out", str(tmp_path / "s"), *extra]
    one_line_exit_2(argv, capsys, needle, "must be an int >=")
    assert not (tmp_path / "s" / "model.json").exists()


@pytest.mark.parametrize(("cls", "needle"), [("BadInit", "cannot open the drive"), ("BadAct", "gains")])
def test_user_controller_that_raises(tmp_path: Path, capsys: pytest.CaptureFixture[str], cls, needle) -> None:
    argv = ["bench", "--controllers", f"tests.test_cli_contract:{cls}", "--scenarios", "trials"]
    one_line_exit_2([*argv, "--out", str(tmp_path), "--workers", "1", "--no-progress"], capsys, cls, needle)


@pytest.mark.parametrize("content", ["42", "[]", '{"omega0_rpm": "fast"}', "{not json"])
def test_scenario_file_that_is_not_scenarios(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str
) -> None:
    f = tmp_path / "s.json"
    f.write_text(content)
    argv = ["bench", "--controllers", "fixed", "--scenarios", str(f), "--out", str(tmp_path / "o")]
    one_line_exit_2([*argv, "--no-progress"], capsys, "s.json")


def test_an_internal_error_keeps_its_traceback(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import experiments.bench as bench

    def broken(*a, **k):
        raise ZeroDivisionError("a bug, not bad input")

    monkeypatch.setattr(bench, "run", broken)
    with pytest.raises(ZeroDivisionError):
        main(
            [
                "bench",
                "--controllers",
                "fixed",
                "--scenarios",
                "trials",
                "--out",
                str(tmp_path),
                "--no-progress",
            ]
        )


def test_api_reproducers_raise_value_errors_naming_the_field() -> None:
    from gymnasium.error import ResetNeeded

    from dcmotor_env import Scenario, simulate
    from dcmotor_env.vector import DCMotorPIDVectorEnv

    venv = DCMotorPIDVectorEnv(num_envs=2)
    with pytest.raises(ResetNeeded):
        venv.step(np.zeros((2, 3), dtype=np.float32))
    venv.reset(seed=0)
    venv.reset(options={"reset_mask": np.zeros(2, dtype=bool)})  # a no-op, not ZeroDivisionError
    with pytest.raises(ValueError, match="motor_params"):
        simulate(Scenario.trial(1), (2.05, 10.0, 0.009), motor_params=["x"])
    sc = Scenario(np.float32(500.0), np.float32(1500.0), np.float32(0.2))
    assert sc.setpoint_rpm == 1500.0
    assert json.dumps(sc.to_dict())


def test_label_bad_low_setpoint_range(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["label", "--n", "3", "--seed", "0", "--out", str(tmp_path / "d"), "--no-progress"]
    share = ["--low-setpoint-share", "0.1"]
    one_line_exit_2([*argv, *share, "--low-setpoint-range", "a,b"], capsys, "--low-setpoint-range 'a,b'")
    one_line_exit_2([*argv, *share, "--low-setpoint-range", ""], capsys, "--low-setpoint-range ''")
    one_line_exit_2([*argv, "--low-setpoint-share", "2"], capsys, "low_setpoint_share = 2.0")
    # a range without a share would silently label the paper's range
    one_line_exit_2([*argv, "--low-setpoint-range", "0,20"], capsys, "needs --low-setpoint-share > 0")
    assert not (tmp_path / "d").exists()
