"""``dcmotor train``: the pipeline that trains the LSTM (or ANN) gain predictor on a ``dcmotor label``
dataset into a checkpoint folder.

The training itself (the recipe, the phases, the settings ``TrainConfig``) is ``agents.training``; this
module reads the dataset folders, holds the lock on OUT, and writes what the phases hand back: the
checkpoint (``agents.checkpoint``, rewritten at each new best), ``results.json``, ``dagger.json``,
``closed_loop.json``, and tensorboard logs in OUT/tb (``train/loss``, ``val/loss``, ``val/rel_err_*``,
``charts/closed_loop_objective`` every few epochs on validation conditions, hyperparameters as text).
``--resume`` continues from OUT/resume.pt (our own file, loaded with ``weights_only=True``); a phase
whose record (``dagger.json``, ``closed_loop.json``) exists is not run again.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from agents import checkpoint as ck
from agents import training
from agents.dataset import LabelDataset, settings_diff
from agents.training import TrainConfig
from dcmotor_env.files import atomic_write_bytes, atomic_write_text


def _atomic_torch_save(obj: Any, path: Path) -> None:
    import io

    import torch

    buf = io.BytesIO()  # (torch wraps a full disk's OSError into a RuntimeError; the write raises it as is)
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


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
    backend: str = "loky",
    scheduler: str | None = None,
) -> dict[str, Any]:
    """Train and write the checkpoint into ``out``; returns the training results.

    ``workers``: processes of the closed-loop phase (None: all cores); ``backend`` / ``scheduler``: local
    processes (loky) or Dask (a ``LocalCluster`` of ``workers``, or the scheduler at that address). The
    weights do not depend on them.

    ``stop_after`` ends the run after that many epochs as an interruption would (tests of ``resume``).
    """
    from dcmotor_env.files import folder_lock
    from dcmotor_env.procs import check_backend

    check_backend(backend, scheduler)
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
        return _train_locked(data, out, cfg, resume, progress, stop_after, w, backend, scheduler)


def _as_saved(value: Any) -> Any:
    """``value`` as a checkpoint's metadata holds it once read back (JSON values, keys sorted): the
    results read as they did when each phase reloaded the checkpoint from disk."""
    return json.loads(json.dumps(value, sort_keys=True))


def _train_locked(
    data: str | os.PathLike[str],
    out: Path,
    cfg: TrainConfig,
    resume: bool,
    progress: bool,
    stop_after: int | None,
    workers: int,
    backend: str = "loky",
    scheduler: str | None = None,
) -> dict[str, Any]:
    import torch
    from torch.utils.tensorboard import SummaryWriter

    ds = LabelDataset.load(data)
    extra = _extra_dataset(cfg, ds)
    p = training.prepare(cfg, ds, str(data), progress)
    state_path = out / "resume.pt"
    start = None
    if resume and state_path.exists():
        try:
            st = torch.load(state_path, weights_only=True)
            old_cfg, old_data = st["train_config"], st["dataset_hash"]
        except Exception as e:  # truncated, corrupt or not ours: weights_only refuses anything but data
            raise ck.CheckpointError(
                f"{state_path}: unreadable ({type(e).__name__}: {str(e)[:80]}); delete it to start over"
            ) from None
        diffs = settings_diff(old_cfg, p.meta["train_config"])
        if old_data != ds.config_hash:
            diffs.append(f"dataset: {old_data} in the folder, {ds.config_hash} now")
        if diffs:
            raise ValueError(
                f"refusing to resume {state_path}: it was made with other settings ("
                + "; ".join(diffs)
                + "); use another --out or drop --resume"
            )
        start = training.restore(p, st)
    writer = SummaryWriter(str(out / "tb"))

    def log(tag: str, value: float, step: int) -> None:
        writer.add_scalar(tag, value, step)

    if start is None:
        hp = "\n".join(f"|{k}|{v}|" for k, v in p.meta["train_config"].items())
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + hp)
    t0 = time.perf_counter()
    try:
        imit = training.imitation(
            p,
            start,
            log=log,
            on_best=lambda w, r: ck.save(out, w, {**p.meta, "results": r}),
            on_epoch=lambda at: _atomic_torch_save(training.training_state(p, at), state_path),
            progress=progress,
            stop_after=stop_after,
        )
        if imit.interrupted:
            return {"interrupted_after_epoch": imit.epochs_run - 1}
        # the selected weights: this run's best, else (a resumed run) the checkpoint's, which may
        # already hold a later phase's
        weights: dict[str, np.ndarray]
        if imit.weights is not None and imit.results is not None:
            weights, meta = imit.weights, {**p.meta, "results": imit.results}
        else:
            weights, meta = ck.load(out)
        if cfg.dagger_rounds and not (out / "dagger.json").exists():
            weights, results, summary = training.dagger(
                p,
                weights,
                meta,
                log=log,
                on_best=lambda w, r: ck.save(out, w, {**meta, "results": r}),
                progress=progress,
            )
            meta = {**meta, "results": results}
            atomic_write_text(out / "dagger.json", json.dumps(summary) + "\n")
        if cfg.closed_loop.generations and not (out / "closed_loop.json").exists():
            weights, summary = training.closed_loop(
                p,
                weights,
                meta,
                extra,
                workers=workers,
                backend=backend,
                scheduler=scheduler,
                log=log,
                progress=progress,
            )
            cl = {k: v for k, v in summary.items() if k != "history"}
            meta = {**meta, "results": {**meta["results"], "closed_loop": cl}}
            ck.save(out, weights, meta)
            atomic_write_text(out / "closed_loop.json", json.dumps(summary, indent=1) + "\n")
    finally:
        writer.close()
    # test-set figures of the selected weights
    results = {
        **_as_saved(meta["results"]),
        "epochs_run": imit.epochs_run,
        "stopped_early": imit.epochs_run < cfg.epochs,
        **training.test_figures(p, weights),
        "train_seconds": time.perf_counter() - t0,
    }
    ck.save(out, weights, {**meta, "results": results})
    atomic_write_text(out / "results.json", json.dumps(results, indent=1) + "\n")
    return results
