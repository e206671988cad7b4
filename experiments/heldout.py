"""Held-out closed-loop quality of controllers on a label dataset's test conditions.

    dcmotor heldout --data data/paper-1000 [--controllers lstm,ann,ppo,sac] [--n-fit 100]

The held-out conditions are the dataset's test split (never used for training or model selection). The
reference J_ref is the GA oracle's objective from the labels (constant gains tuned on each test
condition itself). Rows: the best single fixed-gain PID (the one gain set, among the GA labels of the
training conditions, with the lowest median objective on ``--n-fit`` training conditions) and the given
controllers in closed loop, all through the evaluation harness, summarised by ``experiments.summary``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np

from agents.dataset import CONDITION_HASH, METRIC_NAMES, DatasetError, LabelDataset, condition_hashes
from agents.registry import ControllerSpec, parse_specs
from dcmotor_env import simulate
from dcmotor_env.evaluation import Run, evaluate
from dcmotor_env.files import atomic_write_text, folder_lock, output_folder
from dcmotor_env.metrics import DIVERGENCE_PENALTY
from experiments import summary as sm
from experiments.records import dumps


def best_fixed_gains(ds: LabelDataset, train: np.ndarray, n_fit: int, seed: int = 0) -> np.ndarray:
    """Among the training labels' gains, the set with the lowest median objective on ``n_fit`` training
    conditions (a selection on training data only)."""
    rng = np.random.default_rng(seed)
    fit = rng.choice(train, size=min(n_fit, train.size), replace=False)
    cands = ds.gains[train]
    scs = ds.scenarios(fit)
    scores = np.empty(len(cands))
    for k, g in enumerate(cands):
        r = simulate(
            scs,
            np.tile(g, (len(scs), 1)),
            preset=ds.plant,
            batch=True,
            record="none",
            features=False,
            stats="objective",
        )
        scores[k] = np.median(r.objective)
    return np.asarray(cands[int(np.argmin(scores))])


def training_overlap(meta: dict[str, Any], ds: LabelDataset, test: np.ndarray) -> int | None:
    """How many of ``ds``'s conditions ``test`` a checkpoint (``meta``) was trained or selected on. A
    checkpoint records the hashes of those conditions (``training_conditions``,
    ``agents.dataset.condition_hashes``; hashed with its other fields, so an edit is refused), which
    settles it in any dataset. One of an earlier version records only its dataset's path and split: that
    dataset is read from the path, and None means it is not there (nothing to check against)."""
    rec = meta.get("training_conditions")
    if rec is not None:
        hashes = rec.get("sha256_16") if isinstance(rec, dict) else None
        if (
            not isinstance(rec, dict)
            or rec.get("hash") != CONDITION_HASH
            or not isinstance(hashes, list)
            or not all(isinstance(h, str) for h in hashes)
        ):
            raise ValueError(
                f"training_conditions = {rec!r:.80}: must be {{'hash': {CONDITION_HASH!r}, 'sha256_16':"
                " [hex strings]}"
            )
        seen_hashes = set(hashes)
        return sum(h in seen_hashes for h in condition_hashes(ds.conditions[test]))
    ds_rec, sp = meta.get("dataset") or {}, meta.get("split") or {}
    try:
        # the usual case is the dataset being tested: it is loaded already
        same = Path(ds_rec["path"]).resolve() == ds.root.resolve()
        tds = ds if same else LabelDataset.load(ds_rec["path"])
        n = int(sp["n_train"]) + int(sp["n_val"]) + int(sp["n_test"])
        if len(tds) != n:
            return None
        train = tds.split(int(sp["seed"]), float(sp["test_fraction"])).train
    except (KeyError, TypeError, ValueError, OSError, DatasetError):
        return None
    seen = {tuple(c) for c in tds.conditions[train].tolist()}
    return sum(tuple(c) in seen for c in ds.conditions[test].tolist())


def run(
    data: str | Path,
    controllers: list[str],
    *,
    n_fit: int = 100,
    split_seed: int = 0,
    workers: int | None = None,
    out: str | Path | None = None,
    progress: bool = False,
    references: Sequence[str] = (),
    allow_plant_mismatch: bool = False,
) -> dict[str, dict[str, dict[str, object]]]:
    """The controllers' ratio summaries on the dataset's test conditions against its GA labels (and,
    with ``references``, against the extra yardsticks of ``experiments.bench.REFERENCES``), on the plant
    the dataset records. ``allow_plant_mismatch``: run learned artifacts made for another plant (the
    report names them and the fields); else they are refused."""
    from dataclasses import replace

    from experiments.bench import (
        REFERENCE_TITLES,
        check_references,
        extra_references,
        mismatch_lines,
        reference_summaries,
    )

    extra = check_references(references)
    for flag, val, lo in (("--n-fit", n_fit, 1), ("--split-seed", split_seed, 0)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
            raise ValueError(f"{flag} {val!r}: must be an int >= {lo}")
    ds = LabelDataset.load(data)
    out_dir = output_folder(out) if out is not None else None  # before any work
    # one writer per folder: a second run on --out is refused
    with folder_lock(out_dir) if out_dir is not None else nullcontext():
        split = ds.split(split_seed)
        test = split.test
        scs = ds.scenarios(test)
        g = best_fixed_gains(ds, split.train, n_fit)
        # the gains exactly (repr), not rounded to 6 digits: heldout.json records these
        fixed = ControllerSpec("fixed-best", "fixed", ",".join(repr(float(x)) for x in g))
        specs = [
            fixed,
            *(replace(s, allow_plant_mismatch=allow_plant_mismatch) for s in parse_specs(controllers)),
        ]
        built = [s.build(ds.plant) for s in specs]  # a refused artifact stops here, before any run
        for spec, ctrl in zip(specs, built, strict=True):
            if spec.name not in ("lstm", "ann", "phase"):
                continue
            meta = ctrl.meta
            k = training_overlap(meta, ds, test)
            rec_path = (meta.get("dataset") or {}).get("path")
            if k is None:
                print(
                    f"note: {spec.label}: its training dataset ({rec_path}) is not there, so whether it"
                    " saw these test conditions is not checked"
                )
            elif k:
                raise ValueError(
                    f"--controllers {spec.label}: {k} of the {len(test)} test conditions of {data} (split"
                    f" seed {split_seed}) are conditions its checkpoint was trained or selected on (dataset"
                    f" {rec_path}); its figures would not be held out: use that dataset's split or a"
                    " dataset labelled with another --seed"
                )
        runs: list[Run] = evaluate(specs, scs, ds.plant, workers=workers, progress=progress)
        ref = ds.arrays["objective"][test]
        plant = ds.plant
        oracle = [  # the labels' own runs: the GA's gains, held constant on each condition
            Run(
                "ga-oracle",
                "labels",
                sc,
                0,
                {
                    **{k: float(ds.metric(k)[i]) for k in METRIC_NAMES},
                    "diverged": bool(j >= DIVERGENCE_PENALTY),
                },
                float(j),
                np.tile(ds.gains[i], (sc.grid(plant)[0], 1)),
            )
            for i, sc, j in zip(test, scs, ref, strict=True)
        ]
        summ = sm.summarize(oracle + runs, ref)
        # the schedule search starts from the labels' gains (the GA oracle of these conditions)
        refs = reference_summaries(
            oracle + runs, extra_references(extra, runs, scs, plant, 0, constant_gains=ds.gains[test])
        )
        print(f"held-out: {len(test)} test conditions of {data}; best single fixed gains {fixed.arg}")
        print(sm.terminal_table(summ, "the GA labels"))
        stated = mismatch_lines(specs, built)
        for line in stated:
            print(f"note: {line[2:]}")
        md = [*stated, *([""] if stated else []), sm.markdown_tables(summ, "the GA labels"), ""]
        for name, v in refs.items():
            print(
                f"\nagainst the {name} reference ({v['n_defined']} of {len(test)} conditions where defined):"
            )
            print(sm.terminal_table(v["controllers"], name).split("\nJ/ref:")[0] if v["controllers"] else "-")
            md += [
                f"## Against {REFERENCE_TITLES[name].split(' (')[0]}",
                "",
                f"{v['n_defined']} of {len(test)} conditions.",
                "",
                sm.markdown_tables(v["controllers"], REFERENCE_TITLES[name]) if v["controllers"] else "-",
                "",
            ]
        if out_dir is not None:
            body: dict[str, Any] = {"fixed_gains": g, "controllers": summ}
            if refs:
                body["references"] = {k: {"title": REFERENCE_TITLES[k], **v} for k, v in refs.items()}
            atomic_write_text(out_dir / "heldout.json", dumps(body))
            atomic_write_text(out_dir / "heldout.md", "\n".join(md))
        return summ


def main(argv: list[str] | None = None) -> dict[str, dict[str, dict[str, object]]]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--controllers", default="lstm,ann")
    ap.add_argument("--n-fit", type=int, default=100)
    ap.add_argument("--split-seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    return run(args.data, [args.controllers], n_fit=args.n_fit, split_seed=args.split_seed, out=args.out)


if __name__ == "__main__":
    main()
