from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from agents import checkpoint as ck


def make(tmp_path: Path) -> Path:
    w = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.ones(4)}
    return ck.save(tmp_path / "ck", w, {"preset": "paper", "feature_spec": {"names": ["e"]}})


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
