"""``dcmotor label``: GA-optimal constant gains for N random operating conditions, as a resumable dataset.

Condition i depends only on (seed, i): its scenario is drawn from ``SeedSequence(seed, spawn_key=(i, 0))``
within the paper's ranges (a ``low_setpoint_share`` of them with the set-point from a low range instead)
and its GA is seeded from ``SeedSequence(seed, spawn_key=(i, 1))``. Conditions
are computed in shards of ``shard_size``; each shard is a pure function of the settings and its index, so
the dataset is the same whatever the backend, the number of workers, or how often the run was interrupted.

Layout of DIR::

    manifest.json           settings, motor parameters, versions, config hash (checked on resume)
    shards/shard-000000.npz conditions [k*S, (k+1)*S): scenario, gains, objective, metrics, GA history,
                            the paper's features (e, integral of e, de/dt) every 0.01 s of the rollout
    labels.csv              one row per condition, in condition order (written when all shards exist)

Shards and CSV are written to a temp file and ``os.replace``d: a kill at any moment leaves only whole
files, and a rerun computes exactly the missing shards. The settings (``LabelConfig``), the shard
format and the reader of a finished dataset are ``agents.dataset``.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

import dcmotor_env
from agents.dataset import (
    MAX_CONDITIONS,
    METRIC_NAMES,
    DatasetError,
    LabelConfig,
    read_shard,
    settings_diff,
    shard_path,
    write_shard,
)
from agents.ga import on_bounds, tune_many
from dcmotor_env.files import LOCK_NAME, atomic_write_text, loads_strict
from dcmotor_env.params import get_preset
from dcmotor_env.plant import limits_free, unstable_count
from dcmotor_env.procs import check_backend

#: conditions ``dcmotor label`` re-optimises by differential evolution for DIR/quality.json unless
#: ``--audit`` says (``run``'s ``audit``; 0: the labels' statistics only)
CLI_AUDIT = 10
CSV_COLUMNS = ("omega0_rpm", "setpoint_rpm", "load_torque_nm", "kp", "ki", "kd", "objective")


def compute_shard(
    settings: dict[str, Any], k: int, numba_threads: int | None = None
) -> dict[str, np.ndarray]:
    """Label the conditions of shard ``k`` (runs in a worker; a pure function of its arguments)."""
    if numba_threads is not None:
        import numba

        # NUMBA_NUM_THREADS is put into numba.config's globals at runtime, so mypy cannot see it
        max_threads: int = numba.config.NUMBA_NUM_THREADS  # type: ignore[attr-defined]
        numba.set_num_threads(max(1, min(numba_threads, max_threads)))
    cfg = LabelConfig.from_settings(settings)
    idx = np.array(cfg.shard_range(k), dtype=np.int64)
    conds = [cfg.condition(int(i)) for i in idx]
    scs = [c[0] for c in conds]
    results = tune_many(scs, [c[1] for c in conds], cfg.preset, weights=cfg.weights, config=cfg.labeller)
    gains = np.array([r.gains for r in results])
    roll = dcmotor_env.simulate(scs, gains, preset=cfg.preset, batch=True, record="none", weights=cfg.weights)
    mets = roll.metrics
    return {
        "index": idx,
        "omega0_rpm": np.array([s.omega0_rpm for s in scs]),
        "setpoint_rpm": np.array([s.setpoint_at(0.0) for s in scs]),
        "load_torque_nm": np.array([s.load_at(0.0) for s in scs]),
        "gains": gains,
        "objective": np.asarray(roll.objective, dtype=np.float64),
        "ga_objective": np.array([r.objective for r in results]),
        "ga_history": np.array([r.history for r in results]),
        "ga_evaluations": np.array([r.evaluations for r in results], dtype=np.int64),
        "diverged": np.asarray(roll.diverged, dtype=bool),
        "metrics": np.array([[float(m[name]) for name in METRIC_NAMES] for m in mets]),  # type: ignore[index]
        "features": np.asarray(roll.features, dtype=np.float64),
    }


def prepare(out: Path, cfg: LabelConfig) -> None:
    """Create DIR with its manifest, or check that an existing one was made with the same settings."""
    man = out / "manifest.json"
    if man.exists():
        try:
            old = loads_strict(man.read_text())
        except (OSError, ValueError) as e:
            raise DatasetError(f"{man}: unreadable manifest ({e})") from None
        if not isinstance(old, dict):
            raise DatasetError(f"{man}: unreadable manifest (not a JSON object)")
        if old.get("config_hash") != cfg.config_hash():
            diffs = settings_diff(old.get("settings", {}), cfg.settings())
            predates = (
                "stable_only" not in (old.get("settings") or {}).get("ga", {}) and cfg.labeller.stable_only
            )
            hint = " (it predates the labeller's stability check: add --allow-unstable)" if predates else ""
            raise DatasetError(
                f"refusing to resume into {out}: it was made with other settings ("
                + "; ".join(diffs or ["config hash differs"])
                + f"). Use another --out or the same arguments{hint}."
            )
        return
    if out.exists() and any(p.name not in ("shards", LOCK_NAME) for p in out.iterdir()):
        raise DatasetError(f"refusing to write into {out}: it exists, is not empty and has no manifest.json")
    atomic_write_text(man, json.dumps(cfg.manifest(), indent=1) + "\n")


def pending_shards(out: Path, cfg: LabelConfig) -> list[int]:
    """Shards still to compute. Leftover temp files of a killed run are removed; whole shards are checked."""
    sdir = out / "shards"
    if sdir.exists():
        for tmp in sdir.glob(".shard-*.tmp"):
            tmp.unlink(missing_ok=True)
    todo = []
    for k in range(cfg.n_shards):
        p = shard_path(out, k)
        if p.exists():
            read_shard(p, cfg.config_hash(), cfg.shard_range(k), cfg.plant.box)
        else:
            todo.append(k)
    return todo


def _run_loky(
    settings: dict[str, Any], todo: list[int], workers: int
) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    from joblib import delayed

    from dcmotor_env.procs import parallel

    threads = max(1, (os.cpu_count() or 1) // workers)
    if workers == 1:
        for k in todo:
            yield k, compute_shard(settings, k, threads)
        return
    par = parallel(workers, return_as="generator_unordered")
    yield from par(delayed(_indexed)(settings, k, threads) for k in todo)  # closed with us (_run_locked)


def _indexed(settings: dict[str, Any], k: int, threads: int | None) -> tuple[int, dict[str, np.ndarray]]:
    return k, compute_shard(settings, k, threads)


def _run_dask(
    settings: dict[str, Any], todo: list[int], workers: int, scheduler: str | None
) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    from distributed import as_completed

    from dcmotor_env.procs import dask_client

    try:
        client, cluster = dask_client(workers, scheduler)
    except ValueError as e:
        raise DatasetError(str(e)) from None
    # a remote cluster's workers take the machine's threads as they are; our own share the cores
    threads = None if scheduler else max(1, (os.cpu_count() or 1) // workers)
    try:
        futures = client.map(_indexed, [settings] * len(todo), todo, [threads] * len(todo), pure=False)
        for fut in as_completed(futures):
            k, arrays = fut.result()
            fut.release()
            yield k, arrays
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def assemble_csv(out: Path, cfg: LabelConfig) -> Path:
    lines = [",".join(CSV_COLUMNS)]
    for k in range(cfg.n_shards):
        d = read_shard(shard_path(out, k), cfg.config_hash(), cfg.shard_range(k), cfg.plant.box)
        for j in range(d["index"].size):
            row = (
                d["omega0_rpm"][j],
                d["setpoint_rpm"][j],
                d["load_torque_nm"][j],
                *d["gains"][j],
                d["objective"][j],
            )
            lines.append(",".join(repr(float(x)) for x in row))
    path = out / "labels.csv"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


@contextlib.contextmanager
def _elapsed_bar(desc: str, enabled: bool) -> Iterator[None]:
    """A bar on stderr that shows the time spent in a step that reports no progress of its own (the
    audit's pool returns all its results at once); refreshed every second."""
    if not enabled:
        yield
        return
    import threading

    from tqdm import tqdm

    bar = tqdm(desc=desc, bar_format="{desc}: {elapsed} elapsed")
    stop = threading.Event()

    def tick() -> None:
        while not stop.wait(1.0):
            bar.refresh()

    t = threading.Thread(target=tick, daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        t.join()
        bar.close()


def write_quality(out: Path, cfg: LabelConfig, n_audit: int, workers: int, progress: bool = False) -> Path:
    """``DIR/quality.json``: the label-quality figures of the dataset. ``n_audit`` conditions spread over
    the dataset are re-optimised by an independent optimiser (``agents.de``:
    differential evolution + Nelder-Mead) and their J_label / J_best summarised; plus the labels' own
    statistics. Kept while the dataset's config hash is the same (a rerun does not redo it).
    ``progress``: the audit's elapsed time on stderr."""
    from agents.de import DE_SEEDS, DE_SETTINGS, reference_many
    from experiments.summary import ratio_figures

    path = out / "quality.json"
    plant = get_preset(cfg.preset)
    gains_kind = "stable closed loops only" if limits_free(plant) else "any"
    h = cfg.config_hash()
    if path.exists():
        try:
            old = loads_strict(path.read_text())
            if not isinstance(old, dict):
                raise ValueError("not a JSON object")
            ref = (old.get("audit") or {}).get("reference", {}).get("gains")
            if (
                old.get("config_hash") == h
                and old.get("n_audit") == n_audit
                and (not n_audit or ref == gains_kind)
                and (not n_audit or old["audit"]["reference"].get("seeds", 1) == DE_SEEDS)
            ):
                return path
        except ValueError:
            pass
    idx = np.unique(np.linspace(0, cfg.n - 1, n_audit).round().astype(int)) if n_audit else np.zeros(0, int)
    shards = [
        read_shard(shard_path(out, k), h, cfg.shard_range(k), cfg.plant.box) for k in range(cfg.n_shards)
    ]
    obj = np.concatenate([d["objective"] for d in shards])
    gains = np.concatenate([d["gains"] for d in shards])
    up = np.concatenate([d["setpoint_rpm"] > d["omega0_rpm"] for d in shards])
    body: dict[str, Any] = {
        "config_hash": h,
        "n_audit": n_audit,
        "labels": {
            "n": int(obj.size),
            "median_objective_up": float(np.median(obj[up])) if up.any() else None,
            "median_objective_down": float(np.median(obj[~up])) if (~up).any() else None,
            "diverged": int(np.sum(obj >= 1e6)),
            "share_ki_on_upper_bound": float(np.mean(gains[:, 1] >= plant.box.high[1] * (1 - 1e-9))),
            # labels with each gain on a bound of the plant's box (agents.ga.on_bounds): the optimum may
            # lie outside it
            "share_on_bounds": dict(
                zip(("kp", "ki", "kd"), map(float, on_bounds(gains, plant.box).mean(axis=0)), strict=True)
            ),
            # closed loops that grow (on a plant without limits; None where that test does not apply)
            "unstable": unstable_count(plant, gains),
        },
    }
    if idx.size:
        scs = [cfg.condition(int(i))[0] for i in idx]
        desc = f"audit: {idx.size} labels against differential evolution on {min(workers, idx.size)} workers"
        with _elapsed_bar(desc, progress):
            ref = np.array([r[0] for r in reference_many(scs, plant, workers)])
        body["audit"] = {
            "indices": idx.tolist(),
            "reference": {
                "method": "scipy differential_evolution + Nelder-Mead",
                "gains": gains_kind,
                "seeds": DE_SEEDS,
                **DE_SETTINGS,
            },
            "objective_label": obj[idx].tolist(),
            "objective_reference": ref.tolist(),
            **ratio_figures(obj[idx], ref, up[idx]),
        }
    atomic_write_text(path, json.dumps(body, indent=1) + "\n")
    return path


def run(
    out: str | os.PathLike[str],
    cfg: LabelConfig,
    *,
    workers: int | None = None,
    backend: str = "loky",
    scheduler: str | None = None,
    progress: bool = True,
    on_shard: Callable[[int], None] | None = None,
    audit: int = 0,
) -> Path:
    """Label ``cfg.n`` conditions into ``out`` (resuming what exists). Returns the path of labels.csv."""
    from dcmotor_env.files import folder_lock, output_folder

    out = output_folder(out)  # (before Path: Path("") is the current folder)
    check_backend(backend, scheduler)
    w = workers or os.cpu_count() or 1
    if w < 1:
        raise ValueError(f"workers = {workers!r}: must be >= 1")
    if isinstance(audit, bool) or not isinstance(audit, (int, np.integer)) or audit < 0:
        # checked before labelling: the audit runs last
        raise ValueError(f"audit = {audit!r}: must be an int >= 0 (conditions to audit)")
    if audit > MAX_CONDITIONS:  # (more than --n repeat conditions)
        raise ValueError(f"audit = {audit!r}: must be at most {MAX_CONDITIONS} (conditions to audit)")
    with folder_lock(out):  # one writer: no run ever deletes another's temp shard
        return _run_locked(out, cfg, w, backend, scheduler, progress, on_shard, audit)


def _run_locked(
    out: Path,
    cfg: LabelConfig,
    w: int,
    backend: str,
    scheduler: str | None,
    progress: bool,
    on_shard: Callable[[int], None] | None,
    audit: int,
) -> Path:
    from dcmotor_env.procs import close_quietly

    prepare(out, cfg)
    todo = pending_shards(out, cfg)
    settings = cfg.settings()
    done_conditions = cfg.n - sum(len(cfg.shard_range(k)) for k in todo)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.n, initial=done_conditions, unit="cond", desc="labelling", smoothing=0.1)
    try:
        if todo:
            it = (
                _run_dask(settings, todo, w, scheduler) if backend == "dask" else _run_loky(settings, todo, w)
            )
            h = cfg.config_hash()
            try:
                for k, arrays in it:
                    write_shard(shard_path(out, k), arrays, h)
                    if bar is not None:
                        bar.update(len(cfg.shard_range(k)))
                    if on_shard is not None:
                        on_shard(k)
            finally:
                close_quietly(it)
    finally:
        if bar is not None:
            bar.close()
    csv_path = assemble_csv(out, cfg)
    write_quality(out, cfg, audit, w, progress)
    return csv_path


__all__ = ["compute_shard", "run"]
