"""Records of the main job and of ``bench`` on held-out conditions, as digests: a refactor changes none.

    python -m benchmarks.records --check benchmarks/records-a34cca7.json   # rerun, compare (a few minutes)
    python -m benchmarks.records --write FILE                               # rerun, store the digests
    python -m benchmarks.records --check FILE --results DIR                 # compare runs already made

The jobs are ``dcmotor reproduce`` on both presets and ``dcmotor bench --scenarios heldout:200:7`` with
every shipped controller on both presets, run through the CLI as a user runs them. Each record of a
job's ``results.json`` is digested (sha256 of its canonical JSON: sorted keys, floats as ``repr``
writes them, so a digest changes with any bit of any number); ``--check`` prints how many records of
each job differ and exits 1 if any do. ``benchmarks/records-a34cca7.json`` holds the digests of main at
a34cca7, the last commit before the redesign of issue 30: the four commands of ``JOBS`` run there, then
``--write benchmarks/records-a34cca7.json --results DIR`` on their folders.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

CONTROLLERS = "fixed,gain-table,ga-oracle,lstm,ann,ppo,sac"
#: job name -> the ``dcmotor`` arguments (``--out`` is added)
JOBS: dict[str, list[str]] = {
    "reproduce-paper": ["reproduce"],
    "reproduce-realistic": ["reproduce", "--preset", "realistic"],
    "bench-paper": ["bench", "--controllers", CONTROLLERS, "--scenarios", "heldout:200:7", "--no-progress"],
    "bench-realistic": [
        "bench",
        "--preset",
        "realistic",
        "--controllers",
        CONTROLLERS,
        "--scenarios",
        "heldout:200:7",
        "--no-progress",
    ],
}


def digest(record: Any) -> str:
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:20]


def digests(results: Path) -> dict[str, list[str]]:
    """Per job, the digests of its records in file order, from ``results/JOB/results.json``."""
    return {
        job: [digest(r) for r in json.loads((results / job / "results.json").read_text())] for job in JOBS
    }


def run_jobs(out: Path) -> None:
    from experiments.cli import main as dcmotor

    for job, args in JOBS.items():
        print(f"dcmotor {' '.join(args)} --out {out / job}", flush=True)
        code = dcmotor([*args, "--out", str(out / job)])
        if code:
            raise SystemExit(f"{job}: dcmotor exited {code}")


def compare(old: dict[str, list[str]], new: dict[str, list[str]]) -> int:
    bad = 0
    for job in JOBS:
        a, b = old.get(job, []), new.get(job, [])
        diff = sum(x != y for x, y in zip(a, b, strict=False)) + abs(len(a) - len(b))
        bad += diff
        print(f"{job:20s} {len(b):5d} records, {diff} differ from the stored {len(a)}")
    return bad


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--check", metavar="FILE", help="stored digests to compare the records with")
    g.add_argument("--write", metavar="FILE", help="where to store the digests")
    ap.add_argument("--results", metavar="DIR", help="JOB/results.json already made here (default: rerun)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        results = Path(a.results) if a.results else Path(tmp)
        if not a.results:
            run_jobs(results)
        new = digests(results)
    if a.write:
        Path(a.write).write_text(json.dumps(new, indent=0) + "\n")
        print(f"wrote {a.write}: {sum(map(len, new.values()))} record digests")
        return 0
    bad = compare(json.loads(Path(a.check).read_text()), new)
    print("no record differs" if not bad else f"{bad} records differ")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
