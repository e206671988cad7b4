from __future__ import annotations

import json
from pathlib import Path

import pytest

from experiments import bench
from experiments.cli import main


def test_bench_records_tables_and_workers(tmp_path: Path) -> None:
    scs = bench.parse_scenarios("heldout:4:1")
    a = bench.run(
        ["fixed", "tests.agents.test_registry:Constant"],
        scs,
        "paper",
        tmp_path / "a",
        workers=1,
        progress=False,
    )
    b = bench.run(
        ["fixed", "tests.agents.test_registry:Constant"],
        scs,
        "paper",
        tmp_path / "b",
        workers=2,
        progress=False,
    )
    assert a == b and len(a) == 8
    recs = json.loads((tmp_path / "a" / "results.json").read_text())
    assert set(recs[0]) == {"controller", "scenario", "metrics", "objective"}
    assert (
        recs[0]["controller"] == "fixed" and recs[-1]["controller"] == "tests.agents.test_registry:Constant"
    )
    assert (tmp_path / "a" / "results.csv").read_text().count("\n") == 9
    assert "objective median" in (tmp_path / "a" / "report.md").read_text()


def test_bench_cli_scenario_file_and_errors(tmp_path: Path) -> None:
    f = tmp_path / "s.json"
    f.write_text(
        json.dumps([{"omega0_rpm": 800, "setpoint_rpm": 1200, "load_torque_nm": 0.1, "duration_s": 0.5}])
    )
    assert (
        main(
            [
                "bench",
                "--controllers",
                "fixed",
                "--scenarios",
                str(f),
                "--out",
                str(tmp_path / "o"),
                "--workers",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "bench",
                "--controllers",
                "nope",
                "--scenarios",
                "trials",
                "--out",
                str(tmp_path / "x"),
                "--no-progress",
            ]
        )
        == 2
    )
    # the shipped checkpoints are for the paper preset: a clear refusal, no traceback
    assert (
        main(
            [
                "bench",
                "--controllers",
                "lstm",
                "--scenarios",
                "trials",
                "--preset",
                "realistic",
                "--out",
                str(tmp_path / "y"),
                "--no-progress",
            ]
        )
        == 2
    )
    with pytest.raises(ValueError, match="heldout:N:SEED"):
        bench.parse_scenarios("heldout:3")


def test_robustness_table(tmp_path: Path) -> None:
    from experiments import robustness

    table = robustness.main(["--controllers", "fixed", "--out", str(tmp_path)])
    assert "J +20%" in table and "load step" in table and (tmp_path / "robustness.md").exists()


def test_reproduce_full_pipeline_small(tmp_path: Path) -> None:
    from experiments.reproduce import full

    scale = {"n": 8, "population": 8, "generations": 2, "epochs": 2, "ppo": 600, "sac": 200}
    recs = full(tmp_path, scale=scale)
    names = {r["controller"] for r in recs}
    assert names == {"fixed", "ga-oracle", "lstm", "ann", "ppo", "sac"} and len(recs) == 18
    assert (tmp_path / "results" / "report.md").exists() and (tmp_path / "data" / "labels.csv").exists()
    before = (tmp_path / "lstm" / "model.safetensors").stat().st_mtime_ns
    full(tmp_path, scale=scale)  # every step's output exists: nothing is retrained
    assert (tmp_path / "lstm" / "model.safetensors").stat().st_mtime_ns == before
