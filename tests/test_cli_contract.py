"""The CLI's error contract: bad input is one line on stderr naming the argument, the value and the rule,
exit status 2, and nothing already on disk is lost; an internal error keeps its traceback. One test per
reproducer that once gave a traceback (issue: hardening)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import dcmotor_env  # noqa: F401  # registers DCMotorPID-v0
from agents import dataset
from agents.ga import GAConfig
from dcmotor_env import Scenario
from dcmotor_env.params import GainBounds, MotorParams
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
    cfg = dataset.LabelConfig(n=6, seed=3, shard_size=3, ga=GAConfig(population=8, generations=2, polish=0))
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
    # without --backend dask it was ignored, and the run went to local processes
    one_line_exit_2([*argv[:-2], "--scheduler", "tcp://x:1", "--no-progress"], capsys, "needs --backend dask")


def test_train_on_too_few_conditions(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "d2"
    label.run(
        d,
        dataset.LabelConfig(n=2, seed=0, ga=GAConfig(population=8, generations=2, polish=0)),
        workers=1,
        progress=False,
    )
    argv = ["train", "--model", "lstm", "--data", str(d), "--out", str(tmp_path / "t"), "--no-progress"]
    one_line_exit_2(argv, capsys, f"--data {d}: 2 conditions", "at least 3")


def test_train_on_nan_features(tmp_path: Path, capsys: pytest.CaptureFixture[str], data: Path) -> None:
    import shutil

    d = tmp_path / "d"
    shutil.copytree(data, d)
    shard = dataset.shard_path(d, 1)
    with np.load(shard) as z:
        arrays = {k: z[k] for k in z.files if k != "config_hash"}
        h = str(z["config_hash"])
    arrays["features"][0, 3, 2] = np.nan
    dataset.write_shard(shard, arrays, h)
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
    import functools

    import experiments.bench as bench

    @functools.wraps(bench.run)  # the CLI reads the run options' defaults from its signature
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


@pytest.mark.parametrize(
    ("make", "match"),
    [
        # float("500") and iterating "000" once let strings through as numbers (red-team)
        (
            lambda: Scenario("500", 1000.0, 0.1),
            r"omega0_rpm = '500': must be a real",
        ),
        (lambda: Scenario(500.0, [["0", 1000.0]], 0.1), r"setpoint_rpm\[t\] = '0'"),
        (lambda: Scenario(500.0, 1000.0, 0.1, "1.5"), r"duration_s = '1.5'"),
        (lambda: GainBounds(low="000"), r"GainBounds.low = '000': must be 3 numbers"),
        (lambda: GainBounds(low=(0, 0, True)), r"GainBounds.low\[2\] = True: must be a real number"),
        (lambda: GainBounds(low="abc"), r"GainBounds.low = 'abc': must be 3 numbers"),
        (lambda: gym.make("DCMotorPID-v0", gain_bounds=(1, 2, 3)), r"gain_bounds = \(1, 2, 3\): must be a"),
        (lambda: gym.make("DCMotorPID-v0", action_decades="123"), r"decades = '123': must be 3 finite"),
        (lambda: MotorParams().scaled(j="x"), r"MotorParams.scaled.j = 'x': must be a real number"),
    ],
)
def test_numbers_given_as_strings_are_refused(make: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make()


def test_fixed_gains_outside_the_env_box_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from agents.fixed import FixedController
    from dcmotor_env.actions import ActionMap
    from dcmotor_env.controller import Task
    from dcmotor_env.params import get_preset

    # Kp = 100 was clipped to 10 by the action map and reported as 100 (red-team): J was Kp = 10's
    argv = ["bench", "--controllers", "fixed=100,2,0.01", "--scenarios", "trials"]
    one_line_exit_2([*argv, "--out", str(tmp_path / "b"), "--no-progress"], capsys, "Kp = 100", "[0, 10]")
    assert not (tmp_path / "b").exists()
    # a 3rd field that is no number stays with its spec, so the error shows it
    one_line_exit_2([*argv[:2], "fixed=1,2,nan", *argv[3:], "--out", str(tmp_path / "c")], capsys, "1,2,nan")
    wide = ActionMap(GainBounds(high=(100.0, 10.0, 10.0)))
    task = Task(None, get_preset("paper"), wide)
    FixedController((100.0, 2.0, 0.01)).reset(task=task)  # inside that env's box: fine
    with pytest.raises(ValueError, match=r"Ki = 20 is outside the env's gain bounds \[0, 10\]"):
        FixedController((1.0, 20.0, 0.01)).reset(task=task)


def test_user_class_arguments_label_as_given() -> None:
    from agents.registry import parse_specs

    # "=0.1" was read as a file name and labelled [0]: =0.1 and =0.2 then collided
    assert [s.label for s in parse_specs("m:C=0.1,m:C=0.2")] == ["m:C[0.1]", "m:C[0.2]"]


def test_out_and_numbers_are_checked_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], data: Path
) -> None:
    # each of these once failed after the work, or with a traceback (red-team)
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    held = ["heldout", "--data", str(data), "--controllers", "fixed", "--n-fit", "2"]
    one_line_exit_2([*held, "--out", str(afile)], capsys, "a file is in the way")
    one_line_exit_2(
        ["robustness", "--controllers", "fixed", "--out", str(afile)], capsys, "a file is in the way"
    )
    assert afile.read_text() == "keep me"
    one_line_exit_2([*held[:-1], "-5"], capsys, "--n-fit -5: must be an int >= 1")
    one_line_exit_2([*held, "--split-seed", "-1"], capsys, "--split-seed -1: must be an int >= 0")
    long = str(tmp_path / ("a" * 300))
    bench = ["bench", "--controllers", "fixed", "--no-progress"]
    one_line_exit_2([*bench, "--scenarios", "trials", "--out", long], capsys, "cannot create it")
    one_line_exit_2(
        [*bench, "--scenarios", long + ".json", "--out", str(tmp_path / "b")], capsys, "--scenarios"
    )
    lab = ["label", "--n", "2", "--seed", "0", "--out", str(tmp_path / "l"), "--no-progress"]
    one_line_exit_2([*lab, "--audit", "-1"], capsys, "audit = -1: must be an int >= 0")
    assert not (tmp_path / "l" / "labels.csv").exists()


def test_second_red_team_inputs_are_refused_in_one_line_and_lose_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], data: Path
) -> None:
    # each of these was a traceback, a silent overwrite or a silent misreading (second red-team)
    sb3 = tmp_path / "sb3"
    sb3.mkdir()
    (sb3 / "model.json").write_text('{"algo": "sac"}')
    argv = ["train-sb3", "--algo", "a2c", "--timesteps", "2", "--n-envs", "1", "--out", str(sb3)]
    one_line_exit_2(argv, capsys, "holds a finished model", "--force")  # it replaced the model
    assert (sb3 / "model.json").read_text() == '{"algo": "sac"}'
    scen = tmp_path / "o" / "results.json"
    scen.parent.mkdir()
    scen.write_text(json.dumps([Scenario(0.0, 100.0, 0.1, duration_s=0.1).to_dict()]))
    before = scen.read_text()
    bench = ["bench", "--controllers", "fixed", "--no-progress", "--workers", "1"]
    one_line_exit_2([*bench, "--scenarios", str(scen), "--out", str(scen.parent)], capsys, "copy it first")
    assert scen.read_text() == before  # the records overwrote the scenarios they came from
    one_line_exit_2([*bench, "--scenarios", "trials", "--out", ""], capsys, "must name a folder")
    for text, needle in (
        (
            '[{"omega0_rpm": 0, "setpoint_rpm": 100, "load_torque_nm": 0.1, "duration_s": 0.3,'
            ' "duration_s": 0.2}]',
            "'duration_s' appears twice",
        ),
        ('[{"omega0_rpm": NaN, "setpoint_rpm": 100, "load_torque_nm": 0.1}]', "NaN"),
        ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
        ('[{"omega0_rpm": 1e400, "setpoint_rpm": 100, "load_torque_nm": 0.1}]', "1e400 overflows a float"),
        (
            '[{"omega0_rpm": 0, "setpoint_rpm": 1e308, "load_torque_nm": 0.1}]',
            "entry 0: Scenario.setpoint_rpm",
        ),
        ('[{"omega0_rpm": 1' + "0" * 400 + ', "setpoint_rpm": 100, "load_torque_nm": 0.1}]', "omega0_rpm"),
    ):
        f = tmp_path / "s.json"
        f.write_text(text)
        one_line_exit_2([*bench, "--scenarios", str(f), "--out", str(tmp_path / "b")], capsys, needle)
    # a label folder whose manifest is not an object: resuming into it said AttributeError
    lab = tmp_path / "lab"
    lab.mkdir()
    (lab / "manifest.json").write_text("[]")
    one_line_exit_2(
        ["label", "--n", "2", "--seed", "0", "--out", str(lab), "--no-progress"], capsys, "not a JSON object"
    )
    assert (lab / "manifest.json").read_text() == "[]"


def test_edited_artifacts_and_out_of_range_settings_are_named(tmp_path: Path) -> None:
    import shutil

    from agents import checkpoint as ck
    from agents.gain_table import GainTableController, load_table
    from agents.lstm import LSTMController
    from dcmotor_env.actions import ActionMap
    from dcmotor_env.params import plant_mismatch

    # a gain table with gains outside the env's box ran as the clipped gains (fixed= refuses them)
    table, _ = load_table(preset="paper")
    d = table.to_dict()
    d["gains"] = (np.asarray(d["gains"]) * 0 + 1e9).tolist()
    (tmp_path / "table.json").write_text(json.dumps(d))
    ctrl = GainTableController.load(tmp_path / "table.json")
    with pytest.raises(ValueError, match=r"gain table .*Kp = 1e\+09 is outside the env's gain bounds"):
        ctrl.reset()
    # decades past float64's range made every gain NaN with a warning only
    with pytest.raises(ValueError, match=r"ActionMap.decades = \(400, 3, 4\): must be .* in \(0, 15\]"):
        ActionMap(decades=(400, 3, 4))
    with pytest.raises(ValueError, match="decades"):
        gym.make("DCMotorPID-v0", action_decades=(400, 3, 4))
    assert plant_mismatch([1], "paper") is not None and "must be the preset's settings" in str(
        plant_mismatch([1], "paper")
    )
    # an edited target space: KeyError / TypeError before
    src = Path("agents/checkpoints/lstm")
    for bad in ([1, 2], {"kind": "log"}):
        cp = tmp_path / f"lstm{len(bad)}"
        shutil.copytree(src, cp)
        meta = json.loads((cp / "checkpoint.json").read_text())
        meta["target_space"]["action_map"] = bad
        weights, _ = ck.load(src)
        ck.save(cp, weights, {k: v for k, v in meta.items() if k not in ("weights_sha256", "fields_sha256")})
        with pytest.raises(ck.CheckpointError, match=r"target_space\.action_map"):
            LSTMController.load(cp)


def test_a_refused_reset_leaves_the_episode_as_it_was() -> None:
    """The env recorded the refused scenario while it carried on the old episode (second red-team)."""
    from dcmotor_env.vector import DCMotorPIDVectorEnv

    good = Scenario(0.0, 100.0, 0.1, duration_s=0.3)
    env = gym.make("DCMotorPID-v0").unwrapped
    env.reset(options=good.to_dict())
    env.step(env.gains_to_action((2.05, 10.0, 0.009)))
    with pytest.raises(ValueError, match="omega0_rpm"):
        env.reset(options={**good.to_dict(), "omega0_rpm": 1e6, "duration_s": 3.0})
    assert env.scenario == good
    _, _, _, _, info = env.step(
        env.gains_to_action((2.05, 10.0, 0.009))
    )  # the old episode, on its own set-point
    assert info["setpoint_rpm"] == 100.0 and info["load_torque_nm"] == 0.1
    # a duration off a slower plant's grid was refused after the motor had taken its set-point and load
    from dcmotor_env.params import PlantConfig

    slow = gym.make("DCMotorPID-v0", preset=PlantConfig(control_dt_s=0.02)).unwrapped
    slow.reset(options={**good.to_dict(), "duration_s": 0.2})
    with pytest.raises(ValueError, match="duration"):
        slow.reset(options=Scenario(0.0, 2000.0, 0.4, duration_s=0.03).to_dict())
    _, _, _, _, info = slow.step(slow.gains_to_action((2.05, 10.0, 0.009)))
    assert info["setpoint_rpm"] == 100.0 and info["load_torque_nm"] == 0.1
    venv = DCMotorPIDVectorEnv(2)
    venv.reset(options={"scenarios": [good, good]})
    with pytest.raises(ValueError, match="setpoint_rpm"):
        venv.reset(options={"scenarios": [good, Scenario(0.0, 1e5, 0.1)]})
    assert list(venv.scenarios) == [good, good]


def test_loose_inputs_of_the_second_red_team_are_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from agents.registry import parse_specs
    from dcmotor_env.vector import DCMotorPIDVectorEnv

    # "=fixed", "fixed=" and "fixed=,," ran as the plain fixed PID; ":" said "Empty module name"
    cases = (("=fixed", "empty label"), ("fixed=", "empty label or argument"), (":", "a module and a class"))
    for spec, needle in cases:
        with pytest.raises(ValueError, match=needle):
            [s.build() for s in parse_specs(spec)]
    with pytest.raises(ValueError, match=r"controller 'fixed=1e400,1,1'"):
        parse_specs("fixed=1e400,1,1")[0].build()
    # numpy ints are ints, bools and floats are not (a bare TypeError before)
    assert DCMotorPIDVectorEnv(np.int64(2)).num_envs == 2
    with pytest.raises(ValueError, match="num_envs = True"):
        DCMotorPIDVectorEnv(True)
    venv = DCMotorPIDVectorEnv(2)
    for seed in (1.5, True, [1.5, 2]):
        with pytest.raises(ValueError, match="seed"):
            venv.reset(seed=seed)
    venv.reset(seed=[np.int64(1), None])
    assert type(Scenario(0.0, 1.0, 0.0, seed=np.int64(3)).seed) is int
    # np.float32(0.3) was refused as off the 0.01 s grid (it is 0.30000001): read as the 0.3 it prints
    f32 = Scenario(0.0, 1.0, ((0.0, 0.1), (np.float32(0.15), 0.2)), duration_s=np.float32(0.3))
    assert f32.duration_s == 0.3 and f32.load_profile[1][0] == 0.15
    for name in ({"a": 1}, "two\nlines"):
        with pytest.raises(ValueError, match=r"Scenario\.name"):
            Scenario(0.0, 1.0, 0.0, name=name)
    # an argparse error is one line too, and a refused run leaves no empty --out behind
    with pytest.raises(SystemExit) as e:
        main(["label", "--n", "1.5", "--out", str(tmp_path / "l")])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and "\n" not in err and "invalid int value: '1.5'" in err, err
    one_line_exit_2(["gain-table", "--seed", "-1", "--out", str(tmp_path / "g")], capsys, "seed = -1")
    argv = ["train", "--model", "lstm", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "t")]
    one_line_exit_2(argv, capsys, "no manifest.json")
    assert not (tmp_path / "g").exists() and not (tmp_path / "t").exists()


def test_rl_zoo_linear_schedules_are_read_or_refused() -> None:
    from experiments.train_sb3 import check_hyperparams, schedules

    # "lin_0.001" reached SB3 as a string: an AssertionError after --out was made (second red-team)
    with pytest.raises(ValueError, match="lin_X takes a finite number"):
        check_hyperparams("a2c", {"learning_rate": "lin_x"})
    lr = schedules(check_hyperparams("a2c", {"learning_rate": "lin_0.5", "n_steps": 5}))
    assert lr["n_steps"] == 5 and lr["learning_rate"](1.0) == 0.5 and lr["learning_rate"](0.5) == 0.25


def test_label_quality_refuses_bad_numbers_and_a_cache_of_other_conditions(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from benchmarks import label_quality

    # tracebacks before, and a cache of one condition was stretched over two: "100 % within 1.10x"
    for argv, needle in (
        (["--n", "0"], "--n 0"),
        (["--seed", "-1"], "--seed -1"),
        (["--library", "-1"], "--library"),
    ):
        with pytest.raises(SystemExit) as e:
            label_quality.main([*argv, "--cache", str(tmp_path / "c")])
        err = capsys.readouterr().err.strip()
        assert e.value.code == 2 and "\n" not in err and needle in err, err
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "reference-paper-stable-777-2-de2.json").write_text(
        '{"objective": [1e9], "gains": [[1, 2, 3]]}'
    )
    with pytest.raises(SystemExit) as e:
        label_quality.main(["--n", "2", "--cache", str(tmp_path / "c")])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and "not (2,) and (2, 3)" in err, err


def test_evaluate_takes_scenario_dicts_and_names_misuse() -> None:
    from agents.fixed import FixedController
    from dcmotor_env.evaluation import evaluate

    sc = Scenario(0.0, 100.0, 0.1, duration_s=0.1)
    # a dict scenario (simulate takes one) was an AttributeError; the others were cryptic
    a, b = evaluate([("f", FixedController())], [sc.to_dict(), sc])
    assert a.objective == b.objective
    assert evaluate([["f", FixedController()]], [sc], workers=0)[0].objective == a.objective  # a list pair
    for kwargs, needle in (
        ({"controllers": [FixedController()]}, "a \\(label, controller\\) pair"),
        ({"controllers": ["fixed"]}, "ControllerSpec"),
        ({"controllers": []}, "none given"),
        ({"controllers": [("f", FixedController())], "trace_keys": "features"}, "trace_keys = 'features'"),
        ({"controllers": [("f", FixedController())], "workers": "2"}, "workers = '2'"),
        ({"controllers": [("f", FixedController())], "workers": -1}, "workers = -1: must be an int >= 0"),
    ):
        with pytest.raises(ValueError, match=needle):
            evaluate(scenarios=[sc], **kwargs)


def test_reproduce_and_fragility_name_their_flags_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from studies import fragility

    afile = tmp_path / "afile"
    afile.write_text("keep me")
    # it said --out (of the labelling inside), and a bad --workers left an empty --out behind
    one_line_exit_2(["reproduce", "--full", "--work", str(afile)], capsys, "--work", "a file is in the way")
    one_line_exit_2(["reproduce", "--out", str(tmp_path / "r"), "--workers", "-1"], capsys, "--workers -1")
    assert not (tmp_path / "r").exists() and afile.read_text() == "keep me"
    # refused only after the oracle's tuning, as "workers = -3"
    with pytest.raises(SystemExit) as e:
        fragility.main(["--workers", "-3", "--controllers", "fixed", "--scenarios", "heldout:2:1"])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and "--workers -3" in err and "\n" not in err, err


@pytest.mark.parametrize(
    "value,needle",
    [
        ("NaN", "learning_rate:NaN: must hold finite numbers only"),
        ("Infinity", "learning_rate:Infinity: must hold finite numbers only"),
        ('"0.1"', "(AssertionError: The learning rate schedule must be a float"),
        ("nan", "PPO refuses them"),
        ('{"net_arch":[-4]}', "(RuntimeError: Trying to create tensor with negative dimension"),
    ],
)
def test_train_sb3_refuses_hyperparameters_sb3_cannot_use_before_any_folder(
    value: str, needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """NaN and Infinity trained on to NaN actions; a string learning rate was SB3's AssertionError
    traceback, after --out had been created."""
    out = tmp_path / "m"
    argv = ["train-sb3", "--algo", "ppo", "--timesteps", "64", "--out", str(out), "--no-progress"]
    key = "policy_kwargs" if value.startswith("{") else "learning_rate"
    one_line_exit_2([*argv, "--hyperparams", f"{key}:{value}"], capsys, needle)
    assert not out.exists()


def test_a_refused_reset_consumes_no_draws_and_masked_entries_are_checked() -> None:
    """A refused reset had drawn from the env's generator (or reseeded it): the episodes after it were
    not the ones a run without the mistake gets. Entries for envs a reset_mask leaves alone were never
    looked at, so a typo there passed silently."""
    from dcmotor_env.vector import DCMotorPIDVectorEnv

    bad = {"omega0_rpm": 1e6}  # beyond the plant's speed limit; the set-point and load are drawn first
    for seed in (None, 3):
        a, b = (gym.make("DCMotorPID-v0").unwrapped for _ in range(2))
        a.reset(seed=11)
        b.reset(seed=11)
        with pytest.raises(ValueError, match="omega0_rpm"):
            a.reset(seed=seed, options=bad)
        assert a.reset()[1]["setpoint_rpm"] == b.reset()[1]["setpoint_rpm"]
    va, vb = DCMotorPIDVectorEnv(3), DCMotorPIDVectorEnv(3)
    va.reset(seed=5)
    vb.reset(seed=5)
    with pytest.raises(ValueError, match="omega0_rpm"):
        va.reset(seed=9, options=bad)
    assert va.reset()[1]["setpoint_rpm"].tolist() == vb.reset()[1]["setpoint_rpm"].tolist()
    good = Scenario(0.0, 100.0, 0.1, duration_s=0.3)
    with pytest.raises(ValueError, match=r"options\['scenarios'\]\[1\] \(not reset by reset_mask\)"):
        va.reset(options={"scenarios": [good, {"setpoint_rpm": "fast"}, good], "reset_mask": [1, 0, 1]})
    with pytest.raises(ValueError, match=r"\[2\] \(not reset by reset_mask\): .*omega_limit_rpm"):
        va.reset(options={"scenarios": [good, good, {"setpoint_rpm": 1e12}], "reset_mask": [1, 1, 0]})
    with pytest.raises(ValueError, match="has 2 entries"):  # nothing to reset, but still a mistake
        va.reset(options={"scenarios": [good, good], "reset_mask": [0, 0, 0]})
    assert va.reset()[1]["setpoint_rpm"].tolist() == vb.reset()[1]["setpoint_rpm"].tolist()


def test_vector_reset_without_a_seed_continues_as_gymnasiums_sync_vector_env() -> None:
    """reset() without a seed reseeded every motor from the OS's entropy: episodes after the first
    seeded one were not reproducible. gymnasium's SyncVectorEnv continues each env's generator."""
    from dcmotor_env.vector import DCMotorPIDVectorEnv

    sync = gym.vector.SyncVectorEnv([lambda: gym.make("DCMotorPID-v0")] * 3)
    ours = DCMotorPIDVectorEnv(3)
    for seed in (5, None, None):
        want = sync.reset(seed=seed)[1]["setpoint_rpm"]
        np.testing.assert_array_equal(ours.reset(seed=seed)[1]["setpoint_rpm"], want)


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--closed-loop-extra", "nowhere"], "--closed-loop-extra nowhere: not a `dcmotor label` folder"),
        (["--closed-loop-extra-share", "0.2"], "extra_share = 0.2: must be 0 without extra_data"),
        (["--closed-loop-settle-horizon", "1"], "settle_horizon_s = 1.0: must be 0 (off) or a number"),
    ],
)
def test_train_closed_loop_options_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], data: Path, extra: list[str], needle: str
) -> None:
    out = tmp_path / "t"
    argv = ["train", "--model", "lstm", "--recipe", "adaptive", "--data", str(data), "--out", str(out)]
    one_line_exit_2([*argv, "--closed-loop-generations", "1", *extra], capsys, needle)
    assert not out.exists()  # refused before the imitation phase


def test_schedule_quality_refuses_bad_numbers(capsys: pytest.CaptureFixture[str]) -> None:
    from benchmarks import schedule_quality

    for argv, needle in ((["--n", "0"], "--n 0"), (["--workers", "0"], "--workers 0")):
        with pytest.raises(SystemExit) as e:
            schedule_quality.main(argv)
        err = capsys.readouterr().err.strip()
        assert e.value.code == 2 and "\n" not in err and needle in err, err
