"""The ``dcmotor`` command line: one function per subcommand, each a thin call into ``experiments``.

The flags of ``train``, ``label``, ``train-sb3`` and ``guard`` are generated from their config dataclasses
(``experiments.cliargs``: TrainConfig, ClosedLoopConfig and GainBounds; LabelConfig and the labeller's
GAConfig; SB3Config; IntegralGuard), so each default and its help is written once, in the dataclass;
run options (``--workers``, ``--progress``, ...) take the default of the function they are passed to.
Long commands end with a summary of at most ``SUMMARY_LINES`` lines naming the file that holds the full
record. Before the first simulation of an uncompiled checkout, one line says that numba compiles.

Bad input (a wrong name, value or file) is one line on stderr and exit status 2; an unexpected internal
error keeps its traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import warnings
from collections.abc import Callable
from concurrent.futures import BrokenExecutor
from functools import cache
from pathlib import Path
from typing import Any, NoReturn

from experiments.cliargs import DataclassArgs, field_default, field_help, signature_default

PRESETS = ["paper", "realistic"]
#: the most lines a command prints when it ends (the full record is a file it names)
SUMMARY_LINES = 10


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
    from agents.dataset import DatasetError
    from agents.sb3 import SB3LoadError
    from dcmotor_env.files import FolderBusy

    # GainTableError is a ValueError
    return (ValueError, CheckpointError, SB3LoadError, DatasetError, FolderBusy)


# The flags generated from config dataclasses (experiments.cliargs): their defaults and help are the
# fields'. Built once, on first use (they import the modules that define the configs).


@cache
def _label_args() -> tuple[DataclassArgs, DataclassArgs]:
    from agents.dataset import LabelConfig
    from agents.ga import ENGINES, LABELLER, GAConfig

    label_args = DataclassArgs(
        LabelConfig,
        only=("n", "seed", "shard_size", "low_setpoint_share", "low_setpoint_range_rpm"),
        rename={"low_setpoint_range_rpm": "low-setpoint-range"},
    )
    ga_args = DataclassArgs(  # agents.ga documents no field of these: the help is given here
        GAConfig,
        only=("engine", "population", "generations", "polish", "restarts"),
        base=LABELLER,  # the labeller; cmd_label takes the preset's library, polish spacing and hops
        metadata={"engine": {"choices": ENGINES}},
        help={
            "engine": "GA engine",
            "population": "GA population",
            "generations": "GA generations",
            "polish": "Nelder-Mead starts after the GA (0: none)",
        },
    )
    return label_args, ga_args


@cache
def _train_args() -> tuple[DataclassArgs, DataclassArgs, DataclassArgs]:
    from agents.closed_loop import ClosedLoopConfig
    from agents.training import CONSTANT_STARTS, TrainConfig
    from dcmotor_env.params import GainBounds

    train_args = DataclassArgs(
        TrainConfig,
        only=(
            "kind",
            "recipe",
            "hidden",
            "epochs",
            "batch_size",
            "lr",
            "patience",
            "seed",
            "dagger_rounds",
            "dagger_epochs",
            "head_skip",
        ),
        rename={"kind": "model"},
        required=("kind",),
    )
    cl_args = DataclassArgs(
        ClosedLoopConfig,
        only=(
            "generations",
            "minutes",
            "profile_share",
            "profile_change_rpm",
            "profile_reference",
            "start",
            "extra_data",
            "extra_share",
            "settle_horizon_s",
            "cvar",
            "train",
        ),
        prefix="closed-loop-",
        rename={
            "profile_share": "closed-loop-profiles",
            "profile_change_rpm": "closed-loop-profile-change",
            "extra_data": "closed-loop-extra",
            "settle_horizon_s": "closed-loop-settle-horizon",
        },
        metadata={
            "start": {"choices": ("best", "imitation", *CONSTANT_STARTS)},
            "extra_data": {"metavar": "DIR"},
            "settle_horizon_s": {"metavar": "S"},
        },
    )
    box = field_help(TrainConfig, "gain_bounds")
    box_args = DataclassArgs(  # TrainConfig.gain_bounds: dcmotor_env's GainBounds, documented there
        GainBounds,
        prefix="gain-",
        base=field_default(TrainConfig, "gain_bounds"),
        metadata={"low": {"hint": "Kp,Ki,Kd"}, "high": {"hint": "Kp,Ki,Kd"}},
        help={"low": f"lower corner Kp,Ki,Kd of {box}", "high": f"upper corner Kp,Ki,Kd of {box}"},
    )
    return train_args, cl_args, box_args


@cache
def _sb3_args() -> DataclassArgs:
    from experiments.sb3_config import SB3Config

    # its preset: --preset or --plant FILE (_preset)
    return DataclassArgs(SB3Config, exclude=("preset",), rename={"residual_base_path": "residual-base-table"})


@cache
def _guard_args() -> DataclassArgs:
    from agents.guard import IntegralGuard

    return DataclassArgs(IntegralGuard, rename={"horizon_s": "horizon"})


def _print_summary(lines: list[str]) -> None:
    """The end of a long command: at most ``SUMMARY_LINES`` lines (the full record is in a file)."""
    print("\n".join(lines[:SUMMARY_LINES]))


def _g(x: Any, fmt: str = ".4g") -> str:
    return "-" if x is None else format(x, fmt)


def train_summary(res: dict[str, Any], out: str | os.PathLike[str]) -> list[str]:
    """The end of ``dcmotor train``: what was trained and how well; the full results are OUT/results.json."""
    out = Path(out)
    if "interrupted_after_epoch" in res:
        return [
            f"dcmotor train: stopped after epoch {res['interrupted_after_epoch']}; {out}/resume.pt resumes it"
        ]
    err = res.get("test_median_rel_err", {})
    lines = [
        f"dcmotor train: checkpoint in {out} ({res.get('train_seconds', 0):.0f} s)",
        f"  epochs run {res.get('epochs_run')}{' (stopped early)' if res.get('stopped_early') else ''};"
        f" best epoch {res.get('best_epoch')}, validation loss {_g(res.get('val_loss'))}",
        f"  test loss {_g(res.get('test_loss'))}; median relative error "
        + ", ".join(f"{k} {_g(err.get(k.lower()), '.3g')}" for k in ("Kp", "Ki", "Kd")),
    ]
    if "dagger_round" in res:
        lines.append(
            f"  DAgger: best round {res['dagger_round']},"
            f" validation closed-loop objective {_g(res.get('val_closed_loop_objective'))}"
        )
    cl = res.get("closed_loop")
    if cl:
        lines.append(
            f"  closed loop: {cl.get('generations_run')} generations in {_g(cl.get('seconds'), '.0f')} s from"
            f" {cl.get('start')}; validation geomean J/J_label {_g(cl.get('val_geomean_ratio_before'))}"
            f" -> {_g(cl.get('val_geomean_ratio_after'))}"
        )
    extra = " and closed_loop.json" if cl else ""
    lines += train_warnings(res)
    lines.append(f"full results: {out / 'results.json'}{extra}; TensorBoard logs: {out / 'tb'}")
    return lines


#: a validation loss above this is far worse than predicting the training labels' mean (loss about 1)
POOR_VAL_LOSS = 10.0
#: a validation geometric mean J / J_label above this: some conditions never settle (eq. 21 charges
#: 1000 for each undefined term), or the model is much worse than its labels
POOR_RATIO = 10.0


def train_warnings(res: dict[str, Any]) -> list[str]:
    """What a newcomer must not miss at the end of ``dcmotor train``: a model that did not learn."""
    out = []
    v = res.get("val_loss")
    if isinstance(v, (int, float)) and v > POOR_VAL_LOSS:
        out.append(
            f"warning: validation loss {v:.3g} is far above 1, the loss of predicting the training labels'"
            " mean: the model did not learn the labels (too few conditions? label more with --n)"
        )
    cl = res.get("closed_loop") or {}
    for name, r in (
        ("DAgger's validation closed-loop objective", res.get("val_closed_loop_objective")),
        ("the closed loop's validation geometric mean J / J_label", cl.get("val_geomean_ratio_after")),
    ):
        if isinstance(r, (int, float)) and r > POOR_RATIO:
            out.append(
                f"warning: {name} is {r:.6g}: conditions that never settle cost 1000 per term in eq. 21;"
                " check the model with dcmotor bench before using it"
            )
    return out


def sb3_summary(meta: dict[str, Any], out: str | os.PathLike[str]) -> list[str]:
    """The end of ``dcmotor train-sb3``; the full record is OUT/model.json."""
    out = Path(out)
    ev = meta["eval"]
    return [
        f"dcmotor train-sb3: {meta['algo'].upper()} in {out / 'model.zip'} ({meta['train_seconds']:.0f} s)",
        f"  steps {meta['timesteps']} ({meta['timesteps_requested']} requested), {meta['n_envs']} envs,"
        f" seed {meta['seed']}",
        f"  kept: the model at step {ev['selected_at_timesteps']}, eval objective geomean"
        f" {_g(ev['objective_geomean'])}, median {_g(ev['objective_median'])} ({ev['scenarios']})",
        f"  last: geomean {_g(ev['final_objective_geomean'])}, median {_g(ev['final_objective_median'])}"
        f" ({out / 'last_model.zip'})",
        f"  sha256 {meta['sha256']}",
        f"full record: {out / 'model.json'}; curve: {out / 'training_curve.png'}",
    ]


def label_summary(out: Path, csv_path: Path) -> list[str]:
    """The end of ``dcmotor label``; the full figures are DIR/quality.json."""
    q_path = out / "quality.json"
    lines = [f"wrote {csv_path}"]
    try:
        q = json.loads(q_path.read_text())
    except (OSError, ValueError):
        return lines
    lab = q.get("labels", {})
    lines.append(
        f"  {lab.get('n')} labels: median J up {_g(lab.get('median_objective_up'))},"
        f" down {_g(lab.get('median_objective_down'))}; diverged {lab.get('diverged')},"
        f" unstable {lab.get('unstable')},"
        f" Ki on its bound {100 * lab.get('share_ki_on_upper_bound', 0):.0f} %"
    )
    on = {k: v for k, v in (lab.get("share_on_bounds") or {}).items() if v}
    if on:
        shares = ", ".join(f"{k} {100 * v:.0f} %" for k, v in on.items())
        lines.append(
            f"  warning: labels on a bound of the plant's gain box ({shares}): the best gains may lie"
            " outside it (PlantConfig.gain_bounds)"
        )
    for name, fig in (q.get("audit") or {}).items():
        if name in ("all", "up", "down") and isinstance(fig, dict):
            lines.append(
                f"  audit {name} ({fig['n']} vs differential evolution): geomean J_label/J_best"
                f" {_g(fig['geomean_ratio'])}, within 1.10x {100 * fig['within_1.10']:.0f} %,"
                f" worst {_g(fig['worst_ratio'])}"
            )
    lines.append(f"full figures: {q_path}")
    return lines


def interactive() -> bool:
    """Whether stderr is a terminal (a person reads it, not a pipe or a test)."""
    return sys.stderr.isatty()


def kernels_cached() -> bool:
    """Whether numba's cache holds compiled simulation kernels (``dcmotor_env/kernel.py``), found without
    importing ``dcmotor_env``: its index files (``kernel.*.nbi``) where numba looks, i.e. under
    ``NUMBA_CACHE_DIR`` if set, else in ``dcmotor_env/__pycache__`` or the user-wide cache numba falls
    back on when the package is read-only (``numba.core.caching``'s locators)."""
    import hashlib
    import importlib.util

    spec = importlib.util.find_spec("dcmotor_env")
    if spec is None or spec.origin is None:
        return True  # nothing to say
    pkg = os.path.dirname(os.path.abspath(spec.origin))
    sub = f"{os.path.basename(pkg)}_{hashlib.sha1(pkg.encode()).hexdigest()}"  # numba's cache subpath
    if os.environ.get("NUMBA_CACHE_DIR"):
        dirs = [Path(os.environ["NUMBA_CACHE_DIR"]) / sub]
    else:
        user = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "numba" / sub
        dirs = [Path(pkg) / "__pycache__", user]
    return any(any(d.glob("kernel.*.nbi")) for d in dirs)


#: commands that run no simulation
_NO_KERNELS = ("guard",)


def cmd_reproduce(a: argparse.Namespace) -> int:
    from experiments.reproduce import full, run

    if a.full:
        if a.plant:
            raise ValueError(f"--plant {a.plant}: --full remakes a preset's shipped artifacts; use --preset")
        full(a.work, a.preset)
    else:
        run(
            a.out,
            _plant(a),
            workers=a.workers or None,
            progress=a.progress,
            allow_plant_mismatch=a.allow_plant_mismatch,
        )
    return 0


def _allow_unstable(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--allow-unstable",
        action="store_true",
        help="accept gains whose closed loop is unstable but has not diverged within the horizon (the"
        " labeller before it refused them; the shipped models' labels and gain tables)",
    )


def cmd_label(a: argparse.Namespace) -> int:
    from experiments import label

    if a.low_setpoint_range is not None and not a.low_setpoint_share:
        raise ValueError(
            f"--low-setpoint-range {a.low_setpoint_range}: needs --low-setpoint-share > 0 (without it every"
            " set-point is drawn from the paper's range)"
        )
    from agents.ga import labeller

    label_args, ga_args = _label_args()
    plant = _plant(a)
    base = labeller(plant)  # the flags' defaults are the same on every plant; these fields are not
    ga = ga_args.build(
        a,
        parents_mating=None,  # 40 % of the population given
        polish_separation=base.polish_separation,
        hops=base.hops,
        seed_points=() if a.no_library else base.seed_points,
        stable_only=not a.allow_unstable,
    )
    cfg = label_args.build(a, ga=ga, preset=plant)
    path = label.run(
        a.out,
        cfg,
        workers=a.workers,
        backend=a.backend,
        scheduler=a.scheduler,
        progress=a.progress,
        audit=a.audit,
    )
    _print_summary(label_summary(path.parent, path))
    return 0


def cmd_train(a: argparse.Namespace) -> int:
    from agents.training import TrainConfig
    from experiments.train import train

    _dataset_plant(a, a.data)
    train_args, cl_args, box_args = _train_args()
    kw = train_args.values(a)  # --hidden first, then the box, then the closed loop (each checks itself)
    cfg = TrainConfig(**kw, gain_bounds=box_args.build(a), closed_loop=cl_args.build(a))
    res = train(
        a.data,
        a.out,
        cfg,
        resume=a.resume,
        progress=a.progress,
        force=a.force,
        workers=a.workers or None,
        backend=a.backend,
        scheduler=a.scheduler,
    )
    _print_summary(train_summary(res, a.out))
    return 0


@cache
def _phase_args() -> DataclassArgs:
    from agents.phase import PhaseConfig

    return DataclassArgs(PhaseConfig)


def cmd_train_phase(a: argparse.Namespace) -> int:
    from pathlib import Path

    from agents.phase import train_phase
    from dcmotor_env.files import folder_lock

    cfg = _phase_args().build(a)
    if not (Path(a.data) / "manifest.json").is_file():  # before --out exists
        raise ValueError(f"--data {a.data}: no manifest.json (a `dcmotor label` folder)")
    with folder_lock(a.out):
        if (Path(a.out) / "checkpoint.json").exists() and not a.force:
            raise ValueError(f"--out {a.out}: holds a finished checkpoint; pass --force to overwrite it")
        res = train_phase(
            a.data,
            a.out,
            cfg,
            workers=a.workers,
            backend=a.backend,
            scheduler=a.scheduler,
            progress=a.progress,
            log=lambda s: print(s, file=sys.stderr),
        )
    print(
        f"wrote {a.out}: validation geometric mean J / J_ref {res['val_geomean_ratio_before']:.4g}"
        f" -> {res['val_geomean_ratio_after']:.4g} ({res['generations_run']} generations,"
        f" {res['seconds']:.0f} s)"
    )
    return 0


def cmd_train_sb3(a: argparse.Namespace) -> int:
    from experiments.train_sb3 import train_sb3

    cfg = _sb3_args().build(a, preset=_plant(a))
    meta = train_sb3(cfg.algo, cfg.timesteps, a.out, progress=a.progress, force=a.force, **cfg.kwargs())
    _print_summary(sb3_summary(meta, a.out))
    return 0


def _references(p: argparse.ArgumentParser, fn: Callable[..., Any]) -> None:
    p.add_argument(
        "--references",
        type=_reference_list,
        default=signature_default(fn, "references"),
        metavar="NAME[,NAME]",
        help="extra yardsticks, comma-separated: schedule (the schedule oracle: the best gain schedule per"
        " scenario), time-optimal (the minimum-time transfer within the drive's limits)",
    )


def _reference_list(raw: str) -> tuple[str, ...]:
    from experiments.bench import check_references

    try:
        return check_references([x.strip() for x in raw.split(",") if x.strip()])
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("--references ")) from None


def cmd_bench(a: argparse.Namespace) -> int:
    from agents.registry import parse_specs
    from experiments import bench

    specs = parse_specs(a.controllers)
    sset = bench.parse_scenarios(a.scenarios)
    bench.run(
        specs,
        sset,
        _plant(a),
        a.out,
        workers=a.workers,
        progress=a.progress,
        seed=a.seed,
        reference=a.reference,
        references=a.references,
        allow_plant_mismatch=a.allow_plant_mismatch,
    )
    return 0


def cmd_heldout(a: argparse.Namespace) -> int:
    from experiments.heldout import run

    _dataset_plant(a, a.data)
    run(
        a.data,
        a.controllers,
        n_fit=a.n_fit,
        split_seed=a.split_seed,
        workers=a.workers,
        out=a.out,
        progress=a.progress,
        references=a.references,
        allow_plant_mismatch=a.allow_plant_mismatch,
    )
    return 0


def cmd_robustness(a: argparse.Namespace) -> int:
    from experiments.robustness import run

    run(a.controllers, _plant(a), a.out, progress=a.progress, allow_plant_mismatch=a.allow_plant_mismatch)
    return 0


def cmd_gain_table(a: argparse.Namespace) -> int:
    from experiments.gain_table import run

    plant = _plant(a)
    print(f"wrote {run(a.out, plant, a.seed, library=not a.no_library, stable=not a.allow_unstable)}")
    return 0


def cmd_guard(a: argparse.Namespace) -> int:
    from agents import checkpoint as ck
    from agents.guard import attach
    from dcmotor_env.files import folder_lock

    g = None if a.remove else _guard_args().build(a)
    ck.load(a.checkpoint)  # a bad --checkpoint creates no --out folder
    with folder_lock(a.out):
        print(f"wrote {attach(a.checkpoint, a.out, g)}")
    return 0


def _progress(p: argparse.ArgumentParser, default: bool = True) -> None:
    p.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=default, help="show a progress bar"
    )


def _preset(p: argparse.ArgumentParser, default: Any, *, mismatch: bool = False) -> None:
    """``--preset`` or ``--plant FILE`` (one of them); ``mismatch``: also ``--allow-plant-mismatch``."""
    if callable(default):
        default = signature_default(default, "preset")
    g = p.add_mutually_exclusive_group()
    # None here, the default after parsing (main): argparse does not see "--preset paper" beside --plant
    # when the value is the default's very string
    g.add_argument("--preset", default=None, choices=PRESETS, help=f"plant preset (default: {default})")
    p.set_defaults(preset_default=default)
    g.add_argument(
        "--plant",
        metavar="FILE",
        default=None,
        help="your plant instead of a preset: a JSON file of PlantConfig.to_dict() (PlantConfig.to_file"
        " writes one; docs/guide-your-motor.md lists its fields)",
    )
    if mismatch:
        _allow_mismatch(p)


def _allow_mismatch(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--allow-plant-mismatch",
        action="store_true",
        help="run learned artifacts made for another plant (the report names the fields that differ);"
        " without it they are refused",
    )


def _plant(a: argparse.Namespace) -> Any:
    """The run's plant: the ``--plant`` file's ``PlantConfig``, else the ``--preset`` name."""
    from dcmotor_env.params import PlantConfig

    return PlantConfig.from_file(a.plant) if getattr(a, "plant", None) else a.preset


def _dataset_plant(a: argparse.Namespace, data: str) -> None:
    """``--plant FILE`` of a command whose plant is its dataset's: refused unless the two are the same."""
    if not a.plant:
        return
    from agents.dataset import LabelDataset
    from dcmotor_env.params import describe_differences

    diffs = _plant(a).differences(LabelDataset.load(data).plant)
    if diffs:
        raise ValueError(
            f"--plant {a.plant}: the plant of --data {data} differs: "
            + describe_differences(diffs, "in the file", "in the dataset")
            + " (this command uses the dataset's plant; --plant only checks it)"
        )


def _dataset_plant_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--plant",
        metavar="FILE",
        default=None,
        help="check that the dataset's plant is this plant file's (the command runs on the dataset's)",
    )


def _backend(p: argparse.ArgumentParser, fn: Callable[..., Any]) -> None:
    """``--backend`` and ``--scheduler`` of a command that runs on loky or Dask (``fn``'s defaults)."""
    backend, scheduler = signature_default(fn, "backend"), signature_default(fn, "scheduler")
    p.add_argument("--backend", default=backend, choices=["loky", "dask"], help="parallel backend")
    p.add_argument("--scheduler", default=scheduler, help="address of an existing Dask scheduler")


def _workers(p: argparse.ArgumentParser, fn: Callable[..., Any]) -> None:
    p.add_argument(
        "--workers",
        type=int,
        default=signature_default(fn, "workers"),
        help="parallel workers (default: all cores)",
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

    from agents.phase import train_phase
    from experiments import bench, gain_table, heldout, reproduce, robustness

    # run options take their defaults from the function they are passed to: written once, there
    rp = add("reproduce", "the paper's three trials: tables, figures and results files", cmd_reproduce)
    rp.add_argument("--out", default=signature_default(reproduce.run, "out"), help="output folder")
    _preset(rp, reproduce.run, mismatch=True)
    rp.add_argument(
        "--workers",
        type=int,
        default=signature_default(reproduce.run, "workers"),
        help="parallel workers (0: all cores)",
    )
    rp.add_argument(
        "--full",
        action="store_true",
        help="regenerate everything from scratch into --work (label, train, SB3, trials; ~30 min)",
    )
    rp.add_argument(
        "--work",
        default=signature_default(reproduce.full, "work"),
        help="with --full: the folder for every artifact",
    )
    _progress(rp)  # on at the command line (the library's default is off)

    from experiments import label
    from experiments.sb3_config import PROGRESS as SB3_PROGRESS
    from experiments.train import train

    lb = add("label", "GA-optimal gains for N random conditions (a resumable dataset)", cmd_label)
    lb.add_argument("--out", required=True, help="dataset folder (rerun the same command to resume)")
    label_args, ga_args = _label_args()
    label_args.add(lb)
    from agents.dataset import LabelConfig

    _preset(lb, field_default(LabelConfig, "preset"))
    workers = signature_default(label.run, "workers")
    lb.add_argument("--workers", type=int, default=workers, help="parallel workers (default: all cores)")
    _backend(lb, label.run)
    ga_args.add(lb)
    lb.add_argument(
        "--no-library",
        action="store_true",
        help="start the GA from Sobol points only, without the library of eq. 21's basins (agents.ga)",
    )
    _allow_unstable(lb)
    lb.add_argument(
        "--audit",
        type=int,
        default=label.CLI_AUDIT,
        help="conditions re-optimised by differential evolution for DIR/quality.json (0: statistics only)",
    )
    _progress(lb, signature_default(label.run, "progress"))

    tr = add("train", "train the LSTM (or ANN) gain predictor on a label dataset", cmd_train)
    tr.add_argument("--data", required=True, help="a `dcmotor label` folder")
    tr.add_argument("--out", required=True, help="checkpoint folder")
    for group in _train_args():
        group.add(tr)
    tr.add_argument(
        "--workers",
        type=int,
        default=signature_default(train, "workers"),
        help="processes of the closed-loop phase (default: all cores; the weights do not depend on it)",
    )
    _backend(tr, train)
    _dataset_plant_flag(tr)
    tr.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    tr.add_argument("--force", action="store_true", help="overwrite a finished checkpoint in --out")
    _progress(tr, signature_default(train, "progress"))

    rl = add("train-sb3", "train a Stable-Baselines3 agent on DCMotorPID-v0", cmd_train_sb3)
    rl.add_argument("--out", required=True, help="output folder (model.zip, model.json, tb/, monitor/)")
    rl.add_argument("--force", action="store_true", help="overwrite a finished model in --out")
    _sb3_args().add(rl)
    from experiments.sb3_config import SB3Config

    _preset(rl, field_default(SB3Config, "preset"))
    _progress(rl, SB3_PROGRESS)

    bn = add("bench", "run controllers on scenarios: ratio summaries, profile, records", cmd_bench)
    _controllers(bn, None)
    bn.add_argument(
        "--scenarios",
        required=True,
        help="trials | heldout:N:SEED[:LO-HI] | profiles:N:SEED | load-steps:N:SEED | FILE.json",
    )
    _preset(bn, bench.run, mismatch=True)
    bn.add_argument("--out", required=True, help="output folder")
    bn.add_argument(
        "--seed",
        type=int,
        default=signature_default(bench.run, "seed"),
        help="the seed of every run (env and controller reset)",
    )
    bn.add_argument(
        "--reference",
        default=signature_default(bench.run, "reference"),
        help="label whose objective is J_ref of the ratios (default: the file's reference_objective,"
        " else ga-oracle if present)",
    )
    _references(bn, bench.run)
    _workers(bn, bench.run)
    _progress(bn, signature_default(bench.run, "progress"))

    ho = add(
        "heldout", "controllers on a label dataset's test conditions, against its GA labels", cmd_heldout
    )
    ho.add_argument("--data", required=True, help="a `dcmotor label` folder")
    _controllers(ho, ["lstm", "ann"])
    ho.add_argument(
        "--n-fit",
        type=int,
        default=signature_default(heldout.run, "n_fit"),
        help="training conditions to pick the best fixed PID on",
    )
    ho.add_argument(
        "--split-seed",
        type=int,
        default=signature_default(heldout.run, "split_seed"),
        help="the dataset split's seed",
    )
    _references(ho, heldout.run)
    _dataset_plant_flag(ho)
    _allow_mismatch(ho)
    _workers(ho, heldout.run)
    ho.add_argument(
        "--out", default=signature_default(heldout.run, "out"), help="folder for heldout.json and heldout.md"
    )
    _progress(ho)  # on at the command line (the library's default is off)

    rb = add("robustness", "motor constants +-20 %%, sensor noise and a load step", cmd_robustness)
    _controllers(rb, ["fixed", "ga-oracle", "lstm"])
    _preset(rb, robustness.run, mismatch=True)
    rb.add_argument(
        "--out", default=signature_default(robustness.run, "out"), help="folder for robustness.md"
    )
    _progress(rb)  # on at the command line (the library's default is off)

    gt = add("gain-table", "label a grid of conditions: the gain-scheduling baseline's table", cmd_gain_table)
    gt.add_argument("--out", required=True, help="folder for table.json")
    _preset(gt, gain_table.run)
    gt.add_argument(
        "--seed", type=int, default=signature_default(gain_table.run, "seed"), help="labeller seed"
    )
    gt.add_argument(
        "--no-library", action="store_true", help="the labeller without its library of eq. 21's basins"
    )
    _allow_unstable(gt)

    tp = add(
        "train-phase",
        "train the phase scheduler (agents/phase.py): gain schedules after each set-point change",
        cmd_train_phase,
    )
    tp.add_argument("--data", required=True, help="a `dcmotor label` folder (its training split)")
    tp.add_argument("--out", required=True, help="output folder (checkpoint.json, model.safetensors)")
    tp.add_argument("--force", action="store_true", help="overwrite a finished checkpoint in --out")
    tp.add_argument(
        "--workers",
        type=int,
        default=signature_default(train_phase, "workers"),
        help="processes (or Dask workers) that score a generation's candidates (the weights do not"
        " depend on it)",
    )
    _backend(tp, train_phase)
    _phase_args().add(tp)
    _progress(tp)

    gd = add(
        "guard",
        "add integral recovery (agents/guard.py) to a learned checkpoint: the same weights, a new folder",
        cmd_guard,
    )
    gd.add_argument("--checkpoint", required=True, help="an LSTM or ANN checkpoint folder")
    gd.add_argument("--out", required=True, help="folder for the guarded checkpoint (may be --checkpoint)")
    _guard_args().add(gd)
    gd.add_argument("--remove", action="store_true", help="write the checkpoint without a guard instead")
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
    if getattr(args, "preset", "") is None:
        args.preset = args.preset_default
    if hasattr(args, "controllers") and args.controllers is None:
        if args.command not in DEFAULT_CONTROLLERS:
            ap.error(f"{args.command}: --controllers is required")
        args.controllers = DEFAULT_CONTROLLERS[args.command]
    fn: Callable[[argparse.Namespace], int] = args.fn
    from dcmotor_env.files import blank_folder

    for flag in ("out", "work", "data", "checkpoint"):
        value = getattr(args, flag, None)
        try:  # before any command turns it into Path(""), the current folder
            if isinstance(value, str):
                blank_folder(value, f"--{flag}")
        except ValueError as e:
            print(f"dcmotor {args.command}: {e}", file=sys.stderr)
            return 2
    if args.command not in _NO_KERNELS and interactive() and not kernels_cached():
        # only on a terminal: piped or captured, bad input stays one line on stderr
        print("compiling the simulation kernels (once; cached afterwards)...", file=sys.stderr, flush=True)
    from dcmotor_env.procs import Terminated, sigterm_as_interrupt

    def one_line(message: Warning | str, category: type[Warning], *rest: Any, **kw: Any) -> None:
        # a warning is one line, as errors are (Python's format adds the source line)
        print(f"dcmotor {args.command}: warning: {message}", file=sys.stderr)

    shown = warnings.showwarning
    warnings.showwarning = one_line

    def thread_failed(e: threading.ExceptHookArgs) -> None:
        # a library's background thread (SB3's TensorBoard writer on a full disk): one line, not a traceback
        print(f"dcmotor {args.command}: warning: a background thread failed: {e.exc_value}", file=sys.stderr)

    hooked = threading.excepthook
    threading.excepthook = thread_failed

    def last_words(terminated: bool) -> str:
        what = "terminated" if terminated else "interrupted"
        return f"dcmotor {args.command}: {what}; {interrupted_message(args)}"

    # the watchdog outlives the block: it also ends a clean-up that hangs at interpreter exit
    with sigterm_as_interrupt(last_words) as watchdog:
        try:
            rc = fn(args)
            sys.stdout.flush()  # (a closed pipe shows here, not in the interpreter's last flush)
            return rc
        except user_errors() as e:
            print(f"dcmotor {args.command}: {e}", file=sys.stderr)
            return 2
        except BrokenPipeError:
            # stdout was closed (`| head -1`): the rest of the output was not wanted; quiet, as other
            # command-line tools, and no second error when the interpreter flushes stdout at exit
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 141
        except BrokenExecutor as e:  # loky's TerminatedWorkerError, a process pool's BrokenProcessPool
            print(
                f"dcmotor {args.command}: a worker process died ({type(e).__name__}: killed, or out of"
                f" memory?); {interrupted_message(args)}",
                file=sys.stderr,
            )
            return 2
        except OSError as e:  # a folder without write permission, a full disk, a file system gone
            where = f"{e.filename}: " if e.filename else ""
            print(f"dcmotor {args.command}: {where}{e.strerror or e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM (Terminated)
            watchdog.said = True
            print(last_words(isinstance(e, Terminated)), file=sys.stderr)
            return 143 if isinstance(e, Terminated) else 130
        finally:  # (main is also called in-process, by tests and scripts)
            warnings.showwarning, threading.excepthook = shown, hooked


if __name__ == "__main__":
    sys.exit(main())
