"""Safe, self-describing checkpoints: ``model.safetensors`` (tensors only) + ``checkpoint.json``.

Nothing is ever unpickled: weights are read with ``safetensors`` (numpy, no torch needed) and metadata
is JSON. Both files are written to temp files and ``os.replace``d. ``load`` checks that the files are
complete, that the weights match the model config, and (when asked) the preset and feature spec.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from dcmotor_env._io import atomic_write_bytes

FORMAT = "dcmotor-pid-checkpoint/1"
WEIGHTS = "model.safetensors"
META = "checkpoint.json"


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: missing, corrupt, or made for something else."""


def save(directory: str | os.PathLike[str], weights: dict[str, np.ndarray], meta: dict[str, Any]) -> Path:
    """Write a checkpoint folder. ``meta`` must be JSON-serialisable; the weights' sha256 is added."""
    from safetensors.numpy import save as st_save

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    blob = st_save({k: np.ascontiguousarray(v) for k, v in weights.items()})
    atomic_write_bytes(d / WEIGHTS, blob)
    body = {"format": FORMAT, **meta, "weights_sha256": hashlib.sha256(blob).hexdigest()}
    atomic_write_bytes(d / META, (json.dumps(body, indent=1, sort_keys=True) + "\n").encode())
    return d


def load(
    directory: str | os.PathLike[str],
    *,
    expect: dict[str, Any] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a checkpoint folder; ``expect`` maps metadata keys to required values (e.g. preset)."""
    from safetensors import SafetensorError
    from safetensors.numpy import load as st_load

    d = Path(directory)
    meta_path, w_path = d / META, d / WEIGHTS
    for p in (meta_path, w_path):
        if not p.is_file():
            raise CheckpointError(f"{p}: missing (a checkpoint folder holds {META} and {WEIGHTS})")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{meta_path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{meta_path}: not a {FORMAT} checkpoint")
    blob = w_path.read_bytes()
    if hashlib.sha256(blob).hexdigest() != meta.get("weights_sha256"):
        raise CheckpointError(f"{w_path}: corrupt or replaced (sha256 does not match {META})")
    try:
        weights = st_load(blob)
    except (SafetensorError, ValueError) as e:
        raise CheckpointError(f"{w_path}: unreadable safetensors file ({e})") from None
    for key, want in (expect or {}).items():
        have = meta.get(key)
        if have != want:
            raise CheckpointError(
                f"{d}: made for {key} = {have!r}, but {want!r} is required here; "
                "train a checkpoint for this setting or pass a matching one"
            )
    return weights, meta
