"""``dcmotor bench``: controllers by name on scenarios, in parallel, with records, tables and a CSV.

    dcmotor bench --controllers fixed,ga-oracle,lstm --scenarios trials|heldout:N:SEED|FILE.json \\
                  --preset paper --out DIR [--workers W]

Writes DIR/results.json (records ``{"controller", "scenario", "metrics", "objective"}``, in scenario
order per controller), DIR/results.csv (one row per record, the main metrics), DIR/report.md (per
controller: median and IQR of the objective and of each metric, and the share of runs that settle) and,
for up to 5 scenarios (e.g. ``trials``), one figure per scenario with every controller's speed,
voltage and gains.
Each (controller, scenario) run is independent and seeded by its index, so results do not depend on the
number of workers.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dcmotor_env._io import atomic_write_text
from dcmotor_env.metrics import METRIC_KEYS
from dcmotor_env.scenario import Scenario
from experiments.records import record, write_records

MAX_FIGURES = 5


def parse_scenarios(spec: str) -> list[Scenario]:
    if spec == "trials":
        return [Scenario.trial(k) for k in (1, 2, 3)]
    if spec.startswith("heldout:"):
        try:
            _, n, seed = spec.split(":")
            return Scenario.heldout(int(n), int(seed))
        except ValueError:
            raise ValueError(f"--scenarios {spec!r}: use heldout:N:SEED") from None
    path = Path(spec)
    if not path.is_file():
        raise ValueError(f"--scenarios {spec!r}: not 'trials', 'heldout:N:SEED' or a JSON file")
    data = json.loads(path.read_text())
    if isinstance(data, dict):
        data = [data]
    return [Scenario.from_dict(d) for d in data]


def _run(spec: str, scenario: dict[str, Any], preset: str, index: int) -> dict[str, Any]:
    from agents.registry import display_name, make_controller
    from experiments.evaluate import run_episode

    info = run_episode(make_controller(spec, preset), Scenario.from_dict(scenario), preset, seed=index)
    return record(display_name(spec), scenario, info["metrics"], info["objective"])


def _iqr(x: np.ndarray) -> tuple[float, float, float]:
    # with infinite entries (never settled) interpolation would give inf - inf: take order statistics
    method = "linear" if np.all(np.isfinite(x)) else "nearest"
    q1, med, q3 = np.percentile(x, [25, 50, 75], method=method)
    return float(med), float(q1), float(q3)


def report(records: Sequence[dict[str, Any]]) -> str:
    names = list(dict.fromkeys(r["controller"] for r in records))
    keys = (*METRIC_KEYS[:8], "rise_time_10_90_s", "iae")
    lines = [
        "| controller | runs | objective median [IQR] | settled | "
        + " | ".join(f"{k} median [IQR]" for k in keys)
        + " |",
        "|---|---|---|---|" + "---|" * len(keys),
    ]
    for name in names:
        rs = [r for r in records if r["controller"] == name]
        j = np.array([r["objective"] for r in rs])
        settled = np.mean([math.isfinite(r["metrics"]["settling_time_s"]) for r in rs])
        cells = [f"{name}", str(len(rs)), "{:.4g} [{:.4g}, {:.4g}]".format(*_iqr(j)), f"{settled:.0%}"]
        for k in keys:
            v = np.array([r["metrics"][k] for r in rs], dtype=float)
            cells.append("{:.4g} [{:.4g}, {:.4g}]".format(*_iqr(v)))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table1_layout(records: Sequence[dict[str, Any]], scenarios: Sequence[Scenario]) -> str:
    """Metric rows, one column per (scenario, controller): the paper's Table 1, for every controller."""
    names = list(dict.fromkeys(r["controller"] for r in records))
    cols = [(i, n) for i in range(len(scenarios)) for n in names]
    by = {(i, n): r for n in names for i, r in enumerate(r for r in records if r["controller"] == n)}
    head = "| metric | " + " | ".join(f"{scenarios[i].name or f's{i}'} {n}" for i, n in cols) + " |"
    lines = [head, "|---|" + "---|" * len(cols)]
    for k in (*METRIC_KEYS[:8], "objective"):
        vals = [by[c]["objective"] if k == "objective" else by[c]["metrics"][k] for c in cols]
        lines.append(f"| {k} | " + " | ".join(f"{float(v):.4g}" for v in vals) + " |")
    return "\n".join(lines)


def run(
    controllers: Sequence[str],
    scenarios: Sequence[Scenario],
    preset: str,
    out: str | os.PathLike[str],
    *,
    workers: int | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    from joblib import Parallel, delayed

    from agents.registry import display_name, make_controller

    for spec in controllers:  # fail fast on a bad name or artifact
        make_controller(spec, preset)
    tasks = [(c, s.to_dict(), i) for c in controllers for i, s in enumerate(scenarios)]
    w = workers or os.cpu_count() or 1
    par = Parallel(n_jobs=w, backend="loky" if w > 1 else "sequential", return_as="generator")
    it = par(delayed(_run)(c, s, preset, i) for c, s, i in tasks)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=len(tasks), unit="run", desc="bench")
    recs = list(it)
    out = Path(out)
    write_records(out / "results.json", recs)
    cols = ["controller", "scenario", "objective", *METRIC_KEYS]
    rows = [",".join(cols)]
    for r in recs:
        sc = json.dumps(r["scenario"], sort_keys=True).replace('"', "'")
        rows.append(
            ",".join(
                [r["controller"], f'"{sc}"', repr(r["objective"])]
                + [repr(float(r["metrics"][k])) for k in METRIC_KEYS]
            )
        )
    atomic_write_text(out / "results.csv", "\n".join(rows) + "\n")
    md = [f"# dcmotor bench ({len(scenarios)} scenarios, preset `{preset}`)", "", report(recs), ""]
    if len(scenarios) <= MAX_FIGURES:
        md += ["## Per scenario (the paper's Table 1 layout)", "", table1_layout(recs, scenarios), ""]
    if len(scenarios) <= MAX_FIGURES:  # per-scenario overlays of all controllers, as the paper's figures
        from experiments.evaluate import run_episode
        from experiments.reproduce import figure

        for i, sc in enumerate(scenarios):
            runs = {
                display_name(c): run_episode(make_controller(c, preset), sc, preset, seed=i)
                for c in controllers
            }
            figure(out / f"scenario{i}.png", sc.name or f"scenario {i}", sc, preset, runs)
            md.append(f"![scenario {i}](scenario{i}.png)")
        md.append("")
    atomic_write_text(out / "report.md", "\n".join(md))
    print("\n".join(md))
    return recs
