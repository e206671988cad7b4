"""``dcmotor bench``: controllers on scenarios through the evaluation harness, with summaries that show the
distribution (docs/metrics.md, "Comparing controllers").

    dcmotor bench --controllers fixed,ga-oracle,lstm,mine=lstm=runs/x --scenarios heldout:200:7 --out DIR

Writes DIR/results.json (strict JSON records), DIR/results.csv, DIR/report.md (the run's provenance,
ratio summaries per controller and scenario kind, metric medians, for up to 5 scenarios the paper's
Table 1 layout and one figure per scenario, ``figure_name``), DIR/profile.png (the Dolan-More performance
profile) and prints the summary in 100 columns. A scenario's index N (the report's ``#N``) is the
``scenario`` column of results.csv. One run at a time per DIR (``folder_lock``). The reference J_ref of
the ratios is ``--reference LABEL`` when given, else the scenario file's ``reference_objective`` when it
has one, else the ``ga-oracle`` of the run. ``--references schedule,time-optimal`` adds the ratios to two
more yardsticks (``REFERENCES``): the schedule oracle (``agents.schedule``: per scenario, the best gain
schedule at the decision rate, started from the run's ga-oracle gains when it has one) and the
time-optimal transfer within the drive's limits (``dcmotor_env.bounds``, on the scenarios where it is
defined).
"""

from __future__ import annotations

import json
import math
import platform
import re
import unicodedata
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import dcmotor_env
from agents.registry import ControllerSpec, parse_specs
from dcmotor_env.batch import check_speeds
from dcmotor_env.evaluation import Run, by_controller, evaluate
from dcmotor_env.files import atomic_write_text, folder_lock, loads_strict, output_folder
from dcmotor_env.metrics import METRIC_KEYS
from dcmotor_env.params import PlantConfig, get_preset
from dcmotor_env.scenario import SETPOINT_RANGE_RPM, Scenario, load_steps, random_profiles
from experiments import summary as sm
from experiments.records import dumps, write_csv, write_records

MAX_FIGURES = 5
MAX_HELDOUT = 100_000
REFERENCE_KEY = "reference_objective"


#: the extra yardsticks ``--references`` adds (J / J_schedule, J / J_time-optimal per controller)
REFERENCES = ("schedule", "time-optimal")
REFERENCE_TITLES = {
    "schedule": "the schedule oracle (`agents.schedule`: the best gain schedule per scenario, 3 gain sets"
    " after each set-point change)",
    "time-optimal": "the time-optimal transfer within the drive's limits (`dcmotor_env.bounds`, perfect"
    " state, no overshoot; eq. 21 of that trajectory, on the scenarios where it is defined)",
}

#: the files a bench writes into --out (beside its figures)
OUTPUTS = ("results.json", "results.csv", "summary.json", "report.md")
#: the per-scenario figures bench writes (``figure_name``), and the ``scenarioN.png`` of earlier versions:
#: a reused --out loses those of scenarios the new report does not show
FIGURE_NAME = re.compile(r"scenario-[0-9]{3,}-[a-z0-9-]+\.png|scenario[0-9]+\.png")
#: the longest slug of a figure name
SLUG_CHARS = 40


@dataclass(frozen=True)
class ScenarioSet:
    """Scenarios with where they came from and, optionally, a reference objective for each."""

    scenarios: list[Scenario]
    source: str
    reference: list[float] | None = None


def _range(text: str) -> tuple[float, float]:
    """``LO-HI`` as two numbers; the separator is the first ``-`` after which both sides parse, so that
    ``-5-60`` and ``1e-1-60`` read as (-5, 60) and (0.1, 60). ValueError if there is none."""
    for k in (i for i, c in enumerate(text) if c == "-" and i > 0):
        try:
            return float(text[:k]), float(text[k + 1 :])
        except ValueError:
            continue
    raise ValueError(text)


def parse_scenarios(spec: str) -> ScenarioSet:
    """``trials`` | ``heldout:N:SEED[:LO-HI]`` | ``profiles:N:SEED`` | ``load-steps:N:SEED`` | a JSON file
    of scenario dicts (each may carry ``reference_objective``, a J_ref for the ratio summaries)."""
    if spec == "trials":
        return ScenarioSet([Scenario.trial(k) for k in (1, 2, 3)], "trials (the paper's Trials 1-3)")
    for prefix, make, what in (
        ("profiles", random_profiles, "3-segment set-point and load profiles, 0.5 s each"),
        ("load-steps", load_steps, "a set-point step, then a load step at 0.4-1.1 s"),
    ):
        if not spec.startswith(prefix + ":"):
            continue
        parts = spec.split(":")[1:]
        try:
            n, seed = (int(x) for x in parts)
        except ValueError:
            raise ValueError(
                f"--scenarios {spec!r}: use {prefix}:N:SEED with integers N >= 1, SEED >= 0 ({what})"
            ) from None
        if not (1 <= n <= MAX_HELDOUT and seed >= 0):
            raise ValueError(
                f"--scenarios {spec!r}: {prefix}:N:SEED needs 1 <= N <= {MAX_HELDOUT}, SEED >= 0"
            )
        return ScenarioSet(make(n, seed), f"{spec} ({make.__name__}({n}, {seed}))")
    if spec.startswith("heldout:"):
        parts = spec.split(":")
        try:
            if len(parts) not in (3, 4):
                raise ValueError
            n, seed = int(parts[1]), int(parts[2])
            lo, hi = _range(parts[3]) if len(parts) == 4 else SETPOINT_RANGE_RPM
        except ValueError:
            raise ValueError(
                f"--scenarios {spec!r}: use heldout:N:SEED with integers N >= 1, SEED >= 0, optionally"
                " :LO-HI, a set-point range in rpm (heldout:200:7:0-60)"
            ) from None
        if n < 1 or seed < 0 or n > MAX_HELDOUT:
            raise ValueError(f"--scenarios {spec!r}: heldout:N:SEED needs 1 <= N <= {MAX_HELDOUT}, SEED >= 0")
        try:
            scs = Scenario.heldout(n, seed, (lo, hi))
        except ValueError as e:
            raise ValueError(f"--scenarios {spec!r}: {e}") from None
        sp_arg = f", setpoint_range_rpm=({lo!r}, {hi!r})" if len(parts) == 4 else ""
        return ScenarioSet(scs, f"{spec} (Scenario.heldout({n}, {seed}{sp_arg}))")
    path = Path(spec)
    try:
        is_file = path.is_file()
    except OSError as e:  # e.g. a name too long for the file system
        raise ValueError(f"--scenarios {spec[:80]!r}...: not a readable file ({e.strerror or e})") from None
    if not is_file:
        raise ValueError(
            f"--scenarios {spec!r}: not 'trials', 'heldout:N:SEED[:LO-HI]', 'profiles:N:SEED',"
            " 'load-steps:N:SEED' or an existing JSON file"
        )
    try:
        data = loads_strict(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ValueError(f"--scenarios {spec}: not readable JSON ({e})") from None
    if isinstance(data, dict):
        data = [data]
    if not isinstance(data, list) or not data or not all(isinstance(d, dict) for d in data):
        raise ValueError(f"--scenarios {spec}: must hold a scenario object or a non-empty list of them")
    refs = [d.get(REFERENCE_KEY) for d in data]
    scs = []
    for i, d in enumerate(data):
        try:
            scs.append(Scenario.from_dict({k: v for k, v in d.items() if k != REFERENCE_KEY}))
        except ValueError as e:
            raise ValueError(f"--scenarios {spec}: entry {i}: {e}") from None
    if all(r is None for r in refs):
        return ScenarioSet(scs, str(path))
    bad = [
        i
        for i, r in enumerate(refs)
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not (math.isfinite(r) and r > 0)
    ]
    if bad:
        raise ValueError(
            f"--scenarios {spec}: {REFERENCE_KEY} must be a finite number > 0 in every entry (entry {bad[0]})"
        )
    return ScenarioSet(scs, str(path), [float(r) for r in refs if r is not None])


def artifact(ctrl: Any) -> dict[str, Any]:
    """What a controller was made from: its artifact path and hash, or its settings."""
    meta = getattr(ctrl, "meta", None) or {}
    out: dict[str, Any] = {"class": f"{type(ctrl).__module__}.{type(ctrl).__qualname__}"}
    if getattr(ctrl, "path", None) is not None:
        out["path"] = str(ctrl.path)
    for key in ("weights_sha256", "sha256"):
        if key in meta:
            out["sha256"] = meta[key]
    if hasattr(ctrl, "gains") and isinstance(ctrl.gains, np.ndarray):
        out["gains"] = [float(g) for g in ctrl.gains]
    if hasattr(ctrl, "config") and hasattr(ctrl.config, "to_dict"):
        out["config"] = ctrl.config.to_dict()
    if getattr(ctrl, "guard", None) is not None:  # the same weights decide otherwise with it
        out["guard"] = ctrl.guard.to_dict()
    return out


def reference_of(
    runs: Sequence[Run], sset: ScenarioSet, reference: str | None
) -> tuple[np.ndarray | None, str | None]:
    """J_ref per scenario and its name: the file's, ``reference`` (a label), or the run's ga-oracle."""
    groups = by_controller(runs)
    if reference is not None:  # an explicit choice wins
        if reference not in groups:
            raise ValueError(
                f"--reference {reference!r}: not a controller label of this run ({list(groups)})"
            )
        return np.array([r.objective for r in groups[reference]]), f"`{reference}`"
    if sset.reference is not None:
        return np.array(sset.reference), f"the scenario file's {REFERENCE_KEY}"
    oracle = [label for label, rs in groups.items() if rs[0].spec == "ga-oracle"]
    if oracle:
        return np.array([r.objective for r in groups[oracle[0]]]), f"`{oracle[0]}`"
    return None, None


def check_references(names: Sequence[str]) -> tuple[str, ...]:
    out = tuple(dict.fromkeys(names))
    bad = [n for n in out if n not in REFERENCES]
    if bad:
        raise ValueError(f"--references {','.join(bad)}: must be among {', '.join(REFERENCES)}")
    return out


def extra_references(
    names: Sequence[str],
    runs: Sequence[Run],
    scenarios: Sequence[Scenario],
    plant: PlantConfig,
    seed: int,
    constant_gains: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """J per scenario of each yardstick in ``names`` (NaN where it is undefined). The schedule search
    starts from ``constant_gains`` (N, 3), by default the run's ``ga-oracle`` gains if it has one (else
    the GA oracle is tuned for it)."""
    out: dict[str, np.ndarray] = {}
    scs = list(scenarios)
    if "schedule" in names:
        from agents.schedule import tune_schedules

        oracle = [rs for rs in by_controller(runs).values() if rs[0].spec == "ga-oracle"]
        start = constant_gains
        if start is None and oracle:
            start = np.array([r.gains[0] for r in oracle[0]])
        j = np.empty(len(scs))
        groups: dict[float, list[int]] = {}
        for i, s in enumerate(scs):  # searched together by duration; a result depends on its own seed only
            groups.setdefault(s.duration_s, []).append(i)
        for idx in groups.values():
            res = tune_schedules(
                [scs[i] for i in idx],
                plant,
                constant_gains=None if start is None else start[idx],
                seeds=[np.random.SeedSequence([seed, 17, i]) for i in idx],
            )
            j[idx] = [r.objective for r in res]
        out["schedule"] = j
    if "time-optimal" in names:
        from dcmotor_env.bounds import time_optimal_objectives

        out["time-optimal"] = time_optimal_objectives(scs, plant)
    return out


def reference_summaries(runs: Sequence[Run], refs: dict[str, np.ndarray]) -> dict[str, Any]:
    """``{name: summary}`` of every controller's J / J_name over the scenarios where J_name is defined."""
    out: dict[str, Any] = {}
    groups = by_controller(runs)
    for name, j in refs.items():
        keep = np.isfinite(j)
        sub = [r for rs in groups.values() for r, k in zip(rs, keep, strict=True) if k]
        out[name] = {"n_defined": int(keep.sum()), "controllers": sm.summarize(sub, j[keep]) if sub else {}}
    return out


def table1_layout(runs: Sequence[Run]) -> str:
    """Metric rows, one column per (scenario, controller): the paper's Table 1, for every controller."""
    groups = by_controller(runs)
    names = list(groups)
    n_sc = len(next(iter(groups.values())))
    cols = [(i, n) for i in range(n_sc) for n in names]
    head = (
        "| metric | "
        + " | ".join(
            f"{sm.md_cell(groups[n][i].scenario.name or f's{i}')} `{sm.md_cell(n, code=True)}`"
            for i, n in cols
        )
        + " |"
    )
    lines = [head, "|---|" + "---|" * len(cols)]
    for k in (*METRIC_KEYS[:8], "objective"):
        vals = [groups[n][i].objective if k == "objective" else groups[n][i].metrics[k] for i, n in cols]
        lines.append(f"| {k} | " + " | ".join(f"{float(v):.4g}" for v in vals) + " |")
    return "\n".join(lines)


def _slug(text: str) -> str:
    """Lower-case ASCII letters and digits joined by ``-``: safe in a file name and a Markdown link."""
    ascii_text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode()
    return re.sub(r"[^a-z0-9]+", "-", ascii_text.lower()).strip("-")[:SLUG_CHARS].strip("-")


def _rpm(x: float) -> str:
    r = round(x)
    return f"m{-r}" if r < 0 else str(r)  # a '-' sign would read as a separator


def figure_name(sc: Scenario, index: int) -> str:
    """``scenario-067-step-200-1000rpm.png``: the report's ``#67`` and a slug of the scenario (its name,
    else its speeds), the same for the same scenario and index; at most ``SLUG_CHARS`` slug characters."""
    slug = _slug(sc.name or "")
    if not slug:
        sp = sc.setpoint_profile
        if len(sp) == 1:
            slug = f"step-{_rpm(sc.omega0_rpm)}-{_rpm(sp[0][1])}rpm"
            slug += "-load-profile" if len(sc.load_profile) > 1 else ""
        else:
            slug = f"profile-{len(sp)}seg-from-{_rpm(sc.omega0_rpm)}rpm"
    return f"scenario-{index:03d}-{slug}.png"


def write_results_csv(path: Path, runs: Sequence[Run]) -> None:
    """``records.write_csv`` of the runs with a first column ``scenario``: the scenario's index N, the
    report's ``#N`` (``summary.describe``), so a worst case named there is found in the CSV."""
    seen: dict[str, int] = {}
    index = []
    for r in runs:  # the position among the controller's runs, as summary.summarize counts them
        index.append(seen.get(r.controller, 0))
        seen[r.controller] = index[-1] + 1
    write_csv(path, [r.record() for r in runs], scenario_index=index)


def mismatch_lines(specs: Sequence[ControllerSpec], ctrls: Sequence[Any]) -> list[str]:
    """A report's line for each learned controller that ran on another plant than the one it was made for
    (``--allow-plant-mismatch``; without it such a controller is refused before any run)."""
    from dcmotor_env.params import describe_differences

    return [
        f"- **plant mismatch** (run with --allow-plant-mismatch): `{s.label}` was made for another plant:"
        f" {describe_differences(c.plant_mismatch, 'here', 'in the artifact')}"
        for s, c in zip(specs, ctrls, strict=True)
        if getattr(c, "plant_mismatch", None)
    ]


def provenance(
    specs: Sequence[ControllerSpec], ctrls: Sequence[Any], source: str, plant: PlantConfig, seed: int
) -> list[str]:
    arts = [
        f"- `{s.label}` = `{s.spec}`: " + json.dumps(artifact(c), sort_keys=True)
        for s, c in zip(specs, ctrls, strict=True)
    ]
    return [
        *mismatch_lines(specs, ctrls),
        f"- scenarios: {source}",
        f"- plant `{plant.name}`: `{json.dumps(plant.to_dict(), sort_keys=True, default=str)}`",
        f"- seed {seed} (every run: env.reset(seed) and controller.reset(seed))",
        f"- dcmotor-pid {dcmotor_env.__version__}, Python {platform.python_version()},"
        f" numpy {np.__version__}",
        "- controllers:",
        *arts,
    ]


def run(
    controllers: Sequence[str | ControllerSpec],
    scenarios: ScenarioSet | Sequence[Scenario],
    preset: str | PlantConfig = "paper",
    out: str | Path = "runs/bench",
    *,
    workers: int | None = None,
    progress: bool = True,
    seed: int = 0,
    reference: str | None = None,
    references: Sequence[str] = (),
    allow_plant_mismatch: bool = False,
) -> list[Run]:
    """Evaluate, write results.json / results.csv / report.md / figures into ``out``; returns the runs.
    ``preset``: a preset name or a ``PlantConfig`` (``--plant FILE``). ``references``: extra yardsticks
    among ``REFERENCES``. ``allow_plant_mismatch``: run learned artifacts made for another plant (the
    report says which, and in which fields); else they are refused."""
    from dataclasses import replace

    specs_l = [replace(s, allow_plant_mismatch=allow_plant_mismatch) for s in parse_specs(controllers)]
    extra = check_references(references)
    sset = (
        scenarios if isinstance(scenarios, ScenarioSet) else ScenarioSet(list(scenarios), "given scenarios")
    )
    plant = get_preset(preset)
    for i, sc in enumerate(sset.scenarios):  # here, naming the entry, not in the first controller's reset
        try:
            check_speeds(sc, plant)
        except ValueError as e:
            raise ValueError(f"--scenarios {sset.source}: entry {i}: {e}") from None
    ctrls = [s.build(plant) for s in specs_l]  # fail fast on a bad name or artifact, and note the hashes
    if reference is not None and reference not in [s.label for s in specs_l]:
        raise ValueError(f"--reference {reference!r}: not a controller label of this run")
    out = output_folder(out)
    # one writer per --out, from before the runs: two benches on one folder mixed their files (#33)
    with folder_lock(out):
        return _evaluate_and_write(
            specs_l, ctrls, sset, plant, out, workers, progress, seed, reference, extra
        )


def _evaluate_and_write(
    specs_l: Sequence[ControllerSpec],
    ctrls: Sequence[Any],
    sset: ScenarioSet,
    plant: PlantConfig,
    out: Path,
    workers: int | None,
    progress: bool,
    seed: int,
    reference: str | None,
    extra: Sequence[str],
) -> list[Run]:
    """``run`` once ``out`` is locked."""
    from experiments.figures import performance_profile_figure, scenario_figure

    src = Path(sset.source)
    for name in OUTPUTS:  # the records would replace the scenarios they came from
        if (out / name).is_file() and src.is_file() and src.samefile(out / name):
            raise ValueError(f"--scenarios {src}: is the run's output {name} in --out {out}; copy it first")
    runs = evaluate(specs_l, sset.scenarios, plant, seed=seed, workers=workers, progress=progress)
    n = len(sset.scenarios)
    figures = [figure_name(sc, i) for i, sc in enumerate(sset.scenarios)] if n <= MAX_FIGURES else []
    if (out / "report.md").is_file():  # an earlier report's figures of other scenarios, in a reused --out
        for old in out.iterdir():
            if FIGURE_NAME.fullmatch(old.name) and old.name not in figures and old.is_file():
                old.unlink()
    recs = [r.record() for r in runs]
    write_records(out / "results.json", recs)
    write_results_csv(out / "results.csv", runs)
    ref, ref_name = reference_of(runs, sset, reference)
    summ = sm.summarize(runs, ref)
    refs = reference_summaries(runs, extra_references(extra, runs, sset.scenarios, plant, seed))
    body: dict[str, Any] = {"reference": ref_name, "controllers": summ}
    if refs:
        body["references"] = {k: {"title": REFERENCE_TITLES[k], **v} for k, v in refs.items()}
    atomic_write_text(out / "summary.json", dumps(body))
    groups = by_controller(runs)
    performance_profile_figure(
        out / "profile.png",
        {k: [max(r.objective, sm.J_FLOOR) for r in v] for k, v in groups.items()},  # J = 0 is possible
        f"Performance profile: {sset.source.split(' (')[0]}, preset {plant.name}",
    )
    md = [
        f"# dcmotor bench: {n} scenarios, preset `{plant.name}`",
        "",
        *provenance(specs_l, ctrls, sset.source, plant, seed),
        "",
        "Scenario `#N` is row `scenario` = N of results.csv (the N-th scenario, from 0).",
        "",
        "## Objective (eq. 21) against the reference, per scenario kind",
        "",
        sm.markdown_tables(summ, ref_name),
        "",
        *[
            line
            for k, v in refs.items()
            for line in (
                f"## Against {REFERENCE_TITLES[k].split(' (')[0]}",
                "",
                f"{v['n_defined']} of {n} scenarios.",
                "",
                sm.markdown_tables(v["controllers"], REFERENCE_TITLES[k]) if v["controllers"] else "-",
                "",
            )
        ],
        "## Performance profile (Dolan & More 2002)",
        "",
        "For each controller, the share of scenarios on which its J is within tau times the best J of any",
        "controller in this run on that scenario.",
        "",
        "![performance profile](profile.png)",
        "",
        "## Peak voltage and current",
        "",
        sm.drive_table(runs),
        "",
        "## Metrics: median [IQR] (docs/metrics.md)",
        "",
        sm.metric_table(runs, (*METRIC_KEYS[:8], "rise_time_10_90_s", "iae")),
        "",
    ]
    if figures:
        md += ["## Per scenario (the paper's Table 1 layout)", "", table1_layout(runs), ""]
        for i, (sc, fig) in enumerate(zip(sset.scenarios, figures, strict=True)):
            title = sm.describe(sc.to_dict(), i)  # the #N of the tables above
            scenario_figure(out / fig, sc, plant, {k: v[i].gains for k, v in groups.items()}, title)
            md.append(f"![{sm.md_cell(title).replace('[', '(').replace(']', ')')}]({fig})")
        md.append("")
        said = f"drew {n} per-scenario figures: {', '.join(figures)}"
    else:  # said, or a reader looks for figures the report never had
        said = (
            f"drew no per-scenario figures: bench draws them for at most {MAX_FIGURES} scenarios and this"
            f" run has {n} (no flag changes that); to see some, give their `scenario` objects from"
            f" results.json (#N is row `scenario` N of results.csv) as --scenarios FILE.json"
        )
        md += [f"No per-scenario figures: {said.split(': ', 1)[1]}.", ""]
    atomic_write_text(out / "report.md", "\n".join(md))
    print(sm.terminal_table(summ, ref_name))
    for k, v in refs.items():
        print(f"\nagainst the {k} reference ({v['n_defined']} of {n} scenarios where it is defined):")
        print(sm.terminal_table(v["controllers"], k).split("\nJ/ref:")[0] if v["controllers"] else "-")
    print(said)
    print(f"wrote {out / 'results.json'}, results.csv, report.md, profile.png")
    return runs
