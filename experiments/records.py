"""Result records (``interface.md``): ``{"controller", "scenario", "metrics", "objective"}``, atomic.

JSON note: metrics that are undefined by definition (never rose, never settled) are infinite; they are
written as JSON ``Infinity`` (Python's ``json`` default), which ``json.load`` reads back as ``float("inf")``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from dcmotor_env._io import atomic_write_text


def _plain(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x


def record(
    controller: str, scenario: Mapping[str, Any], metrics: Mapping[str, Any], objective: float
) -> dict:
    return {
        "controller": controller,
        "scenario": _plain(scenario),
        "metrics": _plain(metrics),
        "objective": float(objective),
    }


def write_records(path: str | os.PathLike[str], records: Sequence[Mapping[str, Any]]) -> None:
    atomic_write_text(path, json.dumps(_plain(list(records)), indent=1) + "\n")


def read_records(path: str | os.PathLike[str]) -> list[dict]:
    with open(path, encoding="utf-8") as f:
        data = json.load(f)
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a list of records")
    return data
