"""Property tests of the artifact files a user may hand us (issue #33): any edit, deletion or addition
of a field in ``checkpoint.json`` or an SB3 ``model.json`` is refused with a named error, or leaves what
the loader reads identical. Deleting a field together with its ``fields_sha256`` entry, or editing one
and recomputing its own hash, is refused like a plain edit."""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents import checkpoint as ck
from agents.lstm import LSTMController

SHIPPED_LSTM = Path("agents/checkpoints/lstm")

VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-3, 3),
    st.floats(-1e3, 1e3, allow_nan=False),
    st.sampled_from(["", "lstm", "ann", "action", "softplus", "paper", "realistic"]),
    st.lists(st.integers(0, 64), max_size=3),
)


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every path to a dict entry or list item in a JSON document (lists: their first 3 items)."""
    out: list[tuple[Any, ...]] = []
    items = node.items() if isinstance(node, dict) else enumerate(node[:3]) if isinstance(node, list) else ()
    for k, v in items:
        out.append((*prefix, k))
        out.extend(_paths(v, (*prefix, k)))
    return out


def _digest(v: Any) -> str:  # as agents.checkpoint hashes a leaf: a forger recomputes it
    return hashlib.sha256(json.dumps(v, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def mutate(doc: dict[str, Any], draw: Any) -> dict[str, Any]:
    """One random edit, deletion or addition somewhere in ``doc``; the "forging" variants also delete
    or recompute the field's own ``fields_sha256`` entries."""
    new = copy.deepcopy(doc)
    path = draw(st.sampled_from(_paths(doc)))
    op = draw(st.sampled_from(["edit", "delete", "add", "delete-with-hash", "edit-with-hash"]))
    parent = new
    for k in path[:-1]:
        parent = parent[k]
    key = path[-1]
    dotted = ".".join(str(k) for k in path)
    hashes = new.get("fields_sha256") if isinstance(new.get("fields_sha256"), dict) else {}
    if op in ("edit", "edit-with-hash"):
        parent[key] = draw(VALUES.filter(lambda v: v != parent[key]))
        if op == "edit-with-hash" and dotted in hashes:
            hashes[dotted] = _digest(parent[key])
    elif op in ("delete", "delete-with-hash"):
        del parent[key]
        if op == "delete-with-hash":
            for p in [p for p in hashes if p == dotted or p.startswith(dotted + ".")]:
                del hashes[p]
    elif isinstance(parent[key], list):
        parent[key].append(draw(VALUES))
    else:
        target = parent[key] if isinstance(parent[key], dict) else parent
        if isinstance(target, list):
            target.append(draw(VALUES))
        else:
            target[draw(st.sampled_from(["extra", "guard", "head", "skip", "note"]))] = draw(VALUES)
    return new


@pytest.fixture(scope="module")
def lstm_copy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("lstm") / "lstm"
    shutil.copytree(SHIPPED_LSTM, d)
    return d


def _what_the_loader_reads(meta: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in meta.items() if k not in ck.ANNOTATIONS}


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_any_change_to_checkpoint_json_is_refused_or_changes_nothing(
    lstm_copy: Path, data: st.DataObject
) -> None:
    d = lstm_copy
    original = json.loads((SHIPPED_LSTM / ck.META).read_text())
    changed = mutate(original, data.draw)
    (d / ck.META).write_text(json.dumps(changed))
    try:
        ctrl = LSTMController.load(d)
    except ck.CheckpointError as e:
        assert "\n" not in str(e) and str(d) in str(e)
        return
    # loaded: only an annotation (results, package_version) may have changed
    assert _what_the_loader_reads(ctrl.meta) == _what_the_loader_reads(original)
    assert ctrl.model_config.to_dict() == original["model"]


SHIPPED_PPO = Path("agents/checkpoints/ppo")


@pytest.fixture(scope="module")
def ppo_copy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("ppo") / "ppo"
    shutil.copytree(SHIPPED_PPO, d)
    return d


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_any_change_to_model_json_is_refused_or_changes_nothing(ppo_copy: Path, data: st.DataObject) -> None:
    from agents import sb3

    original = json.loads((SHIPPED_PPO / "model.json").read_text())
    changed = mutate(original, data.draw)
    (ppo_copy / "model.json").write_text(json.dumps(changed))
    try:
        ctrl = sb3.SB3Controller.load(ppo_copy)
    except sb3.SB3LoadError as e:
        assert "\n" not in str(e) and str(ppo_copy) in str(e)
        return

    # loaded: only an annotation (eval, timings, versions) may have changed
    def kept(m: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in m.items() if k not in sb3.ANNOTATIONS}

    assert kept(ctrl.meta) == kept(original)
