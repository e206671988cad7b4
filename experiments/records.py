"""Results files: ``results.json`` (strict JSON) and ``results.csv`` (docs/metrics.md, "Results files").

A record is ``{"controller", "spec", "scenario", "seed", "kind", "metrics", "objective"}``. The JSON is
RFC 8259: a metric that is undefined (infinite: never rose or never settled; or NaN) is written as
``null``; ``read_records`` gives it back as ``float("inf")``.
The CSV has one column per scenario field and per metric, undefined metrics as empty cells, profiles as
JSON text. Both files are written to a temp file and ``os.replace``d.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from dcmotor_env.files import atomic_write_text, loads_strict
from dcmotor_env.metrics import METRIC_KEYS

SCENARIO_COLUMNS = ("omega0_rpm", "setpoint_rpm", "load_torque_nm", "duration_s", "name", "scenario_seed")


def plain(x: Any) -> Any:
    """JSON-ready: numpy scalars and arrays to Python, non-finite floats to None."""
    if isinstance(x, Mapping):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return plain(x.tolist())
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def dumps(obj: Any) -> str:
    """Strict JSON text (no NaN or Infinity tokens)."""
    return json.dumps(plain(obj), indent=1, allow_nan=False) + "\n"


def write_records(path: str | os.PathLike[str], records: Sequence[Mapping[str, Any]]) -> None:
    atomic_write_text(path, dumps(list(records)))


def read_records(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Records of a results.json; undefined metrics (``null``) come back as ``float("inf")``."""
    with open(path, encoding="utf-8") as f:
        data = loads_strict(f.read())
    if not isinstance(data, list) or not all(isinstance(r, dict) and "metrics" in r for r in data):
        raise ValueError(f"{path}: expected a list of records with 'metrics'")
    for r in data:
        r["metrics"] = {k: math.inf if v is None else v for k, v in r["metrics"].items()}
    return data


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


def write_csv(
    path: str | os.PathLike[str],
    records: Sequence[Mapping[str, Any]],
    scenario_index: Sequence[int] | None = None,
) -> None:
    """One row per record: controller, spec, seed, kind, objective, the scenario fields, every metric;
    ``scenario_index``: a first column ``scenario``, each record's scenario index (bench's ``#N``)."""
    # per-segment metrics are in results.json only; a metric named like a scenario field (the measured
    # duration of a diverged run, a profile's mean set-point) gets the prefix "metric_"
    skip = {*METRIC_KEYS, "segments"}
    extra = dict.fromkeys(k for r in records for k in r["metrics"] if k not in skip)
    metric_cols = [*METRIC_KEYS, *extra]
    names = [f"metric_{k}" if k in SCENARIO_COLUMNS else k for k in metric_cols]
    cols = ["controller", "spec", "seed", "kind", "objective", *SCENARIO_COLUMNS, *names]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    first = [] if scenario_index is None else ["scenario"]
    w.writerow([*first, *cols])
    index = [None] * len(records) if scenario_index is None else list(scenario_index)
    for r, i in zip(records, index, strict=True):
        sc = r["scenario"]
        row: dict[str, Any] = {
            **{k: r.get(k) for k in ("controller", "spec", "seed", "kind", "objective")},
            **{k: sc.get(k) for k in SCENARIO_COLUMNS[:-1]},
            "scenario_seed": sc.get("seed"),
            **{n: plain(r["metrics"].get(k)) for n, k in zip(names, metric_cols, strict=True)},
        }
        w.writerow([*([] if i is None else [str(i)]), *(_cell(plain(row[c])) for c in cols)])
    atomic_write_text(path, buf.getvalue())
