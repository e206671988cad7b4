"""``dcmotor train``: the LSTM (or ANN) gain predictor on a ``dcmotor label`` dataset.

Recipe (paper, Section V.J): MSE, Adam (lr 1e-3), batch 32, up to 200 epochs, early stopping on the
validation loss (patience 20). Split by condition: the dataset's seeded 80/20 split; the validation set is
a seeded 10 % of the training conditions; the test conditions are never used for training or selection.
Inputs are z-scored with the training split's statistics; each gain's error is divided by the training
targets' standard deviation (otherwise Kd, ~0.005, would not count beside Kp and Ki). Seeded and
deterministic on CPU. Tensorboard logs in OUT/tb (``train/loss``, ``val/loss``, ``val/rel_err_*``,
``charts/closed_loop_objective`` every few epochs on validation conditions, hyperparameters as text).
``--resume`` continues from OUT/resume.pt (our own file, loaded with ``weights_only=True``).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import dcmotor_env
from agents import checkpoint as ck
from agents.learned import FEATURE_SPECS
from agents.models import KINDS, ModelConfig, build_torch
from dcmotor_env.actions import ActionMap
from dcmotor_env.files import atomic_write, atomic_write_text
from dcmotor_env.params import NOMINAL_GAINS, RAD_S_PER_RPM, GainBounds, get_preset
from dcmotor_env.scenario import Scenario
from experiments.closed_loop import ClosedLoopConfig
from experiments.dataset import LabelDataset
from experiments.label import settings_diff

RECIPES = ("paper", "extended", "adaptive")
#: hidden sizes of the shipped adaptive LSTM (small: the closed-loop phase runs thousands of rollouts)
ADAPTIVE_HIDDEN = (64, 32)
#: the constant-gain heads the closed-loop phase may start from (``ClosedLoopConfig.start``), besides
#: ``"best"`` and ``"imitation"``: the documented fixed PID and the labels' median
CONSTANT_STARTS = ("fixed", "median-label")


@dataclass(frozen=True)
class TrainConfig:
    """``recipe="paper"``: the three PID features, softplus gains, MSE on gains over their training std.
    ``recipe="extended"``: plus set-point and speed as inputs, and the output and the MSE in the
    env's log-spaced action coordinates (a relative error on each gain, so Kd counts as much as Kp).
    ``recipe="adaptive"`` (ours): ``extended`` plus the armature current as input (it reveals the load),
    inputs recorded from closed-loop rollouts of the labels through the harness, then (with
    ``closed_loop.generations > 0``) CMA-ES on the closed-loop objective."""

    #: network kind
    kind: str = field(default="lstm", metadata={"choices": KINDS})
    #: paper: 3 PID features, softplus gains; extended: + set-point and speed, log-space loss;
    #: adaptive: + armature current, then closed-loop CMA-ES (``--closed-loop-generations``)
    recipe: str = field(default="paper", metadata={"choices": RECIPES})
    #: hidden sizes, comma-separated
    hidden: tuple[int, ...] = (128, 64)
    #: maximum epochs
    epochs: int = 200
    #: sequences per batch
    batch_size: int = 32
    #: Adam learning rate
    lr: float = 1e-3
    #: early-stopping patience (epochs)
    patience: int = 20
    #: training seed
    seed: int = 0
    split_seed: int = 0
    test_fraction: float = 0.2
    val_fraction: float = 0.1
    eval_every: int = 10
    n_eval: int = 8
    #: DAgger rounds after supervised training: roll the current model out on the training conditions,
    #: add the states it visits (labelled with the condition's GA gains), train on
    dagger_rounds: int = 0
    #: epochs per DAgger round
    dagger_epochs: int = 25
    #: CMA-ES on the closed-loop objective after imitation (``experiments.closed_loop``; 0 generations: off)
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)
    #: the box the action head's gains live in (recipes extended and adaptive, not paper; labels outside
    #: it are clipped onto it). The default is the env's (0, 10)^3; a box of gains that are each stable,
    #: such as Kd in [1e-3, 0.05] (docs/model.md, "A box of stable gains"), keeps a scheduler from diverging
    gain_bounds: GainBounds = field(default_factory=GainBounds)
    #: the output layer also sees tanh of the standardised inputs (a skip connection, ``ModelConfig.skip``):
    #: the closed-loop phase, which tunes that layer alone, can then act on the error, integral and
    #: current directly
    head_skip: bool = False

    def __post_init__(self) -> None:
        ints = {"epochs": 1, "batch_size": 1, "patience": 1, "eval_every": 1, "n_eval": 1, "dagger_epochs": 1}
        ints |= {"seed": 0, "split_seed": 0, "dagger_rounds": 0}
        for name, lo in ints.items():
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
                raise ValueError(f"TrainConfig.{name} = {val!r}: must be an int >= {lo}")
        if self.kind not in KINDS:
            raise ValueError(f"TrainConfig.kind = {self.kind!r}: must be one of {KINDS}")
        h = self.hidden
        if (
            isinstance(h, (str, bytes))
            or not isinstance(h, Sequence)
            or not h
            or any(isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < 1 for x in h)
        ):
            raise ValueError(f"TrainConfig.hidden = {h!r}: must be one or more layer sizes, each an int >= 1")
        if not 0 < self.test_fraction < 1:
            raise ValueError(f"TrainConfig.test_fraction = {self.test_fraction!r}: must be in (0, 1)")
        if not isinstance(self.closed_loop, ClosedLoopConfig):
            raise ValueError(f"TrainConfig.closed_loop = {self.closed_loop!r}: must be a ClosedLoopConfig")
        starts = ("best", "imitation", *CONSTANT_STARTS)
        if self.closed_loop.start not in starts:  # refused now, not after the imitation phase
            raise ValueError(f"ClosedLoopConfig.start = {self.closed_loop.start!r}: must be one of {starts}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"TrainConfig.lr = {self.lr!r}: must be > 0")
        if self.recipe not in RECIPES:
            raise ValueError(f"TrainConfig.recipe = {self.recipe!r}: must be one of {RECIPES}")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"TrainConfig.val_fraction = {self.val_fraction!r}: must be in (0, 1)")
        if not isinstance(self.head_skip, bool):
            raise ValueError(f"TrainConfig.head_skip = {self.head_skip!r}: must be true or false")
        if not isinstance(self.gain_bounds, GainBounds):
            raise ValueError(f"TrainConfig.gain_bounds = {self.gain_bounds!r}: must be a GainBounds")
        if self.recipe == "paper" and self.gain_bounds != GainBounds():
            raise ValueError(
                f"TrainConfig.gain_bounds = {self.gain_bounds!r}: the paper recipe's softplus head has no"
                " box; gain bounds need recipe 'extended' or 'adaptive'"
            )


def _atomic_torch_save(obj: Any, path: Path) -> None:
    import torch

    atomic_write(path, lambda f: torch.save(obj, f))


def rollout(ctrl: Any, scenarios: list[Scenario], preset: str) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop runs of ``ctrl`` on ``scenarios`` through the evaluation harness: the raw inputs it saw
    at each decision (N, T, n) and each run's objective. After a divergence the last inputs are repeated."""
    from agents.learned import INFO_KEYS, feature_rows
    from dcmotor_env.evaluation import evaluate

    keys = INFO_KEYS[ctrl.spec]
    runs = evaluate([("train", ctrl)], scenarios, preset, trace_keys=keys)
    plant = get_preset(preset)
    t_steps = max(s.grid(plant)[0] for s in scenarios)
    feats = np.empty((len(runs), t_steps, ctrl.model_config.n_features))
    for k, r in enumerate(runs):
        f = feature_rows({key: r.trace[key] for key in keys}, ctrl.spec)
        feats[k, : len(f)] = f
        feats[k, len(f) :] = f[-1]
    return feats, np.array([r.objective for r in runs])


def _closed_loop(
    kind: str, weights: dict[str, np.ndarray], meta: dict[str, Any], scs: list[Scenario]
) -> float:
    """Median closed-loop objective of the model with ``weights`` on ``scs``."""
    from dcmotor_env.evaluation import evaluate

    runs = evaluate([("validation", _controller(kind, weights, meta))], scs, meta["preset"])
    return float(np.median([r.objective for r in runs]))


class LabelSchedule:
    """Batched controller that applies each condition's label gains (to record the inputs a scheduler
    sees along the labels' own closed-loop rollouts)."""

    batched = True

    def __init__(self, scenarios: list[Scenario], gains: np.ndarray) -> None:
        self._by = {_key(s): g for s, g in zip(scenarios, gains, strict=True)}
        self._action = np.zeros((0, 3))

    def reset(self, seed: int | None = None, task: Any = None) -> None:
        self._action = task.action_map.to_action(np.array([self._by[_key(s)] for s in task.scenarios]))

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        return self._action.astype(np.float32)


def _key(s: Scenario) -> str:
    return json.dumps(s.to_dict(), sort_keys=True)


def label_rollout_inputs(ds: LabelDataset, spec: str, progress: bool = False) -> np.ndarray:
    """(N, T, n) inputs of feature spec ``spec`` along each condition's label rollout (harness;
    ``progress``: its bar)."""
    from agents.learned import INFO_KEYS, feature_rows
    from dcmotor_env.evaluation import evaluate

    scs = ds.scenarios(np.arange(len(ds)))
    keys = INFO_KEYS[spec]
    runs = evaluate(
        [("labels", LabelSchedule(scs, ds.gains))], scs, ds.preset, trace_keys=keys, progress=progress
    )
    t_steps = scs[0].grid(get_preset(ds.preset))[0]
    out = np.empty((len(runs), t_steps, len(FEATURE_SPECS[spec]["names"])))
    for k, r in enumerate(runs):
        f = feature_rows({key: r.trace[key] for key in keys}, spec)
        out[k, : len(f)] = f
        out[k, len(f) :] = f[-1]
    return out


def _weights(model: Any) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}


def _mse(model: Any, scale: Any, xb: Any, yb: Any) -> Any:
    """Mean squared error of every step's output against the sequence's constant target, per gain scale."""
    return (((model(xb) - yb[:, None, :]) / scale) ** 2).mean()


def _controller(kind: str, weights: dict[str, np.ndarray], meta: dict[str, Any]) -> Any:
    from agents.lstm import LSTMController
    from agents.mlp import ANNController

    return (LSTMController if kind == "lstm" else ANNController)(weights, meta)


def _dagger(
    cfg: TrainConfig,
    out: Path,
    ds: LabelDataset,
    fit_idx: np.ndarray,
    val_idx: np.ndarray,
    mean: np.ndarray,
    std: np.ndarray,
    x: Any,
    y: Any,
    s: Any,
    model: Any,
    opt: Any,
    gen: Any,
    writer_dir: Path,
    progress: bool = False,
) -> None:
    """DAgger rounds; model selection by the closed-loop median objective on the validation conditions.
    ``progress``: a bar of the rounds on stderr."""
    import torch
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(writer_dir))
    weights, meta = ck.load(out)
    preset = meta["preset"]
    fit_scs = ds.scenarios(fit_idx)
    val_scs = ds.scenarios(val_idx)
    best_j, best_round = _closed_loop(cfg.kind, weights, meta, val_scs), 0
    writer.add_scalar("dagger/val_closed_loop_objective", best_j, 0)
    model.load_state_dict({k: torch.from_numpy(v) for k, v in weights.items()})
    xs, ys = [x[torch.from_numpy(fit_idx)]], [y[torch.from_numpy(fit_idx)]]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.dagger_rounds, unit="round", desc="DAgger")
    for r in range(1, cfg.dagger_rounds + 1):
        w_now = _weights(model)
        raw, _ = rollout(_controller(cfg.kind, w_now, meta), fit_scs, preset)
        xs.append(torch.from_numpy(((raw - mean) / std).astype(np.float32)))
        ys.append(y[torch.from_numpy(fit_idx)])
        xa, ya = torch.cat(xs), torch.cat(ys)
        for _ in range(cfg.dagger_epochs):
            model.train()
            perm = torch.randperm(xa.shape[0], generator=gen)
            for b in range(0, perm.numel(), cfg.batch_size):
                idx = perm[b : b + cfg.batch_size]
                opt.zero_grad()
                loss = _mse(model, s, xa[idx], ya[idx])
                loss.backward()
                opt.step()
        model.eval()
        w_now = _weights(model)
        j = _closed_loop(cfg.kind, w_now, meta, val_scs)
        writer.add_scalar("dagger/val_closed_loop_objective", j, r)
        if j < best_j:
            best_j, best_round = j, r
            res = {**meta["results"], "dagger_round": r, "val_closed_loop_objective": j}
            ck.save(out, w_now, {**meta, "results": res})
        if bar is not None:
            bar.update(1)
            bar.set_postfix(val_objective=f"{j:.4g}", best_round=best_round)
    if bar is not None:
        bar.close()
    writer.close()
    atomic_write_text(
        out / "dagger.json", json.dumps({"best_round": best_round, "val_objective": best_j}) + "\n"
    )


def constant_head(ctrl: Any, weights: dict[str, np.ndarray], gains: Any) -> dict[str, np.ndarray]:
    """A head that outputs the constant ``gains`` (Kp, Ki, Kd) whatever the network computes: a stable
    start for the closed-loop search."""
    g = np.asarray(gains, dtype=np.float64)
    w = np.zeros_like(weights["head.weight"])
    if ctrl.model_config.head == "softplus":  # softplus^-1
        g = np.maximum(g, 1e-6)
        b = g + np.log(-np.expm1(-g))
    else:
        b = np.arctanh(np.clip(ctrl.target_map.to_action(g), -1 + 1e-6, 1 - 1e-6))  # a gain on its bound
    return {"head.weight": w, "head.bias": b.astype(weights["head.bias"].dtype)}


def _extra_dataset(cfg: TrainConfig, ds: LabelDataset) -> LabelDataset | None:
    """The closed-loop phase's second dataset (``ClosedLoopConfig.extra_data``), loaded and checked
    against the training data's preset before the imitation phase spends its minutes."""
    if cfg.closed_loop.extra_data is None:
        return None
    extra = LabelDataset.load(cfg.closed_loop.extra_data)
    if extra.preset != ds.preset:
        raise ValueError(
            f"--closed-loop-extra {cfg.closed_loop.extra_data}: labelled for preset {extra.preset!r},"
            f" the training data for {ds.preset!r}"
        )
    return extra


def _closed_loop_phase(
    cfg: TrainConfig,
    out: Path,
    ds: LabelDataset,
    extra: LabelDataset | None,
    fit_idx: np.ndarray,
    val_idx: np.ndarray,
    writer_dir: Path,
    workers: int,
    progress: bool = False,
) -> None:
    """CMA-ES on the head of the selected checkpoint (``experiments.closed_loop``); keeps the best on
    validation and records the phase in the checkpoint and in ``closed_loop.json``. ``progress``: a bar
    of the generations on stderr."""
    from torch.utils.tensorboard import SummaryWriter

    from experiments.closed_loop import finetune_head

    writer = SummaryWriter(str(writer_dir))
    weights, meta = ck.load(out)
    ref = ds.arrays["objective"]
    val = val_idx[: cfg.closed_loop.n_val]
    # constant-gain starts: the documented fixed PID and the labels' median in action coordinates
    ctrl = _controller(cfg.kind, weights, meta)
    median = ctrl.target_map.to_gains(np.median(ctrl.target_map.to_action(ds.gains[fit_idx]), axis=0))
    starts = {
        name: constant_head(ctrl, weights, gains)
        for name, gains in zip(CONSTANT_STARTS, (NOMINAL_GAINS, median), strict=True)
    }
    extra_scs: list[Scenario] = [] if extra is None else extra.scenarios(range(len(extra)))
    extra_ref = np.zeros(0) if extra is None else extra.arrays["objective"]
    best, summary = finetune_head(
        lambda w: _controller(cfg.kind, w, meta),
        weights,
        meta["preset"],
        ds.scenarios(fit_idx),
        ref[fit_idx],
        ds.scenarios(val),
        ref[val],
        cfg.closed_loop,
        cfg.seed,
        log=lambda tag, v, step: writer.add_scalar(tag, v, step),
        starts=starts,
        workers=workers,
        extra_scs=extra_scs,
        extra_ref=extra_ref,
        progress=progress,
    )
    if extra is not None:
        summary["extra_dataset"] = {"path": cfg.closed_loop.extra_data, "config_hash": extra.config_hash}
    writer.close()
    results = {**meta["results"], "closed_loop": {k: v for k, v in summary.items() if k != "history"}}
    ck.save(out, best, {**meta, "results": results})
    atomic_write_text(out / "closed_loop.json", json.dumps(summary, indent=1) + "\n")


def train(
    data: str | os.PathLike[str],
    out: str | os.PathLike[str],
    cfg: TrainConfig,
    *,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    force: bool = False,
    workers: int | None = None,
) -> dict[str, Any]:
    """Train and write the checkpoint into ``out``; returns the training results.

    ``workers``: processes of the closed-loop phase (None: all cores); the weights do not depend on it.

    ``stop_after`` ends the run after that many epochs as an interruption would (tests of ``resume``).
    """
    from dcmotor_env.files import folder_lock

    out = Path(out)
    for flag, folder in (("--data", data), ("--closed-loop-extra", cfg.closed_loop.extra_data)):
        if folder is not None and not (Path(folder) / "manifest.json").is_file():  # before --out exists
            raise ValueError(f"{flag} {folder}: not a `dcmotor label` folder (it holds no manifest.json)")
    with folder_lock(out):
        if (out / "results.json").exists() and not (resume or force):
            raise ValueError(
                f"--out {out}: holds a finished checkpoint; pass --force to overwrite it, or choose another"
                " --out"
            )
        from joblib import cpu_count

        w = cpu_count() if workers is None else workers
        if isinstance(w, bool) or not isinstance(w, int) or w < 1:
            raise ValueError(f"workers = {workers!r}: must be an int >= 1 (or None: all cores)")
        return _train_locked(data, out, cfg, resume, progress, stop_after, w)


def _train_locked(
    data: str | os.PathLike[str],
    out: Path,
    cfg: TrainConfig,
    resume: bool,
    progress: bool,
    stop_after: int | None,
    workers: int,
) -> dict[str, Any]:
    import torch
    from torch.utils.tensorboard import SummaryWriter

    torch.manual_seed(cfg.seed)
    torch.use_deterministic_algorithms(True)
    ds = LabelDataset.load(data)
    extra = _extra_dataset(cfg, ds)
    split = ds.split(cfg.split_seed, cfg.test_fraction)
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 1]))
    tr_idx = rng.permutation(split.train)
    n_val = max(1, round(cfg.val_fraction * tr_idx.size))
    val_idx, fit_idx = np.sort(tr_idx[:n_val]), np.sort(tr_idx[n_val:])
    if fit_idx.size == 0:
        raise ValueError(
            f"--data {data}: {len(ds)} conditions leave none to fit on after the test and validation"
            " splits; training needs at least 3 (label more with a larger --n)"
        )
    raw = ds.features
    if cfg.recipe == "extended":  # set-point (constant) and speed = set-point - error
        sp = np.broadcast_to(ds.conditions[:, 1, None, None] * RAD_S_PER_RPM, raw[..., :1].shape)
        raw = np.concatenate([raw, sp, sp - raw[..., :1]], axis=-1)
    elif cfg.recipe == "adaptive":
        raw = label_rollout_inputs(ds, "adaptive", progress)
    flat = raw[split.train].reshape(-1, raw.shape[-1])
    mean, std = flat.mean(axis=0), np.maximum(flat.std(axis=0), 1e-12)
    x_all = ((raw - mean) / std).astype(np.float32)
    amap = ActionMap(cfg.gain_bounds)
    if cfg.recipe == "paper":
        y_all = ds.gains.astype(np.float32)
        scale = np.maximum(y_all[split.train].std(axis=0), 1e-6).astype(np.float32)
        target_space: dict[str, Any] = {"head": "softplus", "units": "gains", "loss_scale": scale.tolist()}
    else:
        y_all = amap.to_action(ds.gains).astype(np.float32)
        scale = np.ones(3, dtype=np.float32)
        target_space = {
            "head": "action",
            "action_map": {
                "low": list(amap.bounds.low),
                "high": list(amap.bounds.high),
                "kind": amap.kind,
                "decades": list(amap.decades),
            },
        }
    head = "softplus" if cfg.recipe == "paper" else "action"
    mcfg = ModelConfig(
        kind=cfg.kind, n_features=raw.shape[-1], hidden=cfg.hidden, head=head, skip=cfg.head_skip
    )
    model = build_torch(mcfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    meta_base: dict[str, Any] = {
        "model": mcfg.to_dict(),
        "model_kind": cfg.kind,
        "normalization": {"mean": mean.tolist(), "std": std.tolist()},
        "target_space": target_space,
        "feature_spec": FEATURE_SPECS[cfg.recipe],
        "dataset": {"path": str(data), "config_hash": ds.config_hash, "split_hash": ds.split_hash(split)},
        "split": {
            "seed": cfg.split_seed,
            "test_fraction": cfg.test_fraction,
            "n_train": int(fit_idx.size),
            "n_val": int(val_idx.size),
            "n_test": int(split.test.size),
        },
        "preset": ds.preset,
        "plant": get_preset(ds.preset).to_dict(),
        "env_id": dcmotor_env.ENV_ID,
        "package_version": dcmotor_env.__version__,
        "train_config": {**asdict(cfg), "hidden": list(cfg.hidden)},
    }

    def rel_gain_error(pred: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Median relative error of each predicted gain (in gains, whatever the head)."""
        g = pred if cfg.recipe == "paper" else amap.to_gains(pred)
        true = ds.gains[idx]
        return np.median(np.abs(g - true) / np.maximum(np.abs(true), 1e-6), axis=0)

    x = torch.from_numpy(x_all)
    y = torch.from_numpy(y_all)
    s = torch.from_numpy(scale)

    def loss_of(idx: np.ndarray | torch.Tensor) -> torch.Tensor:
        return _mse(model, s, x[idx], y[idx])

    state_path = out / "resume.pt"
    start, best, best_epoch, bad = 0, math.inf, -1, 0
    if resume and state_path.exists():
        try:
            st = torch.load(state_path, weights_only=True)
            old_cfg, old_data = st["train_config"], st["dataset_hash"]
        except Exception as e:  # truncated, corrupt or not ours: weights_only refuses anything but data
            raise ck.CheckpointError(
                f"{state_path}: unreadable ({type(e).__name__}: {str(e)[:80]}); delete it to start over"
            ) from None
        diffs = settings_diff(old_cfg, meta_base["train_config"])
        if old_data != ds.config_hash:
            diffs.append(f"dataset: {old_data} in the folder, {ds.config_hash} now")
        if diffs:
            raise ValueError(
                f"refusing to resume {state_path}: it was made with other settings ("
                + "; ".join(diffs)
                + "); use another --out or drop --resume"
            )
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optim"])
        gen.set_state(st["gen"])
        torch.set_rng_state(st["torch_rng"])
        start, best, best_epoch, bad = (
            int(st["epoch"]) + 1,
            float(st["best"]),
            int(st["best_epoch"]),
            int(st["bad"]),
        )
    writer = SummaryWriter(str(out / "tb"))
    if start == 0:
        hp = "\n".join(f"|{k}|{v}|" for k, v in meta_base["train_config"].items())
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + hp)
    val_scs = ds.scenarios(val_idx[: cfg.n_eval])
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.epochs, initial=start, unit="epoch", desc=f"train {cfg.kind}")
    t0 = time.perf_counter()
    fit_t = torch.from_numpy(fit_idx)
    val_t = torch.from_numpy(val_idx)
    epoch = start - 1
    for epoch in range(start, cfg.epochs):
        model.train()
        perm = fit_t[torch.randperm(fit_t.numel(), generator=gen)]
        tot = 0.0
        for b in range(0, perm.numel(), cfg.batch_size):
            idx = perm[b : b + cfg.batch_size]
            opt.zero_grad()
            loss = loss_of(idx)
            loss.backward()
            opt.step()
            tot += loss.item() * idx.numel()
        model.eval()
        with torch.no_grad():
            vloss = float(loss_of(val_t))
            pred = model(x[val_t])[:, -1, :].numpy()
        rel = rel_gain_error(pred, val_idx)
        writer.add_scalar("train/loss", tot / fit_idx.size, epoch)
        writer.add_scalar("val/loss", vloss, epoch)
        for k, name in enumerate(("kp", "ki", "kd")):
            writer.add_scalar(f"val/rel_err_{name}", float(rel[k]), epoch)
        if vloss < best:
            best, best_epoch, bad = vloss, epoch, 0
            weights = _weights(model)
            ck.save(out, weights, {**meta_base, "results": {"best_epoch": epoch, "val_loss": vloss}})
        else:
            bad += 1
        if (epoch + 1) % cfg.eval_every == 0 and val_scs:
            w_now = _weights(model)
            j = _closed_loop(cfg.kind, w_now, meta_base, val_scs)
            writer.add_scalar("charts/closed_loop_objective", j, epoch)
        _atomic_torch_save(
            {
                "model": model.state_dict(),
                "optim": opt.state_dict(),
                "gen": gen.get_state(),
                "torch_rng": torch.get_rng_state(),
                "epoch": epoch,
                "best": best,
                "best_epoch": best_epoch,
                "bad": bad,
                "train_config": meta_base["train_config"],
                "dataset_hash": ds.config_hash,
            },
            state_path,
        )
        if bar is not None:
            bar.update(1)
            bar.set_postfix(train=f"{tot / fit_idx.size:.4f}", val=f"{vloss:.4f}", best=best_epoch)
        if bad >= cfg.patience:
            break
        if stop_after is not None and epoch + 1 >= stop_after:
            if bar is not None:
                bar.close()
            writer.close()
            return {"interrupted_after_epoch": epoch}
    if bar is not None:
        bar.close()
    writer.close()
    if cfg.dagger_rounds and not (out / "dagger.json").exists():
        _dagger(
            cfg,
            out,
            ds,
            fit_idx,
            val_idx,
            mean,
            std,
            x,
            y,
            s,
            model,
            opt,
            gen,
            writer_dir=out / "tb",
            progress=progress,
        )
    if cfg.closed_loop.generations and not (out / "closed_loop.json").exists():
        _closed_loop_phase(cfg, out, ds, extra, fit_idx, val_idx, out / "tb", workers, progress)
    # test-set figures of the selected weights
    weights, meta = ck.load(out)
    model.load_state_dict({k: torch.from_numpy(v) for k, v in weights.items()})
    model.eval()
    te = torch.from_numpy(split.test)
    with torch.no_grad():
        tloss = float(loss_of(te))
        tpred = model(x[te])[:, -1, :].numpy()
    trel = rel_gain_error(tpred, split.test)
    results = {
        **meta["results"],
        "epochs_run": epoch + 1,
        "stopped_early": epoch + 1 < cfg.epochs,
        "test_loss": tloss,
        "test_median_rel_err": dict(zip(("kp", "ki", "kd"), map(float, trel), strict=True)),
        "train_seconds": time.perf_counter() - t0,
    }
    ck.save(out, weights, {**meta, "results": results})
    atomic_write_text(out / "results.json", json.dumps(results, indent=1) + "\n")
    return results
