"""Training data from a ``dcmotor label`` folder: sequences of the paper's features and their GA gains.

``LabelDataset.load(DIR)`` reads every shard (checking each against the manifest). ``split(seed)`` is an
80/20 split **by condition** (no time step of a test condition is ever seen in training), and its z-score
statistics are computed on the training conditions only; both are stored in ``DIR/splits/`` so that a
model trained later can record exactly which split and normalisation it used.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dcmotor_env.files import atomic_write_text, loads_strict
from dcmotor_env.scenario import Scenario
from experiments.label import (
    FEATURE_NAMES,
    METRIC_NAMES,
    DatasetError,
    LabelConfig,
    read_shard,
    settings_hash,
    shard_path,
)


@dataclass(frozen=True)
class Split:
    """Condition indices of each part and the training-split feature statistics (per feature)."""

    seed: int
    test_fraction: float
    train: np.ndarray
    test: np.ndarray
    mean: np.ndarray
    std: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "test_fraction": self.test_fraction,
            "train": self.train.tolist(),
            "test": self.test.tolist(),
            "feature_names": list(FEATURE_NAMES),
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
        }

    def normalize(self, features: np.ndarray) -> np.ndarray:
        return (np.asarray(features) - self.mean) / self.std


class LabelDataset:
    """All conditions of a labelled folder, in condition order."""

    def __init__(self, root: Path, manifest: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        self.root = root
        self.manifest = manifest
        self.arrays = arrays

    @classmethod
    def load(cls, root: str | os.PathLike[str]) -> LabelDataset:
        root = Path(root)
        man_path = root / "manifest.json"
        try:
            manifest = loads_strict(man_path.read_text())
            cfg = LabelConfig.from_settings(manifest["settings"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise DatasetError(f"{man_path}: not a dcmotor label manifest ({e})") from None
        # the hash of the settings as stored: a dataset made by another version of the package (whose
        # settings have other fields) still loads; resuming it is what compares settings
        stored_hash = str(manifest.get("config_hash"))
        if stored_hash != settings_hash(manifest["settings"]):
            raise DatasetError(f"{man_path}: config hash does not match its settings (edited by hand?)")
        parts = []
        for k in range(cfg.n_shards):
            p = shard_path(root, k)
            if not p.exists():
                raise DatasetError(
                    f"{p}: missing; rerun the same `dcmotor label` command to finish the dataset"
                )
            parts.append(read_shard(p, stored_hash, cfg.shard_range(k)))
        arrays = {key: np.concatenate([d[key] for d in parts]) for key in parts[0]}
        return cls(root, manifest, arrays)

    @property
    def config_hash(self) -> str:
        return str(self.manifest["config_hash"])

    @property
    def preset(self) -> str:
        return str(self.manifest["settings"]["preset"])

    def __len__(self) -> int:
        return int(self.arrays["index"].size)

    @property
    def features(self) -> np.ndarray:
        """(N, T, 3): e [rad/s], integral of e [rad], de/dt [rad/s^2] at each 0.01 s decision."""
        return self.arrays["features"]

    @property
    def gains(self) -> np.ndarray:
        """(N, 3) GA-optimal (Kp, Ki, Kd): the targets, constant over each sequence."""
        return self.arrays["gains"]

    @property
    def conditions(self) -> np.ndarray:
        """(N, 3): omega0 [rpm], set-point [rpm], load [N m]."""
        a = self.arrays
        return np.column_stack([a["omega0_rpm"], a["setpoint_rpm"], a["load_torque_nm"]])

    def scenarios(self, idx: Iterable[int], duration_s: float = 1.5) -> list[Scenario]:
        """The conditions ``idx`` as scenarios (constant set-point and load) of ``duration_s``."""
        cond = self.conditions
        out = []
        for i in idx:
            omega0_rpm, setpoint_rpm, load_torque_nm = cond[i]
            out.append(Scenario(omega0_rpm, setpoint_rpm, load_torque_nm, duration_s))
        return out

    def metric(self, name: str) -> np.ndarray:
        return self.arrays["metrics"][:, METRIC_NAMES.index(name)]

    def split(self, seed: int = 0, test_fraction: float = 0.2) -> Split:
        """Seeded split by condition; statistics from the training conditions only; stored in DIR/splits/."""
        if not 0.0 < test_fraction < 1.0:
            raise ValueError(f"test_fraction = {test_fraction!r}: must be in (0, 1)")
        n = len(self)
        n_test = max(1, round(test_fraction * n)) if n > 1 else 0
        perm = np.random.default_rng(np.random.SeedSequence(seed)).permutation(n)
        test, train = np.sort(perm[:n_test]), np.sort(perm[n_test:])
        f = self.features[train].reshape(-1, self.features.shape[-1])
        mean = f.mean(axis=0)
        std = np.maximum(f.std(axis=0), 1e-12)
        s = Split(seed, float(test_fraction), train, test, mean, std)
        path = self.root / "splits" / f"split-seed{seed}-test{test_fraction:g}.json"
        body = {"dataset_config_hash": self.config_hash, **s.to_dict()}
        text = json.dumps(body, indent=1) + "\n"
        if not path.exists() or path.read_text() != text:
            atomic_write_text(path, text)
        return s

    def split_hash(self, s: Split) -> str:
        blob = json.dumps({"dataset": self.config_hash, **s.to_dict()}, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]
