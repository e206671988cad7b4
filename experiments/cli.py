"""The ``dcmotor`` command line (thin: parses arguments and calls into ``experiments``)."""

from __future__ import annotations

import argparse
import json
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="dcmotor", description="DC-motor PID gain-scheduling testbed")
    sub = ap.add_subparsers(dest="command", required=True)
    rp = sub.add_parser("reproduce", help="the paper's three trials: tables, figures and results.json")
    rp.add_argument("--out", default="results", help="output folder (default: results/)")
    rp.add_argument("--preset", default="paper", choices=["paper", "realistic"])
    rp.add_argument(
        "--full",
        action="store_true",
        help="regenerate everything from scratch into --work (label, train, SB3, trials; ~30 min)",
    )
    rp.add_argument("--work", default="runs/full", help="with --full: the folder for every artifact")
    lb = sub.add_parser("label", help="GA-optimal gains for N random conditions (a resumable dataset)")
    lb.add_argument("--n", type=int, required=True, help="number of operating conditions")
    lb.add_argument("--seed", type=int, required=True)
    lb.add_argument("--out", required=True, help="dataset folder (rerun the same command to resume)")
    lb.add_argument("--preset", default="paper", choices=["paper", "realistic"])
    lb.add_argument("--workers", type=int, default=None, help="parallel workers (default: all cores)")
    lb.add_argument("--backend", default="loky", choices=["loky", "dask"])
    lb.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler")
    lb.add_argument("--engine", default="pygad", choices=["pygad", "vectorized"], help="GA engine")
    lb.add_argument("--population", type=int, default=50)
    lb.add_argument("--generations", type=int, default=50)
    lb.add_argument("--shard-size", type=int, default=25)
    lb.add_argument("--no-progress", action="store_true")
    tr = sub.add_parser("train", help="train the LSTM (or ANN) gain predictor on a label dataset")
    tr.add_argument("--model", required=True, choices=["lstm", "ann"])
    tr.add_argument("--data", required=True, help="a `dcmotor label` folder")
    tr.add_argument("--out", required=True, help="checkpoint folder")
    tr.add_argument("--epochs", type=int, default=200)
    tr.add_argument("--batch-size", type=int, default=32)
    tr.add_argument("--lr", type=float, default=1e-3)
    tr.add_argument("--patience", type=int, default=20)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument(
        "--recipe",
        default="paper",
        choices=["paper", "extended"],
        help="paper: 3 PID features, softplus gains; extended: + set-point and speed, log-space loss",
    )
    tr.add_argument("--dagger-rounds", type=int, default=0, help="DAgger rounds after supervised training")
    tr.add_argument("--dagger-epochs", type=int, default=25)
    tr.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    tr.add_argument("--no-progress", action="store_true")
    rl = sub.add_parser("train-sb3", help="train a Stable-Baselines3 agent on DCMotorPID-v0")
    rl.add_argument("--algo", required=True, choices=["ppo", "sac", "td3", "a2c"])
    rl.add_argument("--timesteps", type=int, required=True)
    rl.add_argument("--out", required=True)
    rl.add_argument("--preset", default="paper", choices=["paper", "realistic"])
    rl.add_argument("--seed", type=int, default=0)
    rl.add_argument("--eval-freq", type=int, default=15_000)
    rl.add_argument("--n-eval", type=int, default=10)
    rl.add_argument("--progress", action="store_true")
    bn = sub.add_parser("bench", help="run controllers on scenarios: results.json, CSV and tables")
    bn.add_argument("--controllers", required=True, help="comma-separated names, NAME=PATH, module:Class")
    bn.add_argument("--scenarios", required=True, help="trials | heldout:N:SEED | FILE.json")
    bn.add_argument("--preset", default="paper", choices=["paper", "realistic"])
    bn.add_argument("--out", required=True)
    bn.add_argument("--workers", type=int, default=None)
    bn.add_argument("--no-progress", action="store_true")
    pf = sub.add_parser("perf", help="simulator speed and memory benchmark")
    pf.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    if args.command == "reproduce":
        from experiments.reproduce import full, run

        if args.full:
            full(args.work, args.preset)
        else:
            run(args.out, args.preset)
    elif args.command == "label":
        from agents.ga import GAConfig
        from experiments import label

        try:
            ga = GAConfig(population=args.population, generations=args.generations, engine=args.engine)
            cfg = label.LabelConfig(
                n=args.n, seed=args.seed, preset=args.preset, shard_size=args.shard_size, ga=ga
            )
            path = label.run(
                args.out,
                cfg,
                workers=args.workers,
                backend=args.backend,
                scheduler=args.scheduler,
                progress=not args.no_progress,
            )
        except (label.DatasetError, ValueError) as e:
            print(f"dcmotor label: {e}", file=sys.stderr)
            return 2
        print(f"wrote {path}")
    elif args.command == "train":
        from experiments.dataset import DatasetError
        from experiments.train import TrainConfig, train

        try:
            cfg = TrainConfig(
                kind=args.model,
                recipe=args.recipe,
                epochs=args.epochs,
                batch_size=args.batch_size,
                lr=args.lr,
                patience=args.patience,
                seed=args.seed,
                dagger_rounds=args.dagger_rounds,
                dagger_epochs=args.dagger_epochs,
            )
            res = train(args.data, args.out, cfg, resume=args.resume, progress=not args.no_progress)
        except (DatasetError, ValueError) as e:
            print(f"dcmotor train: {e}", file=sys.stderr)
            return 2
        print(json.dumps(res, indent=1))
    elif args.command == "train-sb3":
        from experiments.train_sb3 import train_sb3

        try:
            meta = train_sb3(
                args.algo,
                args.timesteps,
                args.out,
                preset=args.preset,
                seed=args.seed,
                n_eval=args.n_eval,
                eval_freq=args.eval_freq,
                progress=args.progress,
            )
        except ValueError as e:
            print(f"dcmotor train-sb3: {e}", file=sys.stderr)
            return 2
        print(
            json.dumps(
                {k: meta[k] for k in ("algo", "timesteps", "train_seconds", "eval", "sha256")}, indent=1
            )
        )
    elif args.command == "bench":
        from agents.checkpoint import CheckpointError
        from agents.sb3 import SB3LoadError
        from experiments import bench

        try:
            scs = bench.parse_scenarios(args.scenarios)
            bench.run(
                args.controllers.split(","),
                scs,
                args.preset,
                args.out,
                workers=args.workers,
                progress=not args.no_progress,
            )
        except (ValueError, CheckpointError, SB3LoadError) as e:
            print(f"dcmotor bench: {e}", file=sys.stderr)
            return 2
    elif args.command == "perf":
        from experiments.perf import main as perf_main

        perf_main(["--quick"] if args.quick else [])
    return 0


if __name__ == "__main__":
    sys.exit(main())
