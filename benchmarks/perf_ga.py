"""GA labelling throughput (issue: GA labelling). Prints figures and ratios; asserts nothing.

    python -m benchmarks.perf_ga [--n 40] [--labeller-n 200]

Conditions/s of pop 50 x 50 generations through the real pipeline (``experiments.label.run``, shards
written) on 1 and 2 workers, for both engines, and in the same run pygad with a do-nothing fitness (its
own bookkeeping). Goal: total <= 2x the do-nothing run, and 1,000 conditions in <= 2 minutes on 2 cores.
Then the labeller (``dcmotor label``'s search, its shards of 25, 2 workers, with and without its library
and stability check, and on the realistic drive) and its time per condition over the pygad GA's, measured
in the same run. Goals: 1,000 labels in <= 60 s (issue 10), 1,000 realistic labels in <= 90 s (issue 30).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace

import numpy as np

from agents import dataset
from agents.ga import LABELLER, GAConfig, pygad_settings
from experiments import label


def pygad_do_nothing(n: int, cfg: GAConfig) -> float:
    """Seconds per GA run of pygad alone (fitness returns zeros)."""
    import pygad

    t0 = time.perf_counter()
    for i in range(n):
        init = np.random.default_rng(i).uniform(-1, 1, (cfg.population, 3))
        ga = pygad.GA(
            **pygad_settings(cfg),
            fitness_func=lambda _g, sol, _i: np.zeros(len(sol)),
            initial_population=init,
            random_seed=i,
        )
        ga.run()
    return (time.perf_counter() - t0) / n


def pipeline_rate(
    n: int, engine: str, workers: int, ga: GAConfig | None = None, shard_size: int = 0, preset: str = "paper"
) -> float:
    cfg = dataset.LabelConfig(
        n=n,
        seed=123,
        preset=preset,
        ga=ga or GAConfig(engine=engine),
        shard_size=shard_size or max(1, n // (4 * workers)),
    )
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        label.run(d, cfg, workers=workers, progress=False)
        return n / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=40, help="conditions per measurement")
    ap.add_argument("--labeller-n", type=int, default=200, help="conditions per labeller measurement")
    args = ap.parse_args(argv)
    for flag, val in (("--n", args.n), ("--labeller-n", args.labeller_n)):
        if val < 1:
            ap.error(f"{flag} {val}: must be an int >= 1")
    label.compute_shard(
        dataset.LabelConfig(n=2, seed=0, ga=GAConfig(population=8, generations=2)).settings(), 0
    )
    base = pygad_do_nothing(20, GAConfig())
    print("== GA labelling, population 50 x 50 generations, paper preset ==")
    print(f"pygad with a do-nothing fitness: {base * 1e3:.1f} ms per condition ({1 / base:.1f} cond/s)")
    head = ("engine", "workers", "cond/s", "ms/cond/worker", "vs do-nothing", "1000 cond")
    print(" ".join(f"{h:>{w}}" for h, w in zip(head, (10, 7, 8, 15, 14, 10), strict=True)))
    rates: dict[tuple[str, int], float] = {}
    for engine in ("pygad", "vectorized"):
        for workers in (1, 2):
            rate = rates[engine, workers] = pipeline_rate(args.n, engine, workers)
            per_worker = workers / rate
            print(
                f"{engine:>10} {workers:>7} {rate:8.1f} {per_worker * 1e3:15.1f} {per_worker / base:13.2f}x"
                f" {1000 / rate:9.0f}s"
            )
    print(f"== the labeller (dcmotor label), {args.labeller_n} conditions in shards of 25, 2 workers ==")
    plain = replace(LABELLER, seed_points=(), stable_only=False)
    shard = dataset.LabelConfig(n=1, seed=0).shard_size
    for name, cfg, preset in (
        ("default (library, stable only)", LABELLER, "paper"),
        ("--no-library --allow-unstable", plain, "paper"),
        ("--preset realistic", LABELLER, "realistic"),  # issue 30's goal: 1,000 in <= 90 s
    ):
        rate = pipeline_rate(args.labeller_n, "vectorized", 2, cfg, shard, preset)
        print(
            f"{name:>30}: {rate:6.1f} cond/s, 1000 labels in {1000 / rate:5.1f} s,"
            f" {rates['pygad', 2] / rate:.2f}x the pygad GA's time (50 x 50)"
        )


if __name__ == "__main__":
    main()
