"""The README cannot drift: it is a first page (at most 250 lines, the two set-up commands, a quick start
in its first 80 lines), its Python blocks and the guides' run as written, and the tables quoted from the
main job (`make reproduce`) are the ones the main job produces: the eq.-21 tables in the README, the Table 1
layouts in docs/results/trials.md; `bench` on the trials gives the same records."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
#: the main job's Table 1 layouts (paper and realistic presets) live in the results docs
TRIALS = (ROOT / "docs" / "results" / "trials.md").read_text()
#: the docs whose Python blocks must run as written too (the guides moved out of the README)
DOCS_WITH_CODE = sorted(
    str(f.relative_to(ROOT)) for f in (ROOT / "docs").rglob("*.md") if "```python" in f.read_text()
)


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
def main_job(paper_main_job: tuple[list, Path], paper_bench_trials: tuple[list, Path]) -> dict[str, object]:
    # the session's one run of each (tests/conftest.py): reproduce.run(out, "paper", workers=1) and
    # bench.run(reproduce.CONTROLLERS, trials, "paper", out)
    return {"reproduce": paper_main_job[0], "bench": paper_bench_trials[0], "out": paper_main_job[1]}


def run_blocks(blocks: list[str], name: str, where: Path) -> None:
    cwd = os.getcwd()
    os.chdir(where)
    try:
        for code in blocks:
            exec(compile(code, name, "exec"), {"__name__": "__readme__"})
    finally:
        os.chdir(cwd)


def test_readme_python_blocks_run_as_written(tmp_path: Path) -> None:
    blocks = python_blocks(README)
    assert blocks, "the README has no Python block"
    run_blocks(blocks, "README.md", tmp_path)


@pytest.mark.parametrize("doc", DOCS_WITH_CODE)
def test_docs_python_blocks_run_as_written(doc: str, tmp_path: Path) -> None:
    run_blocks(python_blocks((ROOT / doc).read_text()), doc, tmp_path)


def test_docs_with_code_include_the_api_guide() -> None:
    # the README's former "Using it" block lives in the controllers guide; it must stay checked
    assert "docs/guide-controllers.md" in DOCS_WITH_CODE


def test_readme_is_a_first_page() -> None:
    lines = README.splitlines()
    assert len(lines) <= 250, f"the README has {len(lines)} lines; move the rest to docs/"
    # exactly two set-up commands, and the install-only target beside them
    setup = README[README.index("## Set-up") :]
    block = setup[setup.index("```bash\n") + 8 : setup.index("```", setup.index("```bash\n") + 8)]
    commands = [ln.split("#")[0].strip() for ln in block.splitlines() if ln.split("#")[0].strip()]
    assert commands == ["make reproduce", "make test"]
    for target in ("make install", "make lint", "make type", "make bench"):
        assert f"`{target}`" in README, target
    # the quick start, within the first 80 lines: a rollout, simulate with the metrics, your own controller
    first = "\n".join(lines[:80])
    assert "## Quick start" in first
    for needle in ('gym.make("DCMotorPID-v0"', "simulate(", "step_metrics", "objective(", "evaluate("):
        assert needle in first, needle
    assert re.search(r"dcmotor bench --controllers \S*\w:\w", first), "no module:Class in `dcmotor bench`"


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

    rows = table_after(TRIALS, "| metric | Trial 1 ours")
    by_label = {v: k for k, v in LABELS.items()}
    assert len(rows) - 1 == len(LABELS)
    for row in rows[1:]:
        key = by_label[row[0]]
        ours = [row[1], row[3], row[5]]
        assert ours == [sig(m[key]) for m in lstm], row[0]


def test_readme_realistic_tables_are_the_main_jobs(realistic_main_job: tuple[list, Path]) -> None:
    # `make reproduce`'s second command: the realistic drive with its own shipped artifacts (the session's
    # one reproduce.run(out, "realistic", workers=1, robustness=False), tests/conftest.py)
    from experiments import reproduce

    recs = realistic_main_job[0]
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
    rows = table_after(TRIALS, "| metric | Trial 1 realistic")
    assert len(rows) - 1 == len(reproduce.LABELS)
    for row in rows[1:]:
        ours = [m[by_label[row[0]]] for m in lstm]
        quoted_row = [float(row[1]), float(row[3]), float(row[5])]
        if row[0].startswith(("Rise", "Settling", "Damping")):
            assert quoted_row == pytest.approx(ours, rel=0.02), row[0]
        elif row[0].startswith(("Overshoot", "Steady-state")):
            # decided by motion far below the encoder's quantum (0.572 rpm): only the bound is the same on
            # every CPU (peak time, down time and natural frequency follow from that motion too)
            assert max(abs(x) for x in quoted_row + ours) < 0.01, row[0]
