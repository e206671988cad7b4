"""Safe, self-describing checkpoints: ``model.safetensors`` (tensors only) + ``checkpoint.json``.

Nothing is ever unpickled: weights are read with ``safetensors`` (numpy, no torch needed) and metadata
is JSON. Both files are written to temp files and ``os.replace``d. ``load`` checks that the files are
complete, that the weights match their recorded sha256, that the metadata which decides what the weights
mean (``CONTRACT``: model config, preset, feature spec, normalisation, target space) has the required
types, and that no field but the annotations (``ANNOTATIONS``: results, package version) was edited,
added or removed since training (``seal``: each leaf's hash is recorded in ``fields_sha256``, and the
hash of all of them in ``contract_sha256``, so that deleting a field together with its entry is refused
as editing it is), and (when asked) the preset and model kind.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from dcmotor_env.files import atomic_write_bytes, loads_strict

FORMAT = "dcmotor-pid-checkpoint/3"
#: earlier formats, which ``upgrade`` re-saves: 1 recorded no field hashes, 2 only the contract's leaves
#: (a field deleted with its entry went unnoticed)
OLD_FORMATS = ("dcmotor-pid-checkpoint/1", "dcmotor-pid-checkpoint/2")
OLD_FORMAT = OLD_FORMATS[0]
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
RESERVED = ("format", "weights_sha256", "fields_sha256", "contract_sha256")
#: keys that describe a checkpoint without deciding what it does: not hashed, may be annotated
ANNOTATIONS = ("results", "package_version")


def _digest(value: Any) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _leaves(meta: dict[str, Any], keys: Iterable[str]) -> dict[str, Any]:
    """``{"model.head": "action", ...}``: the leaves of ``meta[key]`` for ``keys``, by dotted path."""
    out: dict[str, Any] = {}

    def walk(prefix: str, v: Any) -> None:
        if isinstance(v, dict) and v:
            for k in v:
                walk(f"{prefix}.{k}", v[k])
        else:
            out[prefix] = v

    for key in keys:
        if key in meta:
            walk(key, meta[key])
    return out


def seal(body: dict[str, Any], keys: Iterable[str]) -> dict[str, Any]:
    """The hashes that ``check_seal`` verifies of ``body``'s ``keys``: ``fields_sha256`` (each leaf's, so an
    edit is refused naming its field) and ``contract_sha256`` (all of them, so a field removed together
    with its entry is refused too). Shared by checkpoints and SB3 ``model.json`` files."""
    ks = sorted(k for k in keys if k in body)
    return {
        "fields_sha256": {path: _digest(v) for path, v in _leaves(body, ks).items()},
        "contract_sha256": _digest({k: body[k] for k in ks}),
    }


def check_seal(meta: dict[str, Any], keys: Iterable[str], where: object, error: type[Exception]) -> None:
    """Raise ``error`` (naming the field) unless ``meta``'s ``keys`` are as ``seal`` recorded them."""
    recorded = meta.get("fields_sha256")
    if not isinstance(recorded, dict) or not isinstance(meta.get("contract_sha256"), str):
        raise error(
            f"{where}: fields_sha256 (an object) or contract_sha256 (a string) is missing; restore the file"
        )
    ks = sorted(k for k in keys if k in meta)
    leaves = _leaves(meta, ks)
    for path in sorted(set(recorded) | set(leaves)):
        if path not in leaves:
            raise error(f"{where}: field {path} was removed after training; restore the file")
        if recorded.get(path) != _digest(leaves[path]):
            how = "was added" if path not in recorded else "was edited"
            raise error(
                f"{where}: field {path} = {leaves[path]!r:.80} {how} after training (its hash does not"
                " match fields_sha256); restore the file or retrain"
            )
    if meta["contract_sha256"] != _digest({k: meta[k] for k in ks}):
        raise error(
            f"{where}: a field was removed together with its fields_sha256 entry (contract_sha256 does not"
            " match); restore the file or retrain"
        )


def sealed_keys(meta: dict[str, Any]) -> list[str]:
    """The keys of a checkpoint's metadata that are hashed: all but ``RESERVED`` and ``ANNOTATIONS``."""
    return [k for k in meta if k not in RESERVED and k not in ANNOTATIONS]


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
        **seal(body, sealed_keys(body)),
    }
    # strict JSON: a NaN or infinity in the metadata is an error here, not a file others cannot parse
    text = json.dumps(body, indent=1, sort_keys=True, allow_nan=False)
    atomic_write_bytes(d / META, (text + "\n").encode())
    return d


def load(
    directory: str | os.PathLike[str],
    *,
    expect: dict[str, Any] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a checkpoint folder; ``expect`` maps metadata keys to required values (e.g. preset)."""
    d = Path(directory)
    meta, blob = _read(d, (FORMAT,))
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


def _read(d: Path, fmts: tuple[str, ...], note: str = "") -> tuple[dict[str, Any], bytes]:
    """The folder's metadata (a JSON object of one of the formats ``fmts``) and its weights file's bytes."""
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
    if have not in fmts:
        want = repr(fmts[0]) if len(fmts) == 1 else f"one of {list(fmts)}"
        hint = f"; re-save it with `python -m agents.checkpoint {d}`" if have in OLD_FORMATS else note
        raise CheckpointError(f"{meta_path}: format = {have!r}: must be {want}{hint}")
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
    """Required keys and types, then every hashed field against its recorded hash (``check_seal``)."""
    required = {**CONTRACT, "weights_sha256": str, "fields_sha256": dict, "contract_sha256": str}
    for key, typ in required.items():
        if not isinstance(meta.get(key), typ):
            raise CheckpointError(f"{where}: {key} = {meta.get(key)!r}: must be a JSON {typ.__name__}")
    check_seal(meta, sealed_keys(meta), where, CheckpointError)


def upgrade(directory: str | os.PathLike[str], data: str | os.PathLike[str] | None = None) -> Path:
    """Re-save a checkpoint of an earlier format in the current one: the weights must match their recorded
    sha256, and a format-2 file's contract leaves their hashes; the rest of the metadata is taken as it
    stands (the earlier formats recorded no hash of it) and hashed from now on. ``data``: the label
    dataset it was trained on (its recorded config hash), whose recorded split's training conditions are
    then recorded (``training_conditions``, as training records them now)."""
    d = Path(directory)
    meta_path = d / META
    meta, blob = _read(d, OLD_FORMATS, " (only these are upgraded)")
    fmt = meta["format"]
    # fields that format never wrote: a later file whose format was set back (to be re-hashed as it stands)
    later = ["contract_sha256", "training_conditions", *(["fields_sha256"] if fmt == OLD_FORMATS[0] else [])]
    found = [k for k in later if k in meta]
    if found:
        raise CheckpointError(
            f"{meta_path}: format = {fmt!r}, but it holds {found[0]}, which that format never wrote: a later"
            " checkpoint whose format was edited; restore the file"
        )
    if fmt == OLD_FORMATS[1]:
        recorded = meta.get("fields_sha256")
        leaves = _leaves(meta, CONTRACT)
        if not isinstance(recorded, dict) or recorded != {p: _digest(v) for p, v in leaves.items()}:
            raise CheckpointError(f"{meta_path}: its fields do not match fields_sha256; restore the file")
    if data is not None:
        meta["training_conditions"] = _training_conditions(meta, data)
    save(d, _weights(d, meta, blob), meta)
    return d


def _training_conditions(meta: dict[str, Any], data: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``training_conditions`` of the checkpoint ``meta`` from its dataset ``data``: the conditions of
    its recorded split. They depend on the dataset's seed and size only, so a dataset whose settings
    record more fields than the one trained on (another config hash, the same labels) serves; its size
    must be the recorded split's."""
    from agents.dataset import LabelDataset, training_record

    ds = LabelDataset.load(data)
    rec, sp = meta.get("dataset") or {}, meta.get("split") or {}
    try:
        n = int(sp["n_train"]) + int(sp["n_val"]) + int(sp["n_test"])
        seed, fraction = int(sp["seed"]), float(sp["test_fraction"])
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(f"split = {sp!r:.80}: records no usable split") from None
    if len(ds) != n:
        raise CheckpointError(f"{data}: {len(ds)} conditions, but the checkpoint's split records {n}")
    if isinstance(rec, dict) and rec.get("config_hash") != ds.config_hash:
        have, want = ds.config_hash, rec.get("config_hash")
        print(f"note: {data} has config hash {have}; the checkpoint records {want}")
    return training_record(ds, ds.split(seed, fraction).train)


if __name__ == "__main__":
    import argparse
    import sys

    ap = argparse.ArgumentParser(
        prog="python -m agents.checkpoint", description="re-save checkpoints of an earlier format"
    )
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--data", help="the label dataset they were trained on: record its training conditions")
    args = ap.parse_args()
    for arg in args.folders:
        try:
            print(f"upgraded {upgrade(arg, args.data)}")
            print(
                f"note: {arg}: fields that its format did not hash were taken as they stand; upgrade only"
                " a checkpoint you trained",
                file=sys.stderr,
            )
        except (CheckpointError, ValueError, RuntimeError) as e:
            print(f"python -m agents.checkpoint: {e}", file=sys.stderr)
            sys.exit(2)
