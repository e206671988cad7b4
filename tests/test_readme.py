"""The README cannot drift: its Python blocks run as written, and the numbers it quotes from the main job
(`make reproduce`) are the ones the main job produces; `bench` on the trials gives the same records."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def table_after(text: str, heading: str) -> list[list[str]]:
    """The rows (cells) of the first Markdown table after the line containing ``heading``."""
    lines = text[text.index(heading) :].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if not set("".join(cells)) <= set("-: "):
            rows.append(cells)
    return rows


def sig(x: float) -> str:
    return "inf" if x == float("inf") else f"{x:.3g}"


@pytest.fixture(scope="module")
def main_job(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    from experiments import bench, reproduce

    out = tmp_path_factory.mktemp("main-job")
    recs = reproduce.run(out / "results", "paper", workers=1)
    bench_runs = bench.run(
        list(reproduce.CONTROLLERS), bench.parse_scenarios("trials"), "paper", out / "bench", progress=False
    )
    return {"reproduce": recs, "bench": [r.record() for r in bench_runs], "out": out}


def test_readme_python_blocks_run_as_written(tmp_path: Path) -> None:
    blocks = python_blocks(README)
    assert blocks, "the README has no Python block"
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        for code in blocks:
            exec(compile(code, "README.md", "exec"), {"__name__": "__readme__"})
    finally:
        os.chdir(cwd)


def test_bench_and_reproduce_agree_record_for_record(main_job: dict[str, object]) -> None:
    assert main_job["bench"] == main_job["reproduce"]


def test_readme_objective_table_is_the_main_jobs(main_job: dict[str, object]) -> None:
    recs = main_job["reproduce"]
    assert isinstance(recs, list)
    rows = table_after(README, "| eq. 21 (lower is better)")
    quoted = {r[0].split(" ")[0]: r[1:4] for r in rows[1:]}
    produced: dict[str, list[str]] = {}
    for r in recs:
        produced.setdefault(r["controller"], []).append(sig(r["objective"]))
    assert set(quoted) == set(produced)
    for name, cells in quoted.items():
        assert [c.split(" ")[0] for c in cells] == produced[name], name


def test_readme_table1_is_the_main_jobs(main_job: dict[str, object]) -> None:
    recs = main_job["reproduce"]
    assert isinstance(recs, list)
    lstm = [r["metrics"] for r in recs if r["controller"] == "lstm"]
    from experiments.reproduce import LABELS

    rows = table_after(README, "| metric | Trial 1 ours")
    by_label = {v: k for k, v in LABELS.items()}
    assert len(rows) - 1 == len(LABELS)
    for row in rows[1:]:
        key = by_label[row[0]]
        ours = [row[1], row[3], row[5]]
        assert ours == [sig(m[key]) for m in lstm], row[0]


def test_readme_realistic_tables_are_the_main_jobs(tmp_path: Path) -> None:
    # `make reproduce`'s second command: the realistic drive with its own shipped artifacts
    from experiments import reproduce

    recs = reproduce.run(tmp_path, "realistic", workers=1, robustness=False)
    rows = table_after(README, "| eq. 21, realistic (lower is better)")
    quoted = {r[0]: r[1:4] for r in rows[1:]}
    produced: dict[str, list[float]] = {}
    for r in recs:
        produced.setdefault(r["controller"], []).append(r["objective"])
    # The drive's encoder quantises the speed, so the last-bit differences of torch and BLAS between CPUs
    # (an AMD EPYC against the machine that made the table) move the learned controllers' eq. 21 by up
    # to 1 %; the classical ones agree to the digit. Quoted values have 3 significant digits.
    assert set(quoted) == set(produced)
    for name, cells in quoted.items():
        assert [float(c) for c in cells] == pytest.approx(produced[name], rel=0.02), name
    lstm = [r["metrics"] for r in recs if r["controller"] == "lstm"]
    by_label = {v: k for k, v in reproduce.LABELS.items()}
    for row in table_after(README, "| metric | Trial 1 realistic")[1:]:
        ours = [m[by_label[row[0]]] for m in lstm]
        quoted_row = [float(row[1]), float(row[3]), float(row[5])]
        if row[0].startswith(("Rise", "Settling", "Damping")):
            assert quoted_row == pytest.approx(ours, rel=0.02), row[0]
        elif row[0].startswith(("Overshoot", "Steady-state")):
            # decided by motion far below the encoder's quantum (0.572 rpm): only the bound is the same on
            # every CPU (peak time, down time and natural frequency follow from that motion too)
            assert max(abs(x) for x in quoted_row + ours) < 0.01, row[0]
