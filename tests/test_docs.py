"""The repository stands alone: the Markdown files its code, tests and docs cite are in it, and
``docs/README.md`` indexes every file of ``docs/``.

"In the repository" means what git would commit: tracked files plus untracked ones that are not ignored
(``git ls-files --cached --others --exclude-standard``), so a new document counts before its first commit.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from functools import cache
from pathlib import Path, PurePosixPath

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: A file name or path ending in .md, e.g. ``docs/model.md`` or ``../README.md``.
MD_TOKEN = re.compile(r"[\w./-]*\w\.md\b")
#: A Markdown link target: ``[text](target)``.
LINK = re.compile(r"\]\(([^)\s#]+)(?:#[^)]*)?\)")
#: A file name joined onto an output folder in the code: ``out / "report.md"``.
WRITTEN = re.compile(r"/\s*[\"']([\w.-]+\.md)[\"']")


@cache
def repo_files() -> tuple[str, ...]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs a git checkout")
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout.decode()
    return tuple(sorted(f for f in set(out.split("\0")) if f and (ROOT / f).is_file()))


@cache
def generated_names() -> frozenset[str]:
    """Markdown files the code writes at run time (``out / "report.md"`` in a module): a citation of one
    of these (``results/report.md``) is of an output, never in the repository, not of a document."""
    names: set[str] = set()
    for f in repo_files():
        if f.endswith(".py") and not f.startswith("tests/"):
            names.update(WRITTEN.findall((ROOT / f).read_text(encoding="utf-8", errors="replace")))
    return frozenset(names)


def scanned_files() -> list[str]:
    return [
        f
        for f in repo_files()
        if PurePosixPath(f).suffix in {".py", ".md", ".toml"} or PurePosixPath(f).name == "Makefile"
    ]


def resolves(token: str, citing: str) -> bool:
    """``token`` names a file of the repository: relative to the citing file's folder, or as a path (or
    path suffix, e.g. ``model.md`` for ``docs/model.md``) from the repository root."""
    files = set(repo_files())
    t = token.removeprefix("./")
    rel = os.path.normpath(os.path.join(os.path.dirname(citing), t)).replace(os.sep, "/")
    return rel in files or any(f == t or f.endswith("/" + t) for f in files)


def citations(path: str) -> list[tuple[int, str]]:
    """(line, token) of every .md name cited in the file ``path``."""
    return cited_in((ROOT / path).read_text(encoding="utf-8", errors="replace"))


def cited_in(text: str) -> list[tuple[int, str]]:
    """(line, token) of every .md name in ``text``, URLs excluded."""
    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        for m in MD_TOKEN.finditer(line):
            if line[: m.start()].endswith(":"):  # ``https://host/x.md``: outside by design
                continue
            out.append((n, m.group(0)))
    return out


def test_cited_markdown_files_exist() -> None:
    missing = [
        f"{path}:{n}: {token}"
        for path in scanned_files()
        for n, token in citations(path)
        if PurePosixPath(token).name not in generated_names() and not resolves(token, path)
    ]
    assert not missing, "cited Markdown files that are not in the repository:\n" + "\n".join(missing)


def test_no_paths_outside_the_repository() -> None:
    # the project's background notes lived outside the repository; nothing may point there
    outside = ("shared" + "/mission", "/work/" + "shared")
    hits = [
        f"{path}:{n}"
        for path in scanned_files()
        for n, line in enumerate((ROOT / path).read_text(encoding="utf-8", errors="replace").splitlines(), 1)
        if any(o in line for o in outside)
    ]
    assert not hits, "paths outside the repository:\n" + "\n".join(hits)


def test_generated_names_are_outputs_of_the_code() -> None:
    # the exemption covers the reports the CLI writes, and only names written as output files
    assert {"report.md", "robustness.md"} <= generated_names()
    assert "README.md" not in generated_names()


def test_docs_index_lists_every_doc() -> None:
    docs = sorted(f.removeprefix("docs/") for f in repo_files() if f.startswith("docs/"))
    assert "README.md" in docs
    index = (ROOT / "docs" / "README.md").read_text(encoding="utf-8")
    targets = [m.group(1) for m in LINK.finditer(index)]
    for name in docs:
        # docs/.gitignore is git's, not a document (it keeps docs/results/ from the top-level results/ rule)
        if name == "README.md" or PurePosixPath(name).name.startswith("."):
            continue
        lines = [ln for ln in index.splitlines() if f"]({name})" in ln]
        assert len(lines) == 1, f"docs/README.md must list docs/{name} on one line (found {len(lines)})"
    for t in targets:
        assert (ROOT / "docs" / t).is_file(), f"docs/README.md links to {t}, which is not in docs/"


#: module paths that moved (benchmarks and studies left the package; the oracle went to the tests) and the
#: CLI subcommand that went away (``make bench``): the README and the docs name only the new ones
MOVED = re.compile(
    r"experiments[./](perf|perf_ga|perf_lstm|perf_sb3|accuracy|label_quality|fragility|selection|reference)\b"
    r"|\bdcmotor perf\b"
)


def test_docs_name_the_new_module_paths() -> None:
    docs = ["README.md", *(f for f in repo_files() if f.startswith("docs/") and f.endswith(".md"))]
    hits = [
        f"{path}:{n}: {m.group(0)}"
        for path in docs
        for n, line in enumerate((ROOT / path).read_text(encoding="utf-8").splitlines(), 1)
        for m in MOVED.finditer(line)
    ]
    assert not hits, (
        "old module paths (now benchmarks.*, studies.*, tests/reference.py, make bench):\n" + "\n".join(hits)
    )
    assert MOVED.search("python -m experiments." + "fragility") and not MOVED.search(
        "python -m studies.fragility"
    )


def test_resolution_rules() -> None:
    assert resolves("docs/model.md", "dcmotor_env/kernel.py")
    assert resolves("model.md", "docs/metrics.md")
    assert resolves("../README.md", "docs/paper.md")
    assert not resolves("no-such-notes" + ".md", "dcmotor_env/kernel.py")
    # the forms citations take in comments, docstrings and Markdown (names built so this file cites none)
    md = ".md"
    text = f"(notes{md}, x)\n``a/b{md}`` and [t](../c-d{md}#sec)\nsee https://host/e{md}"
    assert cited_in(text) == [(1, f"notes{md}"), (2, f"a/b{md}"), (2, f"../c-d{md}")]
