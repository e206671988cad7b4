"""The ``dcmotor`` command line: one function per subcommand, each a thin call into ``experiments``.

Bad input (a wrong name, value or file) is one line on stderr and exit status 2; an unexpected internal
error keeps its traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from typing import Any, NoReturn

from agents.registry import SB3_NAMES
from agents.sb3 import RESIDUAL_BASES

PRESETS = ["paper", "realistic"]


class _Parser(argparse.ArgumentParser):
    """A bad argument is one line and exit 2, as every other bad input (argparse prints the usage too)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Shows each option's default (unless it has none, or its help names it), keeps line breaks."""

    def _get_help_string(self, action: argparse.Action) -> str:
        h = action.help or ""
        hidden = action.default is None or action.default is False or action.default == argparse.SUPPRESS
        if not hidden and "default" not in h:
            h += " (default: %(default)s)"
        return h


def user_errors() -> tuple[type[BaseException], ...]:
    from agents.checkpoint import CheckpointError
    from agents.sb3 import SB3LoadError
    from dcmotor_env.files import FolderBusy
    from experiments.label import DatasetError

    # GainTableError is a ValueError
    return (ValueError, CheckpointError, SB3LoadError, DatasetError, FolderBusy)


def cmd_reproduce(a: argparse.Namespace) -> int:
    from experiments.reproduce import full, run

    if a.full:
        full(a.work, a.preset)
    else:
        run(a.out, a.preset, workers=a.workers or None, progress=a.progress)
    return 0


def _allow_unstable(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--allow-unstable",
        action="store_true",
        help="accept gains whose closed loop is unstable but has not diverged within the horizon (the"
        " labeller before it refused them; the shipped models' labels and gain tables)",
    )


def cmd_label(a: argparse.Namespace) -> int:
    from dataclasses import replace

    from agents.ga import LABELLER
    from experiments import label

    ga = replace(
        LABELLER,
        parents_mating=None,  # 40 % of the population given
        population=a.population,
        generations=a.generations,
        engine=a.engine,
        polish=a.polish,
        restarts=a.restarts,
        seed_points=() if a.no_library else LABELLER.seed_points,
        stable_only=not a.allow_unstable,
    )
    if a.low_setpoint_range is not None and not a.low_setpoint_share:
        raise ValueError(
            f"--low-setpoint-range {a.low_setpoint_range}: needs --low-setpoint-share > 0 (without it every"
            " set-point is drawn from the paper's range)"
        )
    try:
        # None: the default; "" is an error, not the default
        low_range = (
            label.LOW_SETPOINT_RANGE_RPM
            if a.low_setpoint_range is None
            else tuple(float(x) for x in a.low_setpoint_range.split(","))
        )
    except ValueError:
        raise ValueError(
            f"--low-setpoint-range {a.low_setpoint_range!r}: must be two comma-separated numbers (rpm)"
        ) from None
    cfg = label.LabelConfig(
        n=a.n,
        seed=a.seed,
        preset=a.preset,
        shard_size=a.shard_size,
        ga=ga,
        low_setpoint_share=a.low_setpoint_share,
        low_setpoint_range_rpm=low_range,  # type: ignore[arg-type]  # LabelConfig checks it is 2 numbers
    )
    path = label.run(
        a.out,
        cfg,
        workers=a.workers,
        backend=a.backend,
        scheduler=a.scheduler,
        progress=a.progress,
        audit=a.audit,
    )
    print(f"wrote {path}")
    return 0


def cmd_train(a: argparse.Namespace) -> int:
    from dcmotor_env.params import GainBounds
    from experiments.closed_loop import ClosedLoopConfig
    from experiments.train import TrainConfig, train

    try:
        hidden = tuple(int(h) for h in a.hidden.split(","))
    except ValueError:
        raise ValueError(f"--hidden {a.hidden!r}: must be comma-separated integers, e.g. 128,64") from None
    box: dict[str, Any] = {}  # GainBounds checks that each has 3 numbers
    for flag, val in (("--gain-low", a.gain_low), ("--gain-high", a.gain_high)):
        try:
            box[flag] = tuple(float(x) for x in val.split(","))
        except ValueError:
            raise ValueError(f"{flag} {val!r}: must be 3 comma-separated numbers (Kp,Ki,Kd)") from None
    cfg = TrainConfig(
        hidden=hidden,
        gain_bounds=GainBounds(box["--gain-low"], box["--gain-high"]),
        head_skip=a.head_skip,
        closed_loop=ClosedLoopConfig(
            generations=a.closed_loop_generations,
            minutes=a.closed_loop_minutes,
            profile_share=a.closed_loop_profiles,
            profile_change_rpm=a.closed_loop_profile_change,
            profile_reference=a.closed_loop_profile_reference,
            cvar=a.closed_loop_cvar,
            start=a.closed_loop_start,
            extra_data=a.closed_loop_extra,
            extra_share=(
                a.closed_loop_extra_share
                if a.closed_loop_extra_share is not None
                else (0.1 if a.closed_loop_extra else 0.0)
            ),
            settle_horizon_s=a.closed_loop_settle_horizon,
        ),
        kind=a.model,
        recipe=a.recipe,
        epochs=a.epochs,
        batch_size=a.batch_size,
        lr=a.lr,
        patience=a.patience,
        seed=a.seed,
        dagger_rounds=a.dagger_rounds,
        dagger_epochs=a.dagger_epochs,
    )
    res = train(
        a.data, a.out, cfg, resume=a.resume, progress=a.progress, force=a.force, workers=a.workers or None
    )
    print(json.dumps(res, indent=1))
    return 0


def cmd_train_sb3(a: argparse.Namespace) -> int:
    from experiments.train_sb3 import parse_hyperparams, train_sb3

    meta = train_sb3(
        a.algo,
        a.timesteps,
        a.out,
        preset=a.preset,
        seed=a.seed,
        n_eval=a.n_eval,
        eval_freq=a.eval_freq,
        progress=a.progress,
        n_envs=a.n_envs,
        hyperparams=parse_hyperparams(a.hyperparams),
        env_kwargs=parse_hyperparams(a.env_kwargs, "--env-kwargs"),
        conf_file=a.conf_file,
        residual_base=a.residual_base,
        residual_base_path=a.residual_base_table,
        force=a.force,
    )
    print(
        json.dumps({k: meta[k] for k in ("algo", "timesteps", "train_seconds", "eval", "sha256")}, indent=1)
    )
    return 0


def cmd_bench(a: argparse.Namespace) -> int:
    from agents.registry import parse_specs
    from experiments import bench

    specs = parse_specs(a.controllers)
    sset = bench.parse_scenarios(a.scenarios)
    bench.run(
        specs,
        sset,
        a.preset,
        a.out,
        workers=a.workers,
        progress=a.progress,
        seed=a.seed,
        reference=a.reference,
    )
    return 0


def cmd_heldout(a: argparse.Namespace) -> int:
    from experiments.heldout import run

    run(
        a.data,
        a.controllers,
        n_fit=a.n_fit,
        split_seed=a.split_seed,
        workers=a.workers,
        out=a.out,
        progress=a.progress,
    )
    return 0


def cmd_robustness(a: argparse.Namespace) -> int:
    from experiments.robustness import run

    run(a.controllers, a.preset, a.out, progress=a.progress)
    return 0


def cmd_gain_table(a: argparse.Namespace) -> int:
    from experiments.gain_table import run

    print(f"wrote {run(a.out, a.preset, a.seed, library=not a.no_library, stable=not a.allow_unstable)}")
    return 0


def cmd_guard(a: argparse.Namespace) -> int:
    from agents import checkpoint as ck
    from agents.guard import IntegralGuard, attach
    from dcmotor_env.files import folder_lock

    g = None
    if not a.remove:
        g = IntegralGuard(
            ki=a.ki, kp=a.kp, ki_off=a.ki_off, width=a.width, horizon_s=a.horizon, persist=a.persist
        )
    ck.load(a.checkpoint)  # a bad --checkpoint creates no --out folder
    with folder_lock(a.out):
        print(f"wrote {attach(a.checkpoint, a.out, g)}")
    return 0


def cmd_perf(a: argparse.Namespace) -> int:
    from benchmarks.perf import main as perf_main

    perf_main(["--quick"] if a.quick else [])
    return 0


def _progress(p: argparse.ArgumentParser, default: bool = True) -> None:
    p.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=default, help="show a progress bar"
    )


def _controllers(p: argparse.ArgumentParser, default: list[str] | None) -> None:
    p.add_argument(
        "--controllers",
        action="append",
        default=None,
        help="[LABEL=]NAME[=ARG], comma-separated, repeatable: fixed, fixed=Kp,Ki,Kd, ga-oracle, lstm,"
        " gain-table, lstm=PATH, mine=lstm=PATH, ann, ppo, sac, td3, a2c, module:Class"
        + (f" (default: {','.join(default)})" if default else ""),
    )


def parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="dcmotor", description="DC-motor PID gain-scheduling testbed")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name: str, help_: str, fn: Callable[[argparse.Namespace], int]) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_, description=help_, formatter_class=_Formatter)
        p.set_defaults(fn=fn)
        return p

    rp = add("reproduce", "the paper's three trials: tables, figures and results files", cmd_reproduce)
    rp.add_argument("--out", default="results", help="output folder")
    rp.add_argument("--preset", default="paper", choices=PRESETS, help="plant preset")
    rp.add_argument("--workers", type=int, default=1, help="parallel workers (0: all cores)")
    rp.add_argument(
        "--full",
        action="store_true",
        help="regenerate everything from scratch into --work (label, train, SB3, trials; ~30 min)",
    )
    rp.add_argument("--work", default="runs/full", help="with --full: the folder for every artifact")
    _progress(rp, default=False)

    lb = add("label", "GA-optimal gains for N random conditions (a resumable dataset)", cmd_label)
    lb.add_argument("--n", type=int, required=True, help="number of operating conditions")
    lb.add_argument("--seed", type=int, required=True, help="dataset seed (condition i depends on it and i)")
    lb.add_argument("--out", required=True, help="dataset folder (rerun the same command to resume)")
    lb.add_argument("--preset", default="paper", choices=PRESETS, help="plant preset")
    lb.add_argument("--workers", type=int, default=None, help="parallel workers (default: all cores)")
    lb.add_argument("--backend", default="loky", choices=["loky", "dask"], help="parallel backend")
    lb.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler")
    from agents.ga import LABELLER

    lb.add_argument("--engine", default=LABELLER.engine, choices=["pygad", "vectorized"], help="GA engine")
    lb.add_argument("--population", type=int, default=LABELLER.population, help="GA population")
    lb.add_argument("--generations", type=int, default=LABELLER.generations, help="GA generations")
    lb.add_argument(
        "--polish", type=int, default=LABELLER.polish, help="Nelder-Mead starts after the GA (0: none)"
    )
    lb.add_argument("--restarts", type=int, default=LABELLER.restarts, help="independent GA + polish runs")
    lb.add_argument(
        "--no-library",
        action="store_true",
        help="start the GA from Sobol points only, without the library of eq. 21's basins (agents.ga)",
    )
    _allow_unstable(lb)
    lb.add_argument(
        "--audit",
        type=int,
        default=10,
        help="conditions re-optimised by differential evolution for DIR/quality.json (0: statistics only)",
    )
    lb.add_argument("--shard-size", type=int, default=25, help="conditions per shard file")
    from experiments.label import LOW_SETPOINT_RANGE_RPM

    lb.add_argument(
        "--low-setpoint-share",
        type=float,
        default=0.0,
        metavar="SHARE",
        help="in [0, 1]: each condition's set-point is drawn from --low-setpoint-range with this probability"
        " (0: all from the paper's range)",
    )
    lb.add_argument(
        "--low-setpoint-range",
        default=None,
        metavar="LO,HI",
        help="rpm, 0 <= LO < HI <= 3000, with --low-setpoint-share > 0 (default:"
        f" {','.join(f'{x:g}' for x in LOW_SETPOINT_RANGE_RPM)})",
    )
    _progress(lb)

    from experiments.closed_loop import PROFILE_REFERENCES
    from experiments.train import CONSTANT_STARTS

    tr = add("train", "train the LSTM (or ANN) gain predictor on a label dataset", cmd_train)
    tr.add_argument("--model", required=True, choices=["lstm", "ann"], help="network kind")
    tr.add_argument("--data", required=True, help="a `dcmotor label` folder")
    tr.add_argument("--out", required=True, help="checkpoint folder")
    tr.add_argument("--epochs", type=int, default=200, help="maximum epochs")
    tr.add_argument("--batch-size", type=int, default=32, help="sequences per batch")
    tr.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    tr.add_argument("--patience", type=int, default=20, help="early-stopping patience (epochs)")
    tr.add_argument("--seed", type=int, default=0, help="training seed")
    tr.add_argument(
        "--recipe",
        default="paper",
        choices=["paper", "extended", "adaptive"],
        help="paper: 3 PID features, softplus gains; extended: + set-point and speed, log-space loss;"
        " adaptive: + armature current, then closed-loop CMA-ES (--closed-loop-generations)",
    )
    tr.add_argument("--hidden", default="128,64", help="hidden sizes, comma-separated")
    tr.add_argument(
        "--closed-loop-generations",
        type=int,
        default=0,
        help="CMA-ES generations on the closed loop (0: off)",
    )
    tr.add_argument("--closed-loop-minutes", type=float, default=15.0, help="time budget of the CMA-ES phase")
    tr.add_argument(
        "--closed-loop-profiles",
        type=float,
        default=0.25,
        help="share of set-point/load profiles per minibatch",
    )
    tr.add_argument(
        "--closed-loop-profile-change",
        type=float,
        default=0.0,
        help="rpm by which a profile's set-point moves at each change (0: drawn over the whole range)",
    )
    tr.add_argument(
        "--closed-loop-profile-reference",
        default="fixed",
        choices=list(PROFILE_REFERENCES),
        help="a profile's J_ref in the fitness: the fixed gains' J, or the GA oracle's (tuned per profile)",
    )
    tr.add_argument(
        "--closed-loop-start",
        default="best",
        choices=["best", "imitation", *CONSTANT_STARTS],
        help="where CMA-ES starts (best: the start head that scores best on validation)",
    )
    tr.add_argument(
        "--closed-loop-extra",
        default=None,
        metavar="DIR",
        help="a second `dcmotor label` folder whose conditions join the closed-loop phase only (not the"
        " imitation): its first 80 %% train, the rest validate",
    )
    tr.add_argument(
        "--closed-loop-extra-share",
        type=float,
        default=None,
        help="share of every closed-loop minibatch drawn from --closed-loop-extra (default 0.1)",
    )
    tr.add_argument(
        "--closed-loop-settle-horizon",
        type=float,
        default=0.0,
        metavar="S",
        help="in the fitness only, a step not settled at its end is run on to S seconds, and its settling"
        " term ramps up to the penalty with the time it settles there (0: off; 3-60)",
    )
    tr.add_argument(
        "--closed-loop-cvar",
        type=float,
        default=0.0,
        help="weight of the worst 10 %% of log-ratios in the fitness",
    )
    tr.add_argument(
        "--gain-low",
        default="0,0,0",
        help="lower bounds Kp,Ki,Kd of the action head's gains (not --recipe paper)",
    )
    tr.add_argument(
        "--gain-high",
        default="10,10,10",
        help="upper bounds Kp,Ki,Kd of the action head's gains (not --recipe paper)",
    )
    tr.add_argument(
        "--head-skip",
        action="store_true",
        help="the output layer also sees tanh of the standardised inputs (a skip connection)",
    )
    tr.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes of the closed-loop phase (default: all cores; the weights do not depend on it)",
    )
    tr.add_argument("--dagger-rounds", type=int, default=0, help="DAgger rounds after supervised training")
    tr.add_argument("--dagger-epochs", type=int, default=25, help="epochs per DAgger round")
    tr.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    tr.add_argument("--force", action="store_true", help="overwrite a finished checkpoint in --out")
    _progress(tr)

    rl = add("train-sb3", "train a Stable-Baselines3 agent on DCMotorPID-v0", cmd_train_sb3)
    rl.add_argument("--algo", required=True, choices=SB3_NAMES, help="SB3 algorithm")
    rl.add_argument(
        "--timesteps", type=int, default=None, help="environment steps (default: the file's n_timesteps)"
    )
    rl.add_argument(
        "--conf-file", default=None, help="RL Zoo hyperparameter file (default: agents/hyperparams/ALGO.yml)"
    )
    rl.add_argument("--out", required=True, help="output folder (model.zip, model.json, tb/, monitor/)")
    rl.add_argument("--force", action="store_true", help="overwrite a finished model in --out")
    rl.add_argument("--preset", default="paper", choices=PRESETS, help="plant preset")
    rl.add_argument("--seed", type=int, default=0, help="training seed")
    rl.add_argument("--eval-freq", type=int, default=15_000, help="evaluate every this many steps")
    rl.add_argument("--n-eval", type=int, default=10, help="held-out evaluation conditions")
    rl.add_argument(
        "--n-envs",
        type=int,
        default=None,
        help="motors in the batched VecEnv (default: the file's n_envs)",
    )
    rl.add_argument(
        "--hyperparams",
        nargs="*",
        default=[],
        metavar="KEY:VALUE",
        help="override the file's hyperparameters (RL Zoo syntax)",
    )
    rl.add_argument(
        "--env-kwargs",
        nargs="*",
        default=[],
        metavar="KEY:VALUE",
        help="env options, e.g. action_map:residual action_decades:[1,1,1]",
    )
    rl.add_argument(
        "--residual-base",
        default=None,
        choices=RESIDUAL_BASES,
        help="learn a residual around this controller's gains (needs --env-kwargs action_map:residual)",
    )
    rl.add_argument(
        "--residual-base-table",
        default=None,
        metavar="PATH",
        help="the gain table for --residual-base (default: the shipped one of --preset)",
    )
    _progress(rl, default=False)

    bn = add("bench", "run controllers on scenarios: ratio summaries, profile, records", cmd_bench)
    _controllers(bn, None)
    bn.add_argument("--scenarios", required=True, help="trials | heldout:N:SEED[:LO-HI] | FILE.json")
    bn.add_argument("--preset", default="paper", choices=PRESETS, help="plant preset")
    bn.add_argument("--out", required=True, help="output folder")
    bn.add_argument("--seed", type=int, default=0, help="the seed of every run (env and controller reset)")
    bn.add_argument(
        "--reference",
        default=None,
        help="label whose objective is J_ref of the ratios (default: the file's reference_objective,"
        " else ga-oracle if present)",
    )
    bn.add_argument("--workers", type=int, default=None, help="parallel workers (default: all cores)")
    _progress(bn)

    ho = add(
        "heldout", "controllers on a label dataset's test conditions, against its GA labels", cmd_heldout
    )
    ho.add_argument("--data", required=True, help="a `dcmotor label` folder")
    _controllers(ho, ["lstm", "ann"])
    ho.add_argument(
        "--n-fit", type=int, default=100, help="training conditions to pick the best fixed PID on"
    )
    ho.add_argument("--split-seed", type=int, default=0, help="the dataset split's seed")
    ho.add_argument("--workers", type=int, default=None, help="parallel workers (default: all cores)")
    ho.add_argument("--out", default=None, help="folder for heldout.json and heldout.md")
    _progress(ho)

    rb = add("robustness", "motor constants +-20 %%, sensor noise and a load step", cmd_robustness)
    _controllers(rb, ["fixed", "ga-oracle", "lstm"])
    rb.add_argument("--preset", default="paper", choices=PRESETS, help="plant preset")
    rb.add_argument("--out", default=None, help="folder for robustness.md")
    _progress(rb, default=False)

    gt = add("gain-table", "label a grid of conditions: the gain-scheduling baseline's table", cmd_gain_table)
    gt.add_argument("--out", required=True, help="folder for table.json")
    gt.add_argument("--preset", default="paper", choices=PRESETS, help="plant preset")
    gt.add_argument("--seed", type=int, default=0, help="labeller seed")
    gt.add_argument(
        "--no-library", action="store_true", help="the labeller without its library of eq. 21's basins"
    )
    _allow_unstable(gt)

    gd = add(
        "guard",
        "add integral recovery (agents/guard.py) to a learned checkpoint: the same weights, a new folder",
        cmd_guard,
    )
    gd.add_argument("--checkpoint", required=True, help="an LSTM or ANN checkpoint folder")
    gd.add_argument("--out", required=True, help="folder for the guarded checkpoint (may be --checkpoint)")
    from agents.guard import IntegralGuard

    gdef = IntegralGuard()
    gd.add_argument("--ki", type=float, default=gdef.ki, help="Ki while recovering")
    gd.add_argument("--kp", type=float, default=gdef.kp, help="the largest Kp while recovering")
    gd.add_argument("--ki-off", type=float, default=gdef.ki_off, help="the network's Ki that counts as off")
    gd.add_argument("--width", type=float, default=gdef.width, help="fires within this many 2 %% bands")
    gd.add_argument("--horizon", type=float, default=gdef.horizon_s, help="not reaching the band within [s]")
    gd.add_argument("--persist", type=int, default=gdef.persist, help="decisions in a row that look stuck")
    gd.add_argument("--remove", action="store_true", help="write the checkpoint without a guard instead")

    pf = add("perf", "simulator speed and memory benchmark", cmd_perf)
    pf.add_argument("--quick", action="store_true", help="fewer repetitions")
    return ap


DEFAULT_CONTROLLERS = {"heldout": ["lstm,ann"], "robustness": ["fixed,ga-oracle,lstm"]}


def interrupted_message(a: argparse.Namespace) -> str:
    """What an interrupted command kept, and how to go on."""
    out = getattr(a, "out", None)
    if a.command == "label":
        return f"finished shards are kept in {out}; rerun the same command to resume"
    if a.command == "train":
        return f"the last finished epoch is kept in {out}/resume.pt; rerun with --resume to continue"
    if a.command == "reproduce" and a.full:
        return f"finished stages are kept in {a.work}; rerun the same command to resume"
    return "no results were written; rerun the same command to start again"


def main(argv: list[str] | None = None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    if hasattr(args, "controllers") and args.controllers is None:
        if args.command not in DEFAULT_CONTROLLERS:
            ap.error(f"{args.command}: --controllers is required")
        args.controllers = DEFAULT_CONTROLLERS[args.command]
    fn: Callable[[argparse.Namespace], int] = args.fn
    from dcmotor_env.procs import Terminated, sigterm_as_interrupt

    def last_words(terminated: bool) -> str:
        what = "terminated" if terminated else "interrupted"
        return f"dcmotor {args.command}: {what}; {interrupted_message(args)}"

    # the watchdog outlives the block: it also ends a clean-up that hangs at interpreter exit
    with sigterm_as_interrupt(last_words) as watchdog:
        try:
            return fn(args)
        except user_errors() as e:
            print(f"dcmotor {args.command}: {e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM (Terminated)
            watchdog.said = True
            print(last_words(isinstance(e, Terminated)), file=sys.stderr)
            return 143 if isinstance(e, Terminated) else 130


if __name__ == "__main__":
    sys.exit(main())
