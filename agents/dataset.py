"""A ``dcmotor label`` dataset: its settings, its files, and reading it as training data.

``LabelConfig`` is everything that determines the labels (the manifest's settings and their config
hash); ``condition`` is condition i's scenario and GA seed; the shards are ``.npz`` files of
``SHARD_KEYS`` (``write_shard``, ``read_shard``, checked by ``check_shard``). The labelling itself
(``dcmotor label``) is ``experiments.label``.

``LabelDataset.load(DIR)`` reads every shard (checking each against the manifest). ``split(seed)`` is an
80/20 split **by condition** (no time step of a test condition is ever seen in training), and its z-score
statistics are computed on the training conditions only; both are stored in ``DIR/splits/`` so that a
model trained later can record exactly which split and normalisation it used.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import numbers
import os
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import dcmotor_env
from agents.ga import GAConfig, labeller
from dcmotor_env.actions import ActionMap
from dcmotor_env.files import atomic_write, atomic_write_text, loads_strict
from dcmotor_env.metrics import METRIC_KEYS, check_weights
from dcmotor_env.params import PRESETS, GainBounds, PlantConfig, get_preset
from dcmotor_env.scenario import Scenario, check_setpoint_range

FORMAT_VERSION = 1
METRIC_NAMES = (*METRIC_KEYS, "energy_j", "peak_voltage_v", "peak_current_a")
FEATURE_NAMES = ("error_rad_s", "integral_rad", "derivative_rad_s2")
#: the default ``LabelConfig.low_setpoint_range_rpm`` (and ``dcmotor label --low-setpoint-range``)
LOW_SETPOINT_RANGE_RPM = (0.0, 30.0)


class DatasetError(RuntimeError):
    """A dataset folder that cannot be used as it is (other settings, a corrupt shard)."""


#: the most conditions a dataset may have (the shipped ones have 1,000)
MAX_CONDITIONS = 1_000_000
#: the largest feature a shard may hold: a diverged rollout stops at the plant's speed limit, far below
MAX_FEATURE = 1e12


@dataclass(frozen=True)
class LabelConfig:
    """Everything that determines the labels (and so goes into the config hash)."""

    #: number of operating conditions
    n: int
    #: dataset seed (condition i depends on it and i)
    seed: int
    #: plant preset, or a ``PlantConfig`` (``dcmotor label --plant FILE``); the manifest records the plant
    preset: str | PlantConfig = field(default="paper", metadata={"choices": tuple(PRESETS)})
    #: conditions per shard file
    shard_size: int = 25
    weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    #: the GA's settings (None: the labeller of the preset's plant, ``agents.ga.labeller``)
    ga: GAConfig | None = None
    duration_s: float = 1.5
    #: in [0, 1]: the share of the conditions whose set-point is drawn from ``low_setpoint_range_rpm``
    #: instead of the paper's whole range (the same omega0 and load draws): below about 20 rpm under a
    #: large load, where constant gains stand on a cliff of eq. 21, the paper's range puts only 0.7 % of
    #: its conditions (0: all from the paper's range)
    low_setpoint_share: float = field(default=0.0, metadata={"metavar": "SHARE"})
    #: rpm, 0 <= LO < HI <= 3000, with ``low_setpoint_share`` > 0
    low_setpoint_range_rpm: tuple[float, float] = field(
        default=LOW_SETPOINT_RANGE_RPM, metadata={"metavar": "LO,HI", "hint": "rpm"}
    )

    def __post_init__(self) -> None:
        if isinstance(self.n, bool) or not isinstance(self.n, int) or not 1 <= self.n <= MAX_CONDITIONS:
            # (1e14 conditions would take millennia to label, and their shard list alone fills memory)
            raise ValueError(f"LabelConfig.n = {self.n!r}: must be an int in [1, {MAX_CONDITIONS}]")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"LabelConfig.seed = {self.seed!r}: must be an int >= 0")
        if not isinstance(self.shard_size, int) or self.shard_size < 1:
            raise ValueError(f"LabelConfig.shard_size = {self.shard_size!r}: must be an int >= 1")
        get_preset(self.preset)
        if self.ga is None:
            object.__setattr__(self, "ga", labeller(self.preset))
        elif not isinstance(self.ga, GAConfig):
            raise ValueError(f"LabelConfig.ga = {self.ga!r}: must be a GAConfig or None (the labeller)")
        object.__setattr__(self, "weights", check_weights(self.weights))
        share = self.low_setpoint_share
        if isinstance(share, bool) or not isinstance(share, numbers.Real) or not 0.0 <= share <= 1.0:
            raise ValueError(f"LabelConfig.low_setpoint_share = {share!r}: must be a number in [0, 1]")
        try:
            rng = check_setpoint_range(self.low_setpoint_range_rpm)
        except ValueError as e:
            raise ValueError(f"LabelConfig.low_{e}") from None
        if share == 0 and rng != LOW_SETPOINT_RANGE_RPM:
            # the range would be silently unused (and left out of the hash)
            raise ValueError(
                f"LabelConfig.low_setpoint_range_rpm = {self.low_setpoint_range_rpm!r}: needs"
                " low_setpoint_share > 0 (with 0 every set-point is drawn from the paper's range)"
            )
        object.__setattr__(self, "low_setpoint_share", float(share))
        object.__setattr__(self, "low_setpoint_range_rpm", rng)

    @property
    def labeller(self) -> GAConfig:
        """``ga``, resolved (never None after construction)."""
        assert self.ga is not None
        return self.ga

    @property
    def n_shards(self) -> int:
        return math.ceil(self.n / self.shard_size)

    def shard_range(self, k: int) -> range:
        return range(k * self.shard_size, min(self.n, (k + 1) * self.shard_size))

    @property
    def plant(self) -> PlantConfig:
        return get_preset(self.preset)

    def settings(self) -> dict[str, Any]:
        """The hashed part of the manifest."""
        plant = self.plant
        amap = ActionMap(plant.box)
        return {
            "format_version": FORMAT_VERSION,
            "n": self.n,
            "seed": self.seed,
            "preset": plant.name,
            "plant": plant.to_dict(),
            "gain_bounds": {"low": list(amap.bounds.low), "high": list(amap.bounds.high)},
            "search_space": {"kind": amap.kind, "decades": list(amap.decades)},
            "weights": list(self.weights),
            "ga": self.labeller.to_dict(),
            "shard_size": self.shard_size,
            "duration_s": self.duration_s,
            "env_id": dcmotor_env.ENV_ID,
            "package_version": dcmotor_env.__version__,
            "feature_names": list(FEATURE_NAMES),
            "metric_names": list(METRIC_NAMES),
            # recorded only when used, so that the hash of a paper-range dataset stays what it was
            **({"low_setpoints": self._low_setpoints()} if self.low_setpoint_share > 0 else {}),
        }

    def _low_setpoints(self) -> dict[str, Any]:
        return {"share": self.low_setpoint_share, "range_rpm": list(self.low_setpoint_range_rpm)}

    def config_hash(self) -> str:
        return settings_hash(self.settings())

    def condition(self, i: int) -> tuple[Scenario, np.random.SeedSequence]:
        """Scenario and GA seed of condition ``i`` of this dataset (:func:`condition`)."""
        return condition(self.seed, i, self.duration_s, self.low_setpoint_share, self.low_setpoint_range_rpm)

    def manifest(self) -> dict[str, Any]:
        return {"config_hash": self.config_hash(), "settings": self.settings()}

    @classmethod
    def from_settings(cls, s: dict[str, Any]) -> LabelConfig:
        return cls(
            n=s["n"],
            seed=s["seed"],
            preset=settings_plant(s),
            shard_size=s["shard_size"],
            weights=tuple(s["weights"]),
            ga=GAConfig(**s["ga"]),
            duration_s=s["duration_s"],
            **(
                {
                    "low_setpoint_share": s["low_setpoints"]["share"],
                    "low_setpoint_range_rpm": tuple(s["low_setpoints"]["range_rpm"]),
                }
                if "low_setpoints" in s
                else {}
            ),
        )


def settings_plant(s: dict[str, Any]) -> str | PlantConfig:
    """The plant a manifest's settings record: the preset's name where the recorded plant is that preset
    (or none is recorded), else the recorded ``PlantConfig``."""
    name, rec = s["preset"], s.get("plant")
    if name in PRESETS and (rec is None or rec == get_preset(name).to_dict()):
        return str(name)
    try:
        if not isinstance(rec, dict):
            raise ValueError("must be a JSON object (PlantConfig.to_dict())")
        return PlantConfig.from_dict(rec)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"manifest settings: plant = {rec!r:.80}: {e}") from None


def settings_hash(settings: dict[str, Any]) -> str:
    """The config hash of a settings dict (as stored in a manifest)."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def condition(
    seed: int,
    i: int,
    duration_s: float = 1.5,
    low_setpoint_share: float = 0.0,
    low_setpoint_range_rpm: tuple[float, float] = LOW_SETPOINT_RANGE_RPM,
) -> tuple[Scenario, np.random.SeedSequence]:
    """Scenario and GA seed of condition ``i``. With ``low_setpoint_share`` > 0, a uniform draw from
    ``SeedSequence(seed, spawn_key=(i, 2))`` below it moves the set-point's draw into
    ``low_setpoint_range_rpm``; every other condition is the one the share 0 gives."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(i, 0)))
    low = low_setpoint_share > 0 and (
        np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(i, 2))).uniform() < low_setpoint_share
    )
    sc = (
        Scenario.sample(rng, duration_s, setpoint_range_rpm=low_setpoint_range_rpm)
        if low
        else Scenario.sample(rng, duration_s)
    )
    return sc, np.random.SeedSequence(seed, spawn_key=(i, 1))


SHARD_KEYS = (
    "index",
    "omega0_rpm",
    "setpoint_rpm",
    "load_torque_nm",
    "gains",
    "objective",
    "ga_objective",
    "ga_history",
    "ga_evaluations",
    "diverged",
    "metrics",
    "features",
)


def shard_path(out: Path, k: int) -> Path:
    return out / "shards" / f"shard-{k:06d}.npz"


def write_shard(path: Path, arrays: dict[str, np.ndarray], config_hash: str) -> None:
    # values typed Any: numpy's stub lets any ``**`` key fill savez's ``allow_pickle: bool`` parameter,
    # though no shard key is called that
    members: dict[str, Any] = {"config_hash": np.array(config_hash), **arrays}
    atomic_write(path, lambda f: np.savez(f, **members))


def read_shard(
    path: Path, config_hash: str, expect: range, bounds: GainBounds | None = None
) -> dict[str, np.ndarray]:
    """Load and check one shard (its gains within ``bounds``, the plant's box; None: the paper's); any
    problem is a ``DatasetError`` naming the file."""
    try:
        with open(path, "rb") as f:
            blob = f.read()
        with np.load(io.BytesIO(blob), allow_pickle=False) as z:
            data = {key: z[key] for key in (*SHARD_KEYS, "config_hash")}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        raise DatasetError(
            f"{path}: corrupt or truncated shard ({type(e).__name__}: {e}); "
            "delete it and rerun to recompute it"
        ) from None
    if str(data["config_hash"]) != config_hash:
        raise DatasetError(f"{path}: made with config {data['config_hash']}, not {config_hash}")
    if not np.array_equal(data["index"], np.arange(expect.start, expect.stop)):
        raise DatasetError(f"{path}: holds conditions {data['index'][:3]}..., expected {expect}")
    del data["config_hash"]
    check_shard(path, data, bounds)
    return data


def check_shard(path: Path, data: dict[str, np.ndarray], bounds: GainBounds | None = None) -> None:
    """Shapes, types and values a shard must have to be trained on; a ``DatasetError`` naming the file,
    the entry and the rule otherwise (a rewritten or damaged shard never reaches training)."""
    n = data["index"].size
    shapes = {
        "omega0_rpm": (n,),
        "setpoint_rpm": (n,),
        "load_torque_nm": (n,),
        "gains": (n, 3),
        "objective": (n,),
        "ga_objective": (n,),
        "ga_evaluations": (n,),
        "diverged": (n,),
        "metrics": (n, len(METRIC_NAMES)),
    }
    for key, shape in shapes.items():
        if data[key].shape != shape:
            raise DatasetError(f"{path}: {key} has shape {data[key].shape}, must be {shape}")
    f = data["features"]
    if f.ndim != 3 or f.shape[0] != n or f.shape[2] != len(FEATURE_NAMES) or data["ga_history"].shape[0] != n:
        raise DatasetError(f"{path}: features has shape {f.shape}, must be ({n}, T, {len(FEATURE_NAMES)})")
    if f.shape[1] < 1:
        raise DatasetError(f"{path}: features has shape {f.shape}: must hold T >= 1 decisions per condition")
    for key in (*shapes, "features", "ga_history"):
        if data[key].dtype.kind not in "biuf":
            raise DatasetError(f"{path}: {key} has dtype {data[key].dtype}, must be numeric")
    for key in ("omega0_rpm", "setpoint_rpm", "load_torque_nm", "gains", "objective", "features"):
        bad = ~np.isfinite(data[key])
        if bad.any():
            row = int(data["index"][np.argwhere(bad)[0][0]])
            raise DatasetError(f"{path}: {key} of condition {row} is not finite; delete the shard and rerun")
    big = np.abs(f) > MAX_FEATURE
    if big.any():
        i, t, k = np.argwhere(big)[0]
        raise DatasetError(
            f"{path}: feature {FEATURE_NAMES[k]} = {float(f[i, t, k]):.3g} of condition"
            f" {int(data['index'][i])} at decision {t}: must be at most {MAX_FEATURE:g} in size"
        )
    box = bounds or GainBounds()
    low, high = np.asarray(box.low), np.asarray(box.high)
    out = (data["gains"] < low - 1e-9) | (data["gains"] > high + 1e-9)
    if out.any():
        i, j = np.argwhere(out)[0]
        raise DatasetError(
            f"{path}: gain {('Kp', 'Ki', 'Kd')[j]} = {float(data['gains'][i, j])!r} of condition"
            f" {int(data['index'][i])} is outside the box [{low[j]}, {high[j]}]"
        )
    if (data["objective"] < 0).any():
        raise DatasetError(f"{path}: objective must be >= 0 (eq. 21 is a sum of magnitudes)")


def settings_diff(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(old) | set(new)):
            out += settings_diff(old.get(key), new.get(key), f"{prefix}{key}.")
        return out
    return [] if old == new else [f"{prefix.rstrip('.')}: {old!r} in the folder, {new!r} now"]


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


def split_indices(n: int, seed: int, test_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """The sorted (train, test) condition indices of ``LabelDataset.split`` for ``n`` conditions: a
    seeded permutation, so they depend on ``n``, the seed and the fraction only."""
    n_test = max(1, round(test_fraction * n)) if n > 1 else 0
    perm = np.random.default_rng(np.random.SeedSequence(seed)).permutation(n)
    return np.sort(perm[n_test:]), np.sort(perm[:n_test])


#: how ``condition_hashes`` identifies a condition (recorded beside the hashes in a checkpoint)
CONDITION_HASH = "sha256[:16] of the JSON list [omega0_rpm, setpoint_rpm, load_torque_nm]"


def condition_hashes(conditions: np.ndarray) -> list[str]:
    """A short hash of each row of ``LabelDataset.conditions`` (omega0 [rpm], set-point [rpm], load
    [N m]; ``CONDITION_HASH``). A learned checkpoint records those of the conditions it was trained and
    selected on, so ``dcmotor heldout`` can tell them in any dataset without the training dataset."""
    rows = np.asarray(conditions, dtype=np.float64).reshape(-1, 3).tolist()
    return [hashlib.sha256(json.dumps(r).encode()).hexdigest()[:16] for r in rows]


def training_record(ds: LabelDataset, train: np.ndarray) -> dict[str, Any]:
    """A checkpoint's ``training_conditions``: the hashes of ``ds``'s conditions ``train``."""
    return {"hash": CONDITION_HASH, "sha256_16": condition_hashes(ds.conditions[train])}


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
            parts.append(read_shard(p, stored_hash, cfg.shard_range(k), cfg.plant.box))
        arrays = {key: np.concatenate([d[key] for d in parts]) for key in parts[0]}
        return cls(root, manifest, arrays)

    @property
    def config_hash(self) -> str:
        return str(self.manifest["config_hash"])

    @property
    def preset(self) -> str:
        """The name of the plant the labels were made on (a preset's, or a plant file's)."""
        return str(self.manifest["settings"]["preset"])

    @property
    def plant(self) -> PlantConfig:
        """The plant the labels were made on."""
        return get_preset(settings_plant(self.manifest["settings"]))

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
        train, test = split_indices(len(self), seed, test_fraction)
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
