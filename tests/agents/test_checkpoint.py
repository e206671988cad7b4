from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from agents import checkpoint as ck

META = {
    "env_id": "DCMotorPID-v0",
    "preset": "paper",
    "model_kind": "lstm",
    "model": {"kind": "lstm", "n_features": 1, "hidden": [4], "n_out": 3, "head": "action"},
    "feature_spec": {"names": ["e"]},
    "normalization": {"mean": [0.0], "std": [1.0]},
    "target_space": {"head": "action"},
    "results": {"val_loss": 0.5},
}


def make(tmp_path: Path) -> Path:
    w = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.ones(4)}
    return ck.save(tmp_path / "ck", w, META)


def test_round_trip_and_expectations(tmp_path: Path) -> None:
    d = make(tmp_path)
    w, meta = ck.load(d, expect={"preset": "paper"})
    np.testing.assert_array_equal(w["a"], np.arange(6, dtype=np.float32).reshape(2, 3))
    assert meta["preset"] == "paper" and len(meta["weights_sha256"]) == 64
    with pytest.raises(ck.CheckpointError, match=r"made for preset = 'paper', but 'realistic' is required"):
        ck.load(d, expect={"preset": "realistic"})
    with pytest.raises(ck.CheckpointError, match="feature_spec"):
        ck.load(d, expect={"feature_spec": {"names": ["e", "i"]}})
    assert not list(d.glob(".*.tmp"))


def test_corrupt_truncated_missing_are_clear_errors(tmp_path: Path) -> None:
    d = make(tmp_path)
    wf = d / ck.WEIGHTS
    blob = wf.read_bytes()
    wf.write_bytes(blob[:-3])
    with pytest.raises(ck.CheckpointError, match=r"model\.safetensors: corrupt"):
        ck.load(d)
    wf.write_bytes(blob)
    (d / ck.META).write_text("{not json")
    with pytest.raises(ck.CheckpointError, match="not valid JSON"):
        ck.load(d)
    (d / ck.META).unlink()
    with pytest.raises(ck.CheckpointError, match="missing"):
        ck.load(d)


def test_a_pickle_is_never_unpickled(tmp_path: Path) -> None:
    d = make(tmp_path)

    class Boom:
        def __reduce__(self):
            return (exec, ("raise SystemExit('unpickled!')",))

    evil = pickle.dumps({"a": Boom()})
    (d / ck.WEIGHTS).write_bytes(evil)
    meta = json.loads((d / ck.META).read_text())
    import hashlib

    meta["weights_sha256"] = hashlib.sha256(evil).hexdigest()  # even with a matching hash
    (d / ck.META).write_text(json.dumps(meta))
    with pytest.raises(ck.CheckpointError, match="unreadable safetensors"):
        ck.load(d)


@pytest.mark.parametrize(
    ("path", "value"),
    [
        (("model", "head"), "softplus"),
        (("model", "n_out"), 2),
        (("model", "kind"), "ann"),
        (("model", "hidden"), [8]),
        (("preset",), "realistic"),
        (("model_kind",), "ann"),
        (("normalization", "std"), [2.0]),
        (("feature_spec", "names"), ["e", "i"]),
    ],
)
def test_an_edited_contract_field_is_refused_by_name(tmp_path: Path, path: tuple[str, ...], value) -> None:
    d = make(tmp_path)
    meta = json.loads((d / ck.META).read_text())
    node = meta
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    (d / ck.META).write_text(json.dumps(meta))
    with pytest.raises(ck.CheckpointError, match=rf"field {'.'.join(path)} = .* was edited"):
        ck.load(d)


def test_schema_types_removed_fields_and_old_format(tmp_path: Path) -> None:
    d = make(tmp_path)
    good = json.loads((d / ck.META).read_text())
    for edit, match in (
        ({"model": "lstm"}, r"model = 'lstm': must be a JSON dict"),
        ({"fields_sha256": None}, "fields_sha256"),
        ({"format": "dcmotor-pid-checkpoint/1"}, r"format = 'dcmotor-pid-checkpoint/1': must be"),
    ):
        (d / ck.META).write_text(json.dumps({**good, **edit}))
        with pytest.raises(ck.CheckpointError, match=match):
            ck.load(d)
    removed = json.loads(json.dumps(good))
    del removed["model"]["head"]
    (d / ck.META).write_text(json.dumps(removed))
    with pytest.raises(ck.CheckpointError, match=r"field model\.head was removed"):
        ck.load(d)
    # fields outside the contract (results) may be annotated
    (d / ck.META).write_text(json.dumps({**good, "results": {"note": "edited"}}))
    ck.load(d)


def test_a_format_1_checkpoint_is_refused_with_the_upgrade_command_and_upgrades(tmp_path: Path) -> None:
    d = make(tmp_path)
    meta = json.loads((d / ck.META).read_text())
    old = {k: v for k, v in meta.items() if k not in ("fields_sha256", "contract_sha256")}
    old["format"] = ck.OLD_FORMAT
    (d / ck.META).write_text(json.dumps(old))
    with pytest.raises(ck.CheckpointError, match=r"re-save it with `python -m agents\.checkpoint"):
        ck.load(d)
    ck.upgrade(d)
    _, new = ck.load(d)
    assert new["weights_sha256"] == meta["weights_sha256"] and new["fields_sha256"] == meta["fields_sha256"]
    with pytest.raises(ck.CheckpointError, match="only"):
        ck.upgrade(d)
    # upgrade reads a folder as load does: a JSON that is not an object is a clear error, nothing changes
    (d / ck.META).write_text("[1, 2]")
    with pytest.raises(ck.CheckpointError, match="format = None"):
        ck.upgrade(d)
    assert (d / ck.META).read_text() == "[1, 2]"
