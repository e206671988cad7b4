"""Your motor through every command: a plant file (``PlantConfig.to_file`` / ``from_file``, ``--plant``),
and learned artifacts refused on a plant they were not made for, whatever its name."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agents.artifacts import PlantMismatch, artifact_preset, plant_check
from agents.registry import make_controller
from dcmotor_env.params import PRESETS, MotorParams, PlantConfig, get_preset
from experiments.cli import main

#: the realistic drive with another motor: armature resistance and inertia changed
MINE = get_preset("realistic").replace(name="mymotor", motor=MotorParams(ra=0.05, j=8e-5))


@pytest.fixture()
def plant_file(tmp_path: Path) -> Path:
    return MINE.to_file(tmp_path / "mymotor.json")


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_a_plant_file_is_the_plants_settings(name: str, tmp_path: Path) -> None:
    p = get_preset(name)
    path = p.to_file(tmp_path / "p.json")
    assert json.loads(path.read_text()) == p.to_dict()
    assert PlantConfig.from_file(path) == p
    assert p.differences(PlantConfig.from_file(path)) == []


@pytest.mark.parametrize(
    "edit,needle",
    [
        (lambda d: d["motor"].update(ra=-1), r"field motor.ra = -1: must be > 0"),
        (lambda d: d["motor"].update(j="heavy"), r"field motor.j = 'heavy': must be a real number"),
        (lambda d: d.pop("current_limit_a"), r"missing field\(s\) \['current_limit_a'\]"),
        (lambda d: d["motor"].pop("la"), r"missing field\(s\) \['motor.la'\]"),
        (lambda d: d.update(volts=24), r"unknown key\(s\) \['volts'\]"),
        (lambda d: d.update(motor=[1, 2]), r"field motor = \[1, 2\]: must be a JSON object"),
        (lambda d: d.update(anti_windup=True, voltage_limit_v=None, current_limit_a=None), "anti_windup"),
    ],
)
def test_a_bad_plant_file_is_one_line_naming_the_field(edit, needle: str, plant_file: Path) -> None:  # type: ignore[no-untyped-def]
    d = json.loads(plant_file.read_text())
    edit(d)
    plant_file.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=needle) as e:
        PlantConfig.from_file(plant_file)
    assert "\n" not in str(e.value) and str(plant_file) in str(e.value)
    for text in ("{", "[1]", '{"name": NaN}'):
        plant_file.write_text(text)
        with pytest.raises(ValueError, match=str(plant_file)):
            PlantConfig.from_file(plant_file)


def test_the_differences_are_dotted_paths_and_the_name_decides_nothing() -> None:
    real = get_preset("realistic")
    assert real.differences(MINE) == [("motor.j", 5e-5, 8e-5), ("motor.ra", 0.027, 0.05)]
    assert real.differences(real.replace(name="other")) == []
    assert ("voltage_limit_v", None, 24.0) in get_preset("paper").differences(real)
    # the plant a user's file is offered the shipped artifacts of: its own name's preset, else the closest
    assert artifact_preset(MINE) == "realistic" and artifact_preset(MINE.replace(name="paper")) == "paper"


@pytest.mark.parametrize("name", ["lstm", "ann", "phase", "ppo", "gain-table"])
def test_learned_artifacts_are_refused_on_another_motor_whatever_its_name(name: str) -> None:
    for plant in (MINE, MINE.replace(name="realistic")):
        with pytest.raises(
            PlantMismatch, match=r"motor.j = 8e-05 here, 5e-05 in the artifact; motor.ra"
        ) as e:
            make_controller(name, plant)
        assert "\n" not in str(e.value) and "--allow-plant-mismatch" in str(e.value)
    ctrl = make_controller(name, MINE, allow_plant_mismatch=True)
    assert [k for k, _, _ in ctrl.plant_mismatch] == ["motor.j", "motor.ra"]
    assert make_controller(name, "realistic").plant_mismatch == []


def test_an_artifact_without_a_plant_record_is_judged_by_its_preset() -> None:
    assert plant_check("x", None, "paper", get_preset("paper"), False) == []
    with pytest.raises(PlantMismatch, match=r"motor\.ra"):
        plant_check("x", None, "paper", get_preset("paper").replace(motor=MotorParams(ra=1.0)), False)
    with pytest.raises(PlantMismatch, match="records no usable plant settings"):
        plant_check("x", {"motor": 3}, "mine", MINE, False)


def test_bench_on_a_plant_file(plant_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "b"
    argv = ["bench", "--plant", str(plant_file), "--scenarios", "trials", "--no-progress"]
    assert main([*argv, "--controllers", "fixed", "--out", str(out)]) == 0
    report = (out / "report.md").read_text()
    assert '"ra": 0.05' in report and "plant mismatch" not in report
    for ctrl in ("lstm", "ppo", "gain-table"):
        capsys.readouterr()
        assert main([*argv, "--controllers", ctrl, "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "motor.ra" in err and "motor.j" in err
    # a short scenario: the mismatch runs when asked for, and the report says so
    sc = tmp_path / "sc.json"
    sc.write_text(
        json.dumps([{"omega0_rpm": 500, "setpoint_rpm": 1500, "load_torque_nm": 0.1, "duration_s": 0.2}])
    )
    ok = [
        "bench",
        "--plant",
        str(plant_file),
        "--scenarios",
        str(sc),
        "--no-progress",
        "--controllers",
        "lstm",
    ]
    assert main([*ok, "--allow-plant-mismatch", "--out", str(out)]) == 0
    assert "**plant mismatch** (run with --allow-plant-mismatch): `lstm`" in (out / "report.md").read_text()
    capsys.readouterr()
    with pytest.raises(SystemExit) as ex:  # the parser's one line, exit 2
        main([*argv, "--preset", "paper", "--controllers", "fixed", "--out", str(out)])
    assert ex.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_label_records_the_plant_file_and_train_checks_it(
    plant_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from agents.dataset import LabelDataset

    d = tmp_path / "d"
    small = ["--population", "6", "--generations", "1", "--polish", "0", "--audit", "0", "--no-library"]
    small += ["--no-progress", "--workers", "1"]
    assert (
        main(["label", "--plant", str(plant_file), "--n", "2", "--seed", "1", "--out", str(d), *small]) == 0
    )
    ds = LabelDataset.load(d)
    assert ds.plant == MINE and ds.preset == "mymotor"
    assert ds.manifest["settings"]["plant"] == MINE.to_dict()
    # train and heldout run on the dataset's plant: a --plant that is not it is refused, naming the fields
    other = get_preset("realistic").to_file(tmp_path / "real.json")
    capsys.readouterr()
    argv = ["train", "--model", "ann", "--data", str(d), "--out", str(tmp_path / "t"), "--plant", str(other)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "motor.j = 5e-05 in the file, 8e-05 in the dataset" in err and not (tmp_path / "t").exists()
