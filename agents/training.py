"""Training of the LSTM (or ANN) gain predictor: one function per phase, weights passed in memory.

Recipe (paper, Section V.J): MSE, Adam (lr 1e-3), batch 32, up to 200 epochs, early stopping on the
validation loss (patience 20). Split by condition: the dataset's seeded 80/20 split; the validation set is
a seeded 10 % of the training conditions; the test conditions are never used for training or selection.
Inputs are z-scored with the training split's statistics; each gain's error is divided by the training
targets' standard deviation (otherwise Kd, ~0.005, would not count beside Kp and Ki). Seeded and
deterministic on CPU.

The phases, in order, share one :class:`Prepared` (the inputs, the targets, the torch model, its
optimiser and its generator: DAgger continues the imitation's optimiser and random stream):

- :func:`prepare`: the split, the inputs of the recipe, the network and the checkpoint metadata;
- :func:`imitation`: supervised epochs with early stopping -> the best weights on validation;
- :func:`dagger`: DAgger rounds, selected by the closed-loop objective on validation -> weights;
- :func:`closed_loop`: CMA-ES on the head (``agents.closed_loop``) -> weights and its summary;
- :func:`test_figures`: the test-set loss and gain errors of the selected weights.

Weights are dicts of numpy arrays. Nothing here writes files: the callbacks (``log`` for tensorboard
scalars, ``on_best`` and ``on_epoch`` for the checkpoint and the resume state) are the caller's
(``dcmotor train``, ``experiments.train``).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

import dcmotor_env
from agents.closed_loop import ClosedLoopConfig, finetune_head
from agents.dataset import LabelDataset, Split, training_record
from agents.learned import FEATURE_SPECS
from agents.models import KINDS, ModelConfig, build_torch
from dcmotor_env.actions import ActionMap
from dcmotor_env.params import NOMINAL_GAINS, RAD_S_PER_RPM, GainBounds, PlantConfig, get_preset
from dcmotor_env.scenario import Scenario

RECIPES = ("paper", "extended", "adaptive")
#: hidden sizes of the shipped adaptive LSTM (small: the closed-loop phase runs thousands of rollouts)
ADAPTIVE_HIDDEN = (64, 32)
#: the constant-gain heads the closed-loop phase may start from (``ClosedLoopConfig.start``), besides
#: ``"best"`` and ``"imitation"``: the documented fixed PID and the labels' median
CONSTANT_STARTS = ("fixed", "median-label")


#: fewer fitting conditions than this draw ``FewConditionsWarning``
FEW_CONDITIONS = 50
#: the largest mean or spread of an input that is standardised (float32, and written to checkpoint.json)
MAX_INPUT = 1e15


class FewConditionsWarning(UserWarning):
    """A training set too small for the model to generalise (the fit still runs)."""


class TrainingDiverged(ValueError):
    """The training loss became NaN or infinite (a learning rate too large for the data)."""


#: the largest hidden layer, the most layers and the most parameters ``TrainConfig`` accepts (the paper's
#: LSTM, 128 and 64 units: 0.1 M parameters; 10 M with Adam's state take about 160 MB)
MAX_HIDDEN = 4096
MAX_LAYERS = 8
MAX_PARAMETERS = 10_000_000
#: seeds are numpy / torch seeds: below 2**63
MAX_SEED = 2**63 - 1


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
    #: CMA-ES on the closed-loop objective after imitation (``agents.closed_loop``; 0 generations: off)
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
            if val > MAX_SEED:  # numpy and torch take 64-bit seeds and counts
                raise ValueError(f"TrainConfig.{name} = {val!r}: must be below 2**63")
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
        if max(h) > MAX_HIDDEN or len(h) > MAX_LAYERS:
            # refused before torch tries to allocate (4 h)^2 floats
            raise ValueError(
                f"TrainConfig.hidden = {tuple(h)!r}: must be at most {MAX_LAYERS} layers of at most"
                f" {MAX_HIDDEN} units"
            )
        # the largest inputs (the adaptive recipe's 6) and the LSTM's 4 gates: an upper bound
        n = sum(math.prod(shape) for shape in ModelConfig("lstm", 6, tuple(h)).weight_shapes().values())
        if n > MAX_PARAMETERS:
            raise ValueError(
                f"TrainConfig.hidden = {tuple(h)!r}: a network of up to {n:,} parameters; at most"
                f" {MAX_PARAMETERS:,} (the paper's 128, 64 has 0.1 M)"
            )
        if not 0 < self.test_fraction < 1:
            raise ValueError(f"TrainConfig.test_fraction = {self.test_fraction!r}: must be in (0, 1)")
        if not isinstance(self.closed_loop, ClosedLoopConfig):
            raise ValueError(f"TrainConfig.closed_loop = {self.closed_loop!r}: must be a ClosedLoopConfig")
        starts = ("best", "imitation", *CONSTANT_STARTS)
        if self.closed_loop.start not in starts:  # refused now, not after the imitation phase
            raise ValueError(f"ClosedLoopConfig.start = {self.closed_loop.start!r}: must be one of {starts}")
        if not (0 < self.lr <= 1):  # Adam's steps are about lr: beyond 1 the weights only blow up
            raise ValueError(f"TrainConfig.lr = {self.lr!r}: must be in (0, 1]")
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


def meta_plant(meta: dict[str, Any]) -> PlantConfig:
    """The plant a model's metadata records (its dataset's), by its settings, not its name."""
    from agents.artifacts import recorded_plant

    return recorded_plant(meta.get("plant"), str(meta["preset"])) or get_preset(str(meta["preset"]))


def rollout(ctrl: Any, scenarios: list[Scenario], preset: str | PlantConfig) -> tuple[np.ndarray, np.ndarray]:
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


def closed_loop_objective(
    kind: str, weights: dict[str, np.ndarray], meta: dict[str, Any], scs: list[Scenario]
) -> float:
    """Median closed-loop objective of the model with ``weights`` on ``scs``."""
    from dcmotor_env.evaluation import evaluate

    runs = evaluate([("validation", controller(kind, weights, meta))], scs, meta_plant(meta))
    return float(np.median([r.objective for r in runs]))


class LabelSchedule:
    """Batched controller that applies each condition's label gains (to record the inputs a scheduler
    sees along the labels' own closed-loop rollouts)."""

    batched = True

    def __init__(self, scenarios: list[Scenario], gains: np.ndarray) -> None:
        self._by = {scenario_key(s): g for s, g in zip(scenarios, gains, strict=True)}
        self._action = np.zeros((0, 3))

    def reset(self, seed: int | None = None, task: Any = None) -> None:
        self._action = task.action_map.to_action(
            np.array([self._by[scenario_key(s)] for s in task.scenarios])
        )

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        return self._action.astype(np.float32)


def scenario_key(s: Scenario) -> str:
    """A scenario as a dict key (its JSON)."""
    return json.dumps(s.to_dict(), sort_keys=True)


def label_rollout_inputs(ds: LabelDataset, spec: str, progress: bool = False) -> np.ndarray:
    """(N, T, n) inputs of feature spec ``spec`` along each condition's label rollout (harness;
    ``progress``: its bar)."""
    from agents.learned import INFO_KEYS, feature_rows
    from dcmotor_env.evaluation import evaluate

    scs = ds.scenarios(np.arange(len(ds)))
    keys = INFO_KEYS[spec]
    runs = evaluate(
        [("labels", LabelSchedule(scs, ds.gains))], scs, ds.plant, trace_keys=keys, progress=progress
    )
    t_steps = scs[0].grid(ds.plant)[0]
    out = np.empty((len(runs), t_steps, len(FEATURE_SPECS[spec]["names"])))
    for k, r in enumerate(runs):
        f = feature_rows({key: r.trace[key] for key in keys}, spec)
        out[k, : len(f)] = f
        out[k, len(f) :] = f[-1]
    return out


def weights_of(model: Any) -> dict[str, np.ndarray]:
    """The torch model's parameters as numpy arrays (copies)."""
    return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}


def mse(model: Any, scale: Any, xb: Any, yb: Any) -> Any:
    """Mean squared error of every step's output against the sequence's constant target, per gain scale."""
    return (((model(xb) - yb[:, None, :]) / scale) ** 2).mean()


def controller(kind: str, weights: dict[str, np.ndarray], meta: dict[str, Any]) -> Any:
    """The numpy controller (``agents.lstm`` or ``agents.mlp``) of ``weights`` and checkpoint ``meta``."""
    from agents.lstm import LSTMController
    from agents.mlp import ANNController

    return (LSTMController if kind == "lstm" else ANNController)(weights, meta)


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


#: ``log(tag, value, step)``: where a phase reports its scalars (tensorboard in ``dcmotor train``)
Log = Callable[[str, float, int], None]
#: ``on_best(weights, results)``: a phase found weights better on validation than any before
OnBest = Callable[[dict[str, np.ndarray], dict[str, Any]], object]


def _no_log(tag: str, value: float, step: int) -> None:
    pass


def _no_best(weights: dict[str, np.ndarray], results: dict[str, Any]) -> None:
    pass


@dataclass
class Prepared:
    """What the phases of one training run share: the dataset and its splits, the standardised inputs
    ``x`` and the targets ``y`` of every condition (torch tensors), the per-gain loss scale ``s``, the
    torch model, its Adam optimiser and its batch generator, and the checkpoint metadata (``meta``,
    without ``results``)."""

    cfg: TrainConfig
    ds: LabelDataset
    split: Split
    fit_idx: np.ndarray
    val_idx: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    amap: ActionMap
    x: Any
    y: Any
    s: Any
    model: Any
    opt: Any
    gen: Any
    meta: dict[str, Any]

    def loss_of(self, idx: Any) -> Any:
        """The loss of the current model on the conditions ``idx``."""
        return mse(self.model, self.s, self.x[idx], self.y[idx])

    def rel_gain_error(self, pred: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Median relative error of each predicted gain (in gains, whatever the head)."""
        g = pred if self.cfg.recipe == "paper" else self.amap.to_gains(pred)
        true = self.ds.gains[idx]
        return np.median(np.abs(g - true) / np.maximum(np.abs(true), 1e-6), axis=0)


def prepare(cfg: TrainConfig, ds: LabelDataset, data: str, progress: bool = False) -> Prepared:
    """Seed torch, split ``ds`` (``data``: its folder, as recorded in the metadata), build the recipe's
    inputs and targets, the network and its optimiser. ``progress``: the bar of the adaptive recipe's
    label rollouts."""
    import torch

    torch.manual_seed(cfg.seed)
    torch.use_deterministic_algorithms(True)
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
    if fit_idx.size < FEW_CONDITIONS:
        warnings.warn(
            f"--data {data}: {len(ds)} conditions leave {fit_idx.size} to fit on; a model fitted on fewer"
            f" than {FEW_CONDITIONS} generalises poorly (label more with a larger --n)",
            FewConditionsWarning,
            stacklevel=2,
        )
    raw = ds.features
    if cfg.recipe == "extended":  # set-point (constant) and speed = set-point - error
        sp = np.broadcast_to(ds.conditions[:, 1, None, None] * RAD_S_PER_RPM, raw[..., :1].shape)
        raw = np.concatenate([raw, sp, sp - raw[..., :1]], axis=-1)
    elif cfg.recipe == "adaptive":
        raw = label_rollout_inputs(ds, "adaptive", progress)
    flat = raw[split.train].reshape(-1, raw.shape[-1])
    with np.errstate(over="ignore", invalid="ignore"):
        mean, std = flat.mean(axis=0), np.maximum(flat.std(axis=0), 1e-12)
        x_all = ((raw - mean) / std).astype(np.float32)
    bad = ~(np.isfinite(mean) & np.isfinite(std) & (np.abs(mean) < MAX_INPUT) & (std < MAX_INPUT))
    if bad.any() or not np.all(np.isfinite(x_all)):
        k = int(np.argmax(bad)) if bad.any() else 0
        raise ValueError(
            f"--data {data}: input {k} of recipe {cfg.recipe!r} has mean {mean[k]:.3g} and std {std[k]:.3g}"
            f" over the training conditions: the inputs must be finite and below {MAX_INPUT:g} in size"
            " (a label shard with out-of-range features?)"
        )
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
    meta: dict[str, Any] = {
        "model": mcfg.to_dict(),
        "model_kind": cfg.kind,
        "normalization": {"mean": mean.tolist(), "std": std.tolist()},
        "target_space": target_space,
        "feature_spec": FEATURE_SPECS[cfg.recipe],
        "dataset": {"path": str(data), "config_hash": ds.config_hash, "split_hash": ds.split_hash(split)},
        "training_conditions": training_record(ds, split.train),
        "split": {
            "seed": cfg.split_seed,
            "test_fraction": cfg.test_fraction,
            "n_train": int(fit_idx.size),
            "n_val": int(val_idx.size),
            "n_test": int(split.test.size),
        },
        "preset": ds.preset,
        "plant": ds.plant.to_dict(),
        "env_id": dcmotor_env.ENV_ID,
        "package_version": dcmotor_env.__version__,
        "train_config": {**asdict(cfg), "hidden": list(cfg.hidden)},
    }
    x = torch.from_numpy(x_all)
    y = torch.from_numpy(y_all)
    s = torch.from_numpy(scale)
    return Prepared(cfg, ds, split, fit_idx, val_idx, mean, std, amap, x, y, s, model, opt, gen, meta)


@dataclass(frozen=True)
class ImitationState:
    """Where the imitation phase stands after an epoch (what resuming needs besides the torch state)."""

    epoch: int
    best: float
    best_epoch: int
    bad: int


def training_state(p: Prepared, at: ImitationState) -> dict[str, Any]:
    """The state :func:`restore` resumes the imitation phase from (torch tensors and numbers)."""
    import torch

    return {
        "model": p.model.state_dict(),
        "optim": p.opt.state_dict(),
        "gen": p.gen.get_state(),
        "torch_rng": torch.get_rng_state(),
        "epoch": at.epoch,
        "best": at.best,
        "best_epoch": at.best_epoch,
        "bad": at.bad,
        "train_config": p.meta["train_config"],
        "dataset_hash": p.ds.config_hash,
    }


def restore(p: Prepared, st: dict[str, Any]) -> ImitationState:
    """Put the model, the optimiser and the random streams back as :func:`training_state` recorded
    them; returns where the imitation phase stood."""
    import torch

    p.model.load_state_dict(st["model"])
    p.opt.load_state_dict(st["optim"])
    p.gen.set_state(st["gen"])
    torch.set_rng_state(st["torch_rng"])
    return ImitationState(int(st["epoch"]), float(st["best"]), int(st["best_epoch"]), int(st["bad"]))


@dataclass(frozen=True)
class Imitation:
    """The imitation phase's outcome: the best weights of its epochs and their results (None when no
    epoch of this call beat the resumed best), the epochs run in all, and whether ``stop_after`` ended it."""

    weights: dict[str, np.ndarray] | None
    results: dict[str, Any] | None
    epochs_run: int
    interrupted: bool


def imitation(
    p: Prepared,
    start: ImitationState | None = None,
    *,
    log: Log = _no_log,
    on_best: OnBest = _no_best,
    on_epoch: Callable[[ImitationState], None] | None = None,
    progress: bool = False,
    stop_after: int | None = None,
) -> Imitation:
    """Supervised epochs on the GA labels, from ``start`` (:func:`restore`; None: the first epoch) up to
    ``cfg.epochs`` or the early stop. ``on_best``: each new best on the validation loss; ``on_epoch``:
    after every epoch (to save :func:`training_state`); ``stop_after``: end after that many epochs as an
    interruption would. ``progress``: a bar of the epochs on stderr."""
    import torch

    cfg = p.cfg
    first, best, best_epoch, bad = (0, math.inf, -1, 0) if start is None else (
        start.epoch + 1, start.best, start.best_epoch, start.bad
    )  # fmt: skip
    model, opt, gen = p.model, p.opt, p.gen
    fit_idx, val_idx = p.fit_idx, p.val_idx
    val_scs = p.ds.scenarios(val_idx[: cfg.n_eval])
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.epochs, initial=first, unit="epoch", desc=f"train {cfg.kind}")
    fit_t = torch.from_numpy(fit_idx)
    val_t = torch.from_numpy(val_idx)
    best_w: dict[str, np.ndarray] | None = None
    best_res: dict[str, Any] | None = None
    epoch = first - 1
    for epoch in range(first, cfg.epochs):
        model.train()
        perm = fit_t[torch.randperm(fit_t.numel(), generator=gen)]
        tot = 0.0
        for b in range(0, perm.numel(), cfg.batch_size):
            idx = perm[b : b + cfg.batch_size]
            opt.zero_grad()
            loss = p.loss_of(idx)
            if not math.isfinite(loss.item()):
                raise TrainingDiverged(
                    f"training diverged at epoch {epoch}: the loss is {loss.item()} (TrainConfig.lr ="
                    f" {cfg.lr:g}); lower --lr"
                )
            loss.backward()
            opt.step()
            tot += loss.item() * idx.numel()
        model.eval()
        with torch.no_grad():
            vloss = float(p.loss_of(val_t))
            pred = model(p.x[val_t])[:, -1, :].numpy()
        rel = p.rel_gain_error(pred, val_idx)
        log("train/loss", tot / fit_idx.size, epoch)
        log("val/loss", vloss, epoch)
        for k, name in enumerate(("kp", "ki", "kd")):
            log(f"val/rel_err_{name}", float(rel[k]), epoch)
        if vloss < best:
            best, best_epoch, bad = vloss, epoch, 0
            best_w, best_res = weights_of(model), {"best_epoch": epoch, "val_loss": vloss}
            on_best(best_w, best_res)
        else:
            bad += 1
        if (epoch + 1) % cfg.eval_every == 0 and val_scs:
            w_now = weights_of(model)
            j = closed_loop_objective(cfg.kind, w_now, p.meta, val_scs)
            log("charts/closed_loop_objective", j, epoch)
        if on_epoch is not None:
            on_epoch(ImitationState(epoch, best, best_epoch, bad))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(train=f"{tot / fit_idx.size:.4f}", val=f"{vloss:.4f}", best=best_epoch)
        if bad >= cfg.patience:
            break
        if stop_after is not None and epoch + 1 >= stop_after:
            if bar is not None:
                bar.close()
            return Imitation(best_w, best_res, epoch + 1, True)
    if bar is not None:
        bar.close()
    return Imitation(best_w, best_res, epoch + 1, False)


def dagger(
    p: Prepared,
    weights: dict[str, np.ndarray],
    meta: dict[str, Any],
    *,
    log: Log = _no_log,
    on_best: OnBest = _no_best,
    progress: bool = False,
) -> tuple[dict[str, np.ndarray], dict[str, Any], dict[str, Any]]:
    """DAgger rounds from ``weights`` (the imitation's best; ``meta``: their metadata with ``results``),
    continuing the imitation's optimiser and generator; model selection by the closed-loop median
    objective on the validation conditions. Returns the selected weights, their results and the phase's
    summary (``best_round``, ``val_objective``). ``progress``: a bar of the rounds on stderr."""
    import torch

    cfg, model, opt, gen = p.cfg, p.model, p.opt, p.gen
    fit_idx, y, s = p.fit_idx, p.y, p.s
    preset = meta_plant(meta)
    fit_scs = p.ds.scenarios(fit_idx)
    val_scs = p.ds.scenarios(p.val_idx)
    best_j, best_round = closed_loop_objective(cfg.kind, weights, meta, val_scs), 0
    best_w, best_res = weights, meta["results"]
    log("dagger/val_closed_loop_objective", best_j, 0)
    model.load_state_dict({k: torch.from_numpy(v) for k, v in weights.items()})
    xs, ys = [p.x[torch.from_numpy(fit_idx)]], [y[torch.from_numpy(fit_idx)]]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.dagger_rounds, unit="round", desc="DAgger")
    for r in range(1, cfg.dagger_rounds + 1):
        w_now = weights_of(model)
        raw, _ = rollout(controller(cfg.kind, w_now, meta), fit_scs, preset)
        xs.append(torch.from_numpy(((raw - p.mean) / p.std).astype(np.float32)))
        ys.append(y[torch.from_numpy(fit_idx)])
        xa, ya = torch.cat(xs), torch.cat(ys)
        for _ in range(cfg.dagger_epochs):
            model.train()
            perm = torch.randperm(xa.shape[0], generator=gen)
            for b in range(0, perm.numel(), cfg.batch_size):
                idx = perm[b : b + cfg.batch_size]
                opt.zero_grad()
                loss = mse(model, s, xa[idx], ya[idx])
                loss.backward()
                opt.step()
        model.eval()
        w_now = weights_of(model)
        j = closed_loop_objective(cfg.kind, w_now, meta, val_scs)
        log("dagger/val_closed_loop_objective", j, r)
        if j < best_j:
            best_j, best_round = j, r
            best_w = w_now
            best_res = {**meta["results"], "dagger_round": r, "val_closed_loop_objective": j}
            on_best(best_w, best_res)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(val_objective=f"{j:.4g}", best_round=best_round)
    if bar is not None:
        bar.close()
    return best_w, best_res, {"best_round": best_round, "val_objective": best_j}


def closed_loop(
    p: Prepared,
    weights: dict[str, np.ndarray],
    meta: dict[str, Any],
    extra: LabelDataset | None = None,
    *,
    workers: int = 1,
    backend: str = "loky",
    scheduler: str | None = None,
    log: Log = _no_log,
    progress: bool = False,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """CMA-ES on the head of ``weights`` (``agents.closed_loop.finetune_head``), from the imitation head
    or a constant-gain one (``CONSTANT_STARTS``); ``extra``: the dataset of
    ``ClosedLoopConfig.extra_data``, if any. Returns the best weights on validation and the phase's
    summary. ``workers`` / ``backend`` / ``scheduler``: where a generation is scored (local processes or
    Dask; the weights do not depend on it);
    ``progress``: a bar of the generations on stderr."""
    cfg, ds, fit_idx = p.cfg, p.ds, p.fit_idx
    ref = ds.arrays["objective"]
    val = p.val_idx[: cfg.closed_loop.n_val]
    # constant-gain starts: the documented fixed PID and the labels' median in action coordinates
    ctrl = controller(cfg.kind, weights, meta)
    median = ctrl.target_map.to_gains(np.median(ctrl.target_map.to_action(ds.gains[fit_idx]), axis=0))
    starts = {
        name: constant_head(ctrl, weights, gains)
        for name, gains in zip(CONSTANT_STARTS, (NOMINAL_GAINS, median), strict=True)
    }
    extra_scs: list[Scenario] = [] if extra is None else extra.scenarios(range(len(extra)))
    extra_ref = np.zeros(0) if extra is None else extra.arrays["objective"]
    best, summary = finetune_head(
        lambda w: controller(cfg.kind, w, meta),
        weights,
        meta_plant(meta),
        ds.scenarios(fit_idx),
        ref[fit_idx],
        ds.scenarios(val),
        ref[val],
        cfg.closed_loop,
        cfg.seed,
        log=log,
        starts=starts,
        workers=workers,
        backend=backend,
        scheduler=scheduler,
        extra_scs=extra_scs,
        extra_ref=extra_ref,
        progress=progress,
    )
    if extra is not None:
        summary["extra_dataset"] = {"path": cfg.closed_loop.extra_data, "config_hash": extra.config_hash}
    return best, summary


def test_figures(p: Prepared, weights: dict[str, np.ndarray]) -> dict[str, Any]:
    """The test-set loss and median relative gain errors of ``weights`` (the model is left holding them)."""
    import torch

    p.model.load_state_dict({k: torch.from_numpy(v) for k, v in weights.items()})
    p.model.eval()
    te = torch.from_numpy(p.split.test)
    with torch.no_grad():
        tloss = float(p.loss_of(te))
        tpred = p.model(p.x[te])[:, -1, :].numpy()
    trel = p.rel_gain_error(tpred, p.split.test)
    return {
        "test_loss": tloss,
        "test_median_rel_err": dict(zip(("kp", "ki", "kd"), map(float, trel), strict=True)),
    }
