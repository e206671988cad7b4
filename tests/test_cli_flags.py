"""The flags of ``dcmotor train``, ``label``, ``train-sb3`` and ``guard`` come from their config dataclasses
(experiments/cliargs.py): every generated flag has its field's default and its field's doc as help, a
command line of only the required flags builds the dataclass's default config, and the long commands end
with a summary of at most ten lines that names the file holding the full record."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
from pathlib import Path
from typing import Any

import pytest

from experiments import cli
from experiments.cliargs import DataclassArgs, field_default, field_docs, field_help

REQUIRED = {
    "train": ["--model", "lstm", "--data", "D", "--out", "O"],
    "label": ["--n", "5", "--seed", "1", "--out", "O"],
    "train-sb3": ["--algo", "ppo", "--out", "O"],
    "guard": ["--checkpoint", "C", "--out", "O"],
}


def generated() -> dict[str, tuple[DataclassArgs, ...]]:
    return {
        "train": cli._train_args(),
        "label": cli._label_args(),
        "train-sb3": (cli._sb3_args(),),
        "guard": (cli._guard_args(),),
    }


def subparser(name: str) -> argparse.ArgumentParser:
    ap = cli.parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def actions(p: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {s: a for a in p._actions for s in a.option_strings}


@pytest.mark.parametrize("command", list(REQUIRED))
def test_every_generated_flag_has_its_fields_default_and_doc(command: str) -> None:
    p = subparser(command)
    acts = actions(p)
    ns = p.parse_args(REQUIRED[command])
    n_flags = 0
    for group in generated()[command]:
        values = group.values(ns)
        for fl in group.flags:
            n_flags += 1
            assert fl.flag in acts, fl.flag
            act = acts[fl.flag]
            want = (
                getattr(group.base, fl.field)
                if group.base is not None
                else field_default(group.cls, fl.field)
            )
            assert fl.default == want
            if act.required:  # no default to compare (a required field, or one the command requires)
                continue
            if fl.parse is None:  # argparse's own default is the field's
                assert act.default == want, (fl.flag, act.default, want)
                assert values[fl.field] == want
            else:  # parsed later: not given, the field keeps its default
                assert act.default is None and fl.field not in values
            help_text = (act.help or "").replace("%%", "%")
            assert help_text.startswith(fl.help) and fl.help, (fl.flag, help_text)


@pytest.mark.parametrize("command", list(REQUIRED))
def test_the_help_is_the_field_doc_where_the_class_is_ours(command: str) -> None:
    from agents.ga import GAConfig
    from dcmotor_env.params import GainBounds

    theirs = {GAConfig, GainBounds}  # documented elsewhere: the CLI gives their help
    for group in generated()[command]:
        if group.cls in theirs:
            continue
        docs = field_docs(group.cls)
        for fl in group.flags:
            meta_help = {f.name: f.metadata.get("help") for f in dataclasses.fields(group.cls)}[fl.field]
            assert meta_help or fl.field in docs, f"{group.cls.__name__}.{fl.field} has no doc"
            assert fl.help == group.cli_text(field_help(group.cls, fl.field), fl.default)


def test_every_field_is_a_flag_or_deliberately_not() -> None:
    """A new field of a config must be given a flag or named here (its default is then the only one)."""
    from agents.closed_loop import ClosedLoopConfig
    from agents.dataset import LabelConfig
    from agents.training import TrainConfig

    not_flags = {
        TrainConfig: {"split_seed", "test_fraction", "val_fraction", "eval_every", "n_eval"},
        ClosedLoopConfig: {"batch", "popsize", "sigma", "val_every", "n_val", "clip_log_ratio", "n_profiles"},
        LabelConfig: {"weights", "duration_s"},
    }
    # LabelConfig.preset: --preset or --plant FILE (experiments.cli._preset), not a generated flag
    nested = {TrainConfig: {"closed_loop", "gain_bounds"}, LabelConfig: {"ga", "preset"}}
    given_apart = {"SB3Config": {"preset"}}  # --preset or --plant FILE
    for group in [g for gs in generated().values() for g in gs]:
        if group.cls not in not_flags and group.cls.__name__ not in ("SB3Config", "IntegralGuard"):
            continue
        flagged = {fl.field for fl in group.flags}
        for f in dataclasses.fields(group.cls):
            assert (
                f.name in flagged
                or f.name in not_flags.get(group.cls, set())
                or f.name in nested.get(group.cls, set())
                or f.name in given_apart.get(group.cls.__name__, set())
            ), f"{group.cls.__name__}.{f.name}: neither a flag nor listed"


def test_the_required_flags_alone_build_the_default_configs(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from dataclasses import replace

    import agents.checkpoint
    import agents.guard
    import experiments.label
    import experiments.train
    import experiments.train_sb3
    from agents.dataset import LabelConfig
    from agents.ga import LABELLER
    from agents.guard import IntegralGuard
    from agents.training import TrainConfig
    from experiments.sb3_config import SB3Config

    monkeypatch.chdir(tmp_path)  # guard locks its --out O before it attaches
    got: dict[str, Any] = {}

    class Done(Exception):
        pass

    def grab(name: str, fn: Any) -> Any:
        @functools.wraps(fn)  # the CLI reads the run options' defaults from the signature
        def f(*a: Any, **k: Any) -> Any:
            got[name] = (a, k)
            raise Done

        return f

    monkeypatch.setattr(experiments.train, "train", grab("train", experiments.train.train))
    monkeypatch.setattr(experiments.label, "run", grab("label", experiments.label.run))
    monkeypatch.setattr(
        experiments.train_sb3, "train_sb3", grab("train-sb3", experiments.train_sb3.train_sb3)
    )
    monkeypatch.setattr(agents.guard, "attach", grab("guard", agents.guard.attach))
    monkeypatch.setattr(agents.checkpoint, "load", lambda *a, **k: None)
    monkeypatch.setattr(cli, "kernels_cached", lambda: True)
    for command, argv in REQUIRED.items():
        with pytest.raises(Done):
            cli.main([command, *argv])
    assert got["train"][0][2] == TrainConfig(kind="lstm")
    assert got["label"][0][1] == LabelConfig(n=5, seed=1, ga=replace(LABELLER, parents_mating=None))
    assert got["guard"][0][2] == IntegralGuard()
    a, k = got["train-sb3"]
    want = SB3Config(algo="ppo")
    assert a[:2] == (want.algo, want.timesteps) and {x: k[x] for x in want.kwargs()} == want.kwargs()
    # the run options' defaults are the functions' own
    assert got["train"][1] == {
        "resume": False,
        "progress": True,
        "force": False,
        "workers": None,
        "backend": "loky",
        "scheduler": None,
    }
    assert got["label"][1]["audit"] == experiments.label.CLI_AUDIT


def test_the_closed_loop_extra_share_default_lives_in_the_dataclass() -> None:
    from agents.closed_loop import EXTRA_SHARE, ClosedLoopConfig

    assert ClosedLoopConfig().extra_share == 0.0
    assert ClosedLoopConfig(extra_data="elsewhere").extra_share == EXTRA_SHARE
    assert "extra_share" not in ClosedLoopConfig().to_dict()  # records stay as they were
    assert ClosedLoopConfig(extra_data="x").to_dict()["extra_share"] == EXTRA_SHARE


def test_perf_is_no_longer_a_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        cli.main(["perf"])
    assert e.value.code == 2 and "invalid choice: 'perf'" in capsys.readouterr().err


def test_summaries_are_at_most_ten_lines_and_name_the_full_record(tmp_path: Path) -> None:
    res = {
        "best_epoch": 40,
        "val_loss": 0.01,
        "dagger_round": 2,
        "val_closed_loop_objective": 0.5,
        "closed_loop": {
            "generations_run": 30,
            "seconds": 900.0,
            "start": "fixed",
            "val_geomean_ratio_before": 1.4,
            "val_geomean_ratio_after": 1.1,
        },
        "epochs_run": 60,
        "stopped_early": True,
        "test_loss": 0.02,
        "test_median_rel_err": {"kp": 0.1, "ki": 0.2, "kd": 0.3},
        "train_seconds": 1000.0,
    }
    lines = cli.train_summary(res, tmp_path)
    assert len(lines) <= cli.SUMMARY_LINES and str(tmp_path / "results.json") in lines[-1]
    assert len(cli.train_summary({"interrupted_after_epoch": 3}, tmp_path)) == 1
    ev = {
        "scenarios": "Scenario.heldout(10, 10000)",
        "objective_geomean": 0.1,
        "objective_median": 0.2,
        "selected_at_timesteps": 100,
        "final_objective_geomean": 0.3,
        "final_objective_median": 0.4,
        "history": [[i, 1.0] for i in range(500)],
    }
    meta = {"algo": "ppo", "train_seconds": 5.0, "timesteps": 200, "timesteps_requested": 150}
    meta |= {"n_envs": 2, "seed": 0, "eval": ev, "sha256": "0" * 64}
    lines = cli.sb3_summary(meta, tmp_path)
    assert len(lines) <= cli.SUMMARY_LINES and str(tmp_path / "model.json") in lines[-1]
    fig = {"n": 5, "geomean_ratio": 1.01, "within_1.10": 1.0, "worst_ratio": 1.05, "worst_condition": 2}
    quality = {
        "labels": {"n": 10, "median_objective_up": 0.01, "median_objective_down": 1.5, "diverged": 0},
        "audit": {"indices": [0, 9], "reference": {}, "all": fig, "up": fig, "down": fig},
    }
    (tmp_path / "quality.json").write_text(json.dumps(quality))
    lines = cli.label_summary(tmp_path, tmp_path / "labels.csv")
    assert len(lines) <= cli.SUMMARY_LINES and str(tmp_path / "quality.json") in lines[-1]


def test_label_and_train_end_with_a_short_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d, t = tmp_path / "d", tmp_path / "t"
    argv = ["label", "--n", "6", "--seed", "3", "--shard-size", "3", "--out", str(d), "--population", "8"]
    argv += ["--generations", "2", "--polish", "0", "--restarts", "1", "--audit", "0", "--workers", "1"]
    assert cli.main([*argv, "--no-progress"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert (
        len(out) <= cli.SUMMARY_LINES and out[0] == f"wrote {d / 'labels.csv'}" and "quality.json" in out[-1]
    )
    argv = ["train", "--model", "lstm", "--data", str(d), "--out", str(t), "--hidden", "4", "--epochs", "1"]
    assert cli.main([*argv, "--no-progress"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) <= cli.SUMMARY_LINES and str(t / "results.json") in out[-1]
    assert json.loads((t / "results.json").read_text())["epochs_run"] == 1


def test_the_first_compile_is_announced_once(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))  # an empty cache: nothing compiled there
    assert not cli.kernels_cached()
    assert cli.main(["gain-table", "--seed", "-1", "--out", str(tmp_path / "g")]) == 2
    assert len(capsys.readouterr().err.splitlines()) == 1  # not a terminal: the one-line error alone
    monkeypatch.setattr(cli, "interactive", lambda: True)
    argv = ["gain-table", "--seed", "-1", "--out", str(tmp_path / "g")]  # refused before any simulation
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "compiling the simulation kernels (once; cached afterwards)..." and len(err) == 2
    monkeypatch.setattr(cli, "kernels_cached", lambda: True)
    assert cli.main(argv) == 2
    assert len(capsys.readouterr().err.splitlines()) == 1  # cached: the one-line error alone


#: subcommands without a config dataclass: each flag that names a parameter of the function it is passed
#: to takes that parameter's default (one source); the exceptions are the CLI's own choices
RUN_OPTIONS = {
    "reproduce": ("experiments.reproduce", "run"),
    "bench": ("experiments.bench", "run"),
    "heldout": ("experiments.heldout", "run"),
    "robustness": ("experiments.robustness", "run"),
    "gain-table": ("experiments.gain_table", "run"),
}
#: bars at the command line, none by default in the library
CLI_OWN = {("heldout", "progress"): True, ("reproduce", "progress"): True, ("robustness", "progress"): True}


@pytest.mark.parametrize("command", sorted(RUN_OPTIONS))
def test_run_options_take_the_defaults_of_their_function(command: str) -> None:
    import importlib
    import inspect

    mod, name = RUN_OPTIONS[command]
    params = inspect.signature(getattr(importlib.import_module(mod), name)).parameters
    checked = 0
    for act in subparser(command)._actions:
        dest = act.dest
        if dest not in params or params[dest].default is inspect.Parameter.empty or act.required:
            continue
        want = CLI_OWN.get((command, dest), params[dest].default)
        have = act.default
        if dest == "preset":  # None beside --plant, resolved after parsing (experiments.cli._preset)
            assert have is None
            have = subparser(command).get_default("preset_default")
        assert have == want, (command, dest, have, want)
        checked += 1
    assert checked, f"{command}: no flag matched a parameter of {mod}.{name}"


def test_reproduce_ends_with_a_summary_of_at_most_ten_lines(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from functools import partial

    from experiments import reproduce

    # the robustness tables (most of the job's time) print nothing; the main job's tests check them
    monkeypatch.setattr(reproduce, "run", partial(reproduce.run, robustness=False))
    assert cli.main(["reproduce", "--out", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) <= 10 and "report.md" in out[-1], out
