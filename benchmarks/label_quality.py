"""Label quality: how close the labeller's constant gains come to the optimum of constant gains.

    python -m benchmarks.label_quality [--n 100] [--seed 777] [--preset paper|realistic] [--cache DIR]
                                        [--de-seeds 2] [--engine vectorized] [--reference stable|any]
                                        [--no-library] [--allow-unstable]

For ``--n`` random paper-range conditions (condition i of a ``dcmotor label --seed SEED`` dataset, with
the labeller's own per-condition seed), the labeller's objective J_label is compared with J_best, the
result of an independent optimiser on the same objective and search space: the best of two runs of
scipy's differential evolution from independent seeds (population 90, 300 generations, no early stop,
Sobol start) followed by Nelder-Mead from its best point; by default over the gains whose closed loop is
stable (on a plant without limits: an unstable loop that has not yet diverged at the horizon is no
controller; docs/model.md, "Closed-loop stability of constant gains"), with ``--reference any`` over the
whole box. Prints the geometric mean of J_label / J_best, the share within 1.10x, the worst ratio and its
condition, split into upward and downward steps, the labeller's time per condition and how many labels
have an unstable loop. The reference is slow (about 1.5 s per condition on one core of the machine of the
README's speed table); ``--cache`` keeps it between runs.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from agents.dataset import LabelConfig, condition
from agents.de import DE_SEEDS, reference_many
from agents.ga import GAConfig, labeller, tune_many
from dcmotor_env.actions import ActionMap
from dcmotor_env.evaluation import scenario_kind
from dcmotor_env.files import atomic_write_text, loads_strict
from dcmotor_env.params import get_preset
from dcmotor_env.plant import limits_free, unstable_count
from dcmotor_env.scenario import Scenario
from experiments.summary import ratio_figures


def reference(
    n: int,
    seed: int,
    preset: str = "paper",
    *,
    workers: int = 2,
    cache: str | Path | None = None,
    stable_only: bool = True,
    de_seeds: int = DE_SEEDS,
) -> tuple[list[Scenario], np.ndarray, np.ndarray]:
    """Conditions 0..n-1 of a ``--seed SEED`` dataset, and J_best with its gains (cached in ``cache``):
    the best of ``de_seeds`` differential-evolution runs, polished."""
    duration_s = LabelConfig(n=n, seed=seed, preset=preset).duration_s
    scs = [condition(seed, i, duration_s)[0] for i in range(n)]
    kind = "stable-" if stable_only and limits_free(get_preset(preset)) else ""
    tag = "" if de_seeds == 1 else f"-de{de_seeds}"  # one run: the name the caches of one run had
    cache_file = Path(cache) / f"reference-{preset}-{kind}{seed}-{n}{tag}.json" if cache is not None else None
    if cache_file is not None and cache_file.exists():
        try:
            d = loads_strict(cache_file.read_text())
            j, g = np.asarray(d["objective"], dtype=float), np.asarray(d["gains"], dtype=float)
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"--cache {cache_file}: unreadable ({e}); delete it to recompute") from None
        if j.shape != (n,) or g.shape != (n, 3) or not (np.all(np.isfinite(j)) and np.all(np.isfinite(g))):
            # one entry per condition, or a figure would silently pair a reference with another condition
            raise ValueError(
                f"--cache {cache_file}: holds objectives of shape {j.shape} and gains {g.shape}, not ({n},)"
                f" and ({n}, 3) finite numbers; delete it to recompute"
            )
        return scs, j, g
    t1 = time.perf_counter()
    ref = reference_many(scs, get_preset(preset), workers, stable_only, de_seeds)
    print(f"reference (differential evolution + Nelder-Mead): {time.perf_counter() - t1:.0f} s")
    j_best, gains = np.array([r[0] for r in ref]), np.array([r[1] for r in ref])
    if cache_file is not None:
        atomic_write_text(
            cache_file, json.dumps({"objective": j_best.tolist(), "gains": gains.tolist()}) + "\n"
        )
    return scs, j_best, gains


def library(gains: np.ndarray, k: int) -> tuple[tuple[float, float, float], ...]:
    """``k`` gain sets that stand for the basins of the optima ``gains`` (N, 3): the k-means centres of
    the optima in the env's action coordinates (k-means++ start, fixed seed), as gains rounded to 4
    significant digits. ``agents.ga.LABELLER_LIBRARY`` (``DRIVE_LIBRARY``) is this of a calibration set's
    J_best gains."""
    from scipy.cluster.vq import kmeans2

    amap = ActionMap()
    centres, _ = kmeans2(amap.to_action(np.asarray(gains, dtype=np.float64)), k, seed=1, minit="++")
    out = amap.to_gains(np.clip(centres, -1.0, 1.0))
    r = [[float(f"{g:.4g}") for g in row] for row in out]
    return tuple((a, b, c) for a, b, c in r)


def run(
    n: int = 100,
    seed: int = 777,
    preset: str = "paper",
    ga: GAConfig | None = None,
    *,
    workers: int = 2,
    cache: str | Path | None = None,
    stable_only: bool = True,
    de_seeds: int = DE_SEEDS,
) -> dict[str, Any]:
    cfg = LabelConfig(n=n, seed=seed, preset=preset) if ga is None else LabelConfig(n, seed, preset, ga=ga)
    plant = get_preset(preset)
    conds = [condition(seed, i, cfg.duration_s) for i in range(n)]
    t0 = time.perf_counter()
    res = tune_many(
        [c[0] for c in conds], [c[1] for c in conds], plant, weights=cfg.weights, config=cfg.labeller
    )
    t_label = time.perf_counter() - t0
    j_label = np.array([r.objective for r in res])
    scs, j_best, _ = reference(
        n, seed, preset, workers=workers, cache=cache, stable_only=stable_only, de_seeds=de_seeds
    )
    up = np.array([scenario_kind(s) == "up" for s in scs])
    fig = ratio_figures(j_label, j_best, up)
    fig["reference"] = "stable gains" if stable_only and limits_free(plant) else "any gains"
    fig["unstable_labels"] = unstable_count(plant, np.array([r.gains for r in res]))
    fig["label_seconds_per_condition"] = t_label / n
    fig["evaluations_per_condition"] = float(np.mean([r.evaluations for r in res]))
    fig["engine"] = cfg.labeller.to_dict()
    fig["de_seeds"] = de_seeds
    return fig


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=777)
    ap.add_argument("--preset", default="paper", choices=["paper", "realistic"])
    ap.add_argument("--engine", default=None, choices=["pygad", "vectorized"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--de-seeds",
        type=int,
        default=DE_SEEDS,
        help=f"differential-evolution runs per condition, from independent seeds (default {DE_SEEDS})",
    )
    ap.add_argument("--cache", default="runs/label-quality")
    ap.add_argument(
        "--reference",
        default="stable",
        choices=["stable", "any"],
        help="J_best over the gains whose closed loop is stable (default) or over any gains of the box",
    )
    ap.add_argument(
        "--library",
        type=int,
        default=0,
        metavar="K",
        help="print the K-point library of the reference optima of these conditions (and measure nothing)",
    )
    ap.add_argument("--no-library", action="store_true", help="measure the labeller without its library")
    ap.add_argument(
        "--allow-unstable",
        action="store_true",
        help="measure the labeller as it was before it refused unstable closed loops",
    )
    args = ap.parse_args(argv)
    try:
        return _main(args)
    except ValueError as e:  # bad input: one line, exit 2 (the CLI's contract)
        ap.exit(2, f"{ap.prog}: {e}\n")


def _main(args: argparse.Namespace) -> dict[str, Any]:
    for flag, val, lo in (
        ("--n", args.n, 1),
        ("--seed", args.seed, 0),
        ("--workers", args.workers, 1),
        ("--de-seeds", args.de_seeds, 1),
    ):
        if val < lo:
            raise ValueError(f"{flag} {val}: must be an int >= {lo}")
    if not 0 <= args.library <= args.n:
        raise ValueError(f"--library {args.library}: must be in [0, --n] (k-means centres of the optima)")
    if args.cache:
        from dcmotor_env.files import output_folder

        output_folder(args.cache, "--cache")  # a file in the way is one line, before the reference's minutes
    stable = args.reference == "stable"
    if args.library:
        _, _, gains = reference(
            args.n,
            args.seed,
            args.preset,
            workers=args.workers,
            cache=args.cache,
            stable_only=stable,
            de_seeds=args.de_seeds,
        )
        lib = library(gains, args.library)
        print(f"library of {args.n} reference optima (--seed {args.seed}, {args.preset}):")
        print("(" + "".join(f"\n    {q}," for q in lib) + "\n)")
        return {"library": [list(q) for q in lib]}
    ga = GAConfig(engine=args.engine) if args.engine else None
    if args.no_library:
        ga = replace(ga or labeller(args.preset), seed_points=())
    if args.allow_unstable:
        ga = replace(ga or labeller(args.preset), stable_only=False)
    fig = run(
        args.n,
        args.seed,
        args.preset,
        ga,
        workers=args.workers,
        cache=args.cache,
        stable_only=stable,
        de_seeds=args.de_seeds,
    )
    print(f"J_best over {fig['reference']} of the box (best of {args.de_seeds} differential-evolution runs)")
    for k in ("all", "up", "down"):
        if k in fig:
            f = fig[k]
            print(
                f"{k:>4}: n {f['n']:3d}  geomean J_label/J_best {f['geomean_ratio']:.4f}"
                f"  within 1.10x {f['within_1.10']:.1%}  worst {f['worst_ratio']:.3f} (condition"
                f" {f['worst_condition']})"
            )
    print(
        f"labeller: {1e3 * fig['label_seconds_per_condition']:.1f} ms per condition (this process),"
        f" {fig['evaluations_per_condition']:.0f} evaluations per condition"
        + (
            ""
            if fig["unstable_labels"] is None
            else f"; {fig['unstable_labels']} of {fig['all']['n']} labels have an unstable closed loop"
        )
    )
    return fig


if __name__ == "__main__":
    main()
