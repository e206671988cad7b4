"""Issue #33: bench and robustness lock their --out; bench says why it drew no figures, names its
figures after their scenarios and gives results.csv the report's scenario index; the robustness cases
name the motor constant they change; a scenario figure says what its J (eq. 21) rewards."""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np
import pytest

from agents.artifacts import base_preset
from dcmotor_env import Scenario, get_preset
from dcmotor_env.files import LOCK_NAME, FolderBusy, folder_lock
from experiments import bench, robustness
from experiments.cli import main
from experiments.figures import scenario_figure

STABLE = (2.05, 10.0, 0.009)


def _tiny(n: int) -> list[Scenario]:
    """``n`` distinct 0.05 s steps, unnamed: cheap to run and to draw."""
    return [Scenario(100.0 * k, 100.0 * k + 300.0, 0.05, duration_s=0.05) for k in range(n)]


def _snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    """Every file but the lock (whose open may touch it) with its bytes and modification time."""
    return {
        p.name: (p.read_bytes(), p.stat().st_mtime_ns)
        for p in folder.iterdir()
        if p.is_file() and p.name != LOCK_NAME
    }


def _fail_if_evaluated(*a: object, **k: object) -> None:
    raise AssertionError("evaluated although another process holds --out")


def _earlier_run(out: Path) -> dict[str, tuple[bytes, int]]:
    out.mkdir()
    for name in ("results.json", "results.csv", "report.md", "scenario0.png"):
        (out / name).write_bytes(f"an earlier run's {name}".encode())
    return _snapshot(out)


# -- 1. one writer per folder ------------------------------------------------------------------------
def test_bench_refuses_a_folder_another_run_holds_and_changes_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "b"
    before = _earlier_run(out)
    monkeypatch.setattr(bench, "evaluate", _fail_if_evaluated)  # the lock is taken before the runs
    with folder_lock(out):
        with pytest.raises(FolderBusy, match="another dcmotor process"):
            bench.run(["fixed"], _tiny(1), "paper", out, workers=1, progress=False)
        argv = ["bench", "--controllers", "fixed", "--scenarios", "trials", "--out", str(out)]
        assert main([*argv, "--workers", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and LOCK_NAME in err, err
    assert _snapshot(out) == before


def test_robustness_refuses_a_folder_another_run_holds_and_changes_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r"
    out.mkdir()
    (out / "robustness.md").write_text("an earlier run's table")
    before = _snapshot(out)
    monkeypatch.setattr(robustness, "evaluate", _fail_if_evaluated)
    with folder_lock(out):
        with pytest.raises(FolderBusy):
            robustness.run(["fixed"], "paper", out)
        argv = ["robustness", "--controllers", "fixed", "--out", str(out), "--no-progress"]
        assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and LOCK_NAME in err, err
    assert _snapshot(out) == before


# -- 2. figures: said, named after their scenario; the CSV's scenario index -----------------------
def test_bench_names_figures_after_their_scenarios_and_links_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "o"
    out.mkdir()
    (out / "report.md").write_text("an earlier bench's")  # so its figures are bench's to replace
    (out / "scenario1.png").write_bytes(b"an earlier version's name")
    (out / "scenario-009-step-1-2rpm.png").write_bytes(b"an earlier run's scenario #9")
    (out / "scenario-notes.png").write_bytes(b"a user's")
    scs = [Scenario(200.0, 1000.0, 0.05, duration_s=0.05, name="Step: 200 -> 1000 rpm!"), *_tiny(1)]
    bench.run(["fixed"], scs, "paper", out, workers=1, progress=False)
    names = ["scenario-000-step-200-1000-rpm.png", "scenario-001-step-0-300rpm.png"]
    assert sorted(p.name for p in out.glob("scenario*.png")) == sorted([*names, "scenario-notes.png"])
    report = (out / "report.md").read_text()
    links = re.findall(r"!\[([^\]]*)\]\((scenario[^)]*\.png)\)", report)
    assert links == [("#0 Step: 200 -> 1000 rpm!", names[0]), ("#1 0->300 rpm, 0.05 N m", names[1])]
    assert all((out / f).stat().st_size > 10_000 for _, f in links)
    said = capsys.readouterr().out
    assert f"drew 2 per-scenario figures: {names[0]}, {names[1]}" in said


def test_bench_says_why_it_drew_no_figures_and_the_csv_has_the_reports_index(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "o"
    scs = _tiny(bench.MAX_FIGURES + 1)
    ctrls = ["fixed", "soft=fixed=0.5,2,0.001"]
    bench.run(ctrls, scs, "paper", out, workers=1, progress=False, reference="fixed")
    assert not list(out.glob("scenario*.png"))
    lines = [x for x in capsys.readouterr().out.splitlines() if "per-scenario figures" in x]
    assert len(lines) == 1, lines
    assert f"at most {bench.MAX_FIGURES} scenarios and this run has {len(scs)}" in lines[0]
    assert "--scenarios FILE.json" in lines[0]
    assert "No per-scenario figures" in (out / "report.md").read_text()
    rows = list(csv.DictReader((out / "results.csv").open(newline="")))
    assert next(iter(rows[0])) == "scenario"
    for label in ("fixed", "soft"):
        mine = [r for r in rows if r["controller"] == label]
        assert [int(r["scenario"]) for r in mine] == list(range(len(scs)))
        assert [float(r["omega0_rpm"]) for r in mine] == [s.omega0_rpm for s in scs]
    # the report's worst case #N is the CSV's row scenario = N
    import json

    worst = json.loads((out / "summary.json").read_text())["controllers"]["soft"]["all"]["worst_scenario"]
    n = int(re.match(r"#(\d+) ", worst).group(1))  # type: ignore[union-attr]
    j = {lab: [float(r["objective"]) for r in rows if r["controller"] == lab] for lab in ("fixed", "soft")}
    ratio = np.maximum(j["soft"], 1e-3) / np.maximum(j["fixed"], 1e-3)
    assert n == int(np.argmax(ratio))


# -- 3. robustness cases name the motor constant ----------------------------------------------------
def test_robustness_cases_name_the_constant_they_change() -> None:
    labels = [*robustness.CASES, robustness.LOAD_STEP]
    assert not [c for c in labels if re.match(r"(J|Ra|La|b) ", c)], labels  # "J +20%" read as eq. 21's J
    base = get_preset("paper")
    for case, what in (("inertia J +20%", "j"), ("resistance Ra -20%", "ra"), ("friction b +20%", "b")):
        plant = robustness.case_plant(base, case)
        factor = robustness.CASES[case][what]
        assert getattr(plant.motor, what) == pytest.approx(factor * getattr(base.motor, what))
        assert plant.name == f"paper:{case}" and base_preset(plant.name) == "paper"
    known = {case: {"fixed": 1.0} for case in labels}  # every cell known: no run
    table = robustness.table([("fixed", None)], "paper", known=known)
    rows = [r.split(" | ")[0].removeprefix("| ") for r in table.splitlines()[2:]]
    assert rows == labels and "| inertia J +20% | 1 (1.00x) |" in table


# -- 4. a scenario figure says what J rewards ---------------------------------------------------------
@pytest.mark.parametrize("preset", ["paper", "realistic"])
def test_scenario_figure_says_what_eq21_rewards(tmp_path: Path, preset: str) -> None:
    sc = Scenario(500.0, [[0.0, 1500.0], [0.05, 1200.0]], 0.1, duration_s=0.1)
    fig = scenario_figure(tmp_path / "f.png", sc, preset, {"fixed": np.array([STABLE])}, "two steps")
    notes = [t.get_text() for t in fig.texts if "eq. 21" in t.get_text()]
    assert len(notes) == 1, [t.get_text() for t in fig.texts]
    note = notes[0]
    terms = "rise time [s] + settling time [s] + |overshoot| [% of the set-point] + |speed error"
    assert terms in note and "the mean over the 2 set-point segments" in note
    assert "1 % of overshoot costs as much as 1 s of rise time" in note
    error = (
        "exponentially weighted to the segment's end, τ = 0.05 s" if preset == "realistic" else "at the last"
    )
    assert error in note
    assert (tmp_path / "f.png").stat().st_size > 10_000
