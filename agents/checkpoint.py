"""Safe, self-describing checkpoints: ``model.safetensors`` (tensors only) + ``checkpoint.json``.

Nothing is ever unpickled: weights are read with ``safetensors`` (numpy, no torch needed) and metadata
is JSON. Both files are written to temp files and ``os.replace``d. ``load`` checks that the files are
complete, that the weights match their recorded sha256, that the metadata which decides what the weights
mean (``CONTRACT``: model config, preset, feature spec, normalisation, target space) has the required
types and was not edited since training (each leaf's hash is recorded in ``fields_sha256``; an edit is
refused naming the field), and (when asked) the preset and model kind.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from dcmotor_env.files import atomic_write_bytes, loads_strict

FORMAT = "dcmotor-pid-checkpoint/2"
#: the format before the per-field hashes; ``upgrade`` re-saves it
OLD_FORMAT = "dcmotor-pid-checkpoint/1"
WEIGHTS = "model.safetensors"
META = "checkpoint.json"
#: metadata keys that decide what the weights mean, with their JSON types; each leaf is hashed
CONTRACT: dict[str, type] = {
    "env_id": str,
    "preset": str,
    "model_kind": str,
    "model": dict,
    "feature_spec": dict,
    "normalization": dict,
    "target_space": dict,
}
#: keys ``save`` computes itself
RESERVED = ("format", "weights_sha256", "fields_sha256")


def _digest(value: Any) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _leaves(meta: dict[str, Any]) -> dict[str, Any]:
    """``{"model.head": "action", ...}``: the contract's leaves by dotted path."""
    out: dict[str, Any] = {}

    def walk(prefix: str, v: Any) -> None:
        if isinstance(v, dict) and v:
            for k in v:
                walk(f"{prefix}.{k}", v[k])
        else:
            out[prefix] = v

    for key in CONTRACT:
        if key in meta:
            walk(key, meta[key])
    return out


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: missing, corrupt, or made for something else."""


def save(directory: str | os.PathLike[str], weights: dict[str, np.ndarray], meta: dict[str, Any]) -> Path:
    """Write a checkpoint folder. ``meta`` must be JSON-serialisable; the weights' sha256 is added."""
    from safetensors.numpy import save as st_save

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    missing = [k for k in CONTRACT if k not in meta]
    if missing:
        raise ValueError(f"checkpoint metadata lacks {missing}")
    blob = st_save({k: np.ascontiguousarray(v) for k, v in weights.items()})
    atomic_write_bytes(d / WEIGHTS, blob)
    body = {k: v for k, v in meta.items() if k not in RESERVED}
    body = {
        "format": FORMAT,
        **body,
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
        "fields_sha256": {path: _digest(v) for path, v in _leaves(body).items()},
    }
    atomic_write_bytes(d / META, (json.dumps(body, indent=1, sort_keys=True) + "\n").encode())
    return d


def load(
    directory: str | os.PathLike[str],
    *,
    expect: dict[str, Any] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a checkpoint folder; ``expect`` maps metadata keys to required values (e.g. preset)."""
    d = Path(directory)
    meta, blob = _read(d, FORMAT)
    validate_meta(meta, d / META)
    weights = _weights(d, meta, blob)
    for key, want in (expect or {}).items():
        have = meta.get(key)
        if have != want:
            raise CheckpointError(
                f"{d}: made for {key} = {have!r}, but {want!r} is required here; "
                "train a checkpoint for this setting or pass a matching one"
            )
    return weights, meta


def load_shipped(
    kind: str, path: str | os.PathLike[str] | None = None, preset: str | None = None
) -> tuple[dict[str, np.ndarray], dict[str, Any], Path]:
    """A checkpoint of model kind ``kind`` from ``path`` (None: the one shipped for ``preset``), with
    ``load``'s checks; ``preset`` refuses one made for another, and one made under an earlier definition
    of the preset it records is refused whether or not the caller named one. Also returns its folder."""
    from agents.artifacts import SHIPPED_ROOT, shipped_artifact
    from dcmotor_env.params import plant_mismatch

    d = Path(path if path is not None else shipped_artifact(kind, preset) or SHIPPED_ROOT / kind)
    expect: dict[str, Any] = {"model_kind": kind}
    if preset is not None:
        expect["preset"] = preset
    weights, meta = load(d, expect=expect)
    stale = plant_mismatch(meta.get("plant"), str(meta.get("preset", "paper")))
    if stale:
        raise CheckpointError(f"{d}: {stale}")
    return weights, meta, d


def _read(d: Path, fmt: str, note: str = "") -> tuple[dict[str, Any], bytes]:
    """The folder's metadata (a JSON object of format ``fmt``) and its weights file's bytes."""
    meta_path, w_path = d / META, d / WEIGHTS
    for p in (meta_path, w_path):
        if not p.is_file():
            raise CheckpointError(f"{p}: missing (a checkpoint folder holds {META} and {WEIGHTS})")
    try:
        meta = loads_strict(meta_path.read_text())
        blob = w_path.read_bytes()
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{meta_path}: not valid JSON ({e})") from None
    have = meta.get("format") if isinstance(meta, dict) else None
    if have != fmt:
        hint = f"; re-save it with `python -m agents.checkpoint {d}`" if have == OLD_FORMAT else note
        raise CheckpointError(f"{meta_path}: format = {have!r}: must be {fmt!r}{hint}")
    return meta, blob


def _weights(d: Path, meta: dict[str, Any], blob: bytes) -> dict[str, np.ndarray]:
    """The weights, once their bytes match the recorded sha256 (safetensors: nothing is executed)."""
    from safetensors import SafetensorError
    from safetensors.numpy import load as st_load

    if hashlib.sha256(blob).hexdigest() != meta.get("weights_sha256"):
        raise CheckpointError(f"{d / WEIGHTS}: corrupt or replaced (sha256 does not match {META})")
    try:
        return st_load(blob)
    except (SafetensorError, ValueError) as e:
        raise CheckpointError(f"{d / WEIGHTS}: unreadable safetensors file ({e})") from None


def validate_meta(meta: dict[str, Any], where: Path) -> None:
    """Required keys and types, then every contract leaf against its recorded hash."""
    for key, typ in {**CONTRACT, "weights_sha256": str, "fields_sha256": dict}.items():
        if not isinstance(meta.get(key), typ):
            raise CheckpointError(f"{where}: {key} = {meta.get(key)!r}: must be a JSON {typ.__name__}")
    recorded: dict[str, Any] = meta["fields_sha256"]
    leaves = _leaves(meta)
    for path in sorted(set(recorded) | set(leaves)):
        if path not in leaves:
            raise CheckpointError(f"{where}: field {path} was removed after training; restore the file")
        if recorded.get(path) != _digest(leaves[path]):
            raise CheckpointError(
                f"{where}: field {path} = {leaves[path]!r} was edited after training (its hash does not"
                " match fields_sha256); restore the file or retrain"
            )


def upgrade(directory: str | os.PathLike[str]) -> Path:
    """Re-save a format-1 checkpoint in the current format: the weights must match their recorded
    sha256; the metadata is taken as it stands (format 1 recorded no hash of it) and hashed from now on."""
    d = Path(directory)
    meta, blob = _read(d, OLD_FORMAT, f" (only format {OLD_FORMAT!r} is upgraded)")
    save(d, _weights(d, meta, blob), meta)
    return d


if __name__ == "__main__":
    import sys

    for arg in sys.argv[1:]:
        try:
            print(f"upgraded {upgrade(arg)}")
        except CheckpointError as e:
            print(f"python -m agents.checkpoint: {e}", file=sys.stderr)
            sys.exit(2)
