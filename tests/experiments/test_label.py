from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agents import dataset
from agents.dataset import DatasetError, LabelConfig, LabelDataset
from agents.ga import GAConfig
from experiments import label
from tests.conftest import copy_dataset, small_label_config

SMALL = GAConfig(population=8, generations=3)


def cfg(n: int = 12, **kw) -> LabelConfig:
    return LabelConfig(n=n, seed=4, shard_size=kw.pop("shard_size", 3), ga=kw.pop("ga", SMALL), **kw)


def test_the_shared_small_labelling_is_cfg() -> None:
    # small_label and small_label_2_workers (tests/conftest.py, one run per session) label cfg()
    assert small_label_config() == cfg()


def shards(d: Path) -> dict[str, np.ndarray]:
    return LabelDataset.load(d).arrays


def assert_same_dataset(a: Path, b: Path) -> None:
    assert (a / "labels.csv").read_bytes() == (b / "labels.csv").read_bytes()
    x, y = shards(a), shards(b)
    assert x.keys() == y.keys()
    for key in x:
        np.testing.assert_array_equal(x[key], y[key], err_msg=key)


def test_label_csv_and_shards(small_label: Path) -> None:
    # small_label: label.run(folder, cfg(), workers=1, progress=False), run once per session
    c = cfg()
    tmp_path = small_label
    path = tmp_path / "labels.csv"
    lines = path.read_text().splitlines()
    assert lines[0] == "omega0_rpm,setpoint_rpm,load_torque_nm,kp,ki,kd,objective"
    assert len(lines) == 13
    rows = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])
    d = shards(tmp_path)
    np.testing.assert_array_equal(rows[:, 3:6], d["gains"])
    # conditions come from the paper's ranges, depend only on (seed, i), and the rollout's objective is
    # the GA's
    assert np.all((rows[:, 0] >= 500) & (rows[:, 0] <= 3000) & (rows[:, 2] >= 0) & (rows[:, 2] <= 0.5))
    sc, _ = dataset.condition(4, 5)
    assert rows[5, 0] == sc.omega0_rpm
    np.testing.assert_array_equal(d["objective"], d["ga_objective"])
    assert d["features"].shape == (12, 150, 3) and d["ga_history"].shape == (12, 4)
    man = json.loads((tmp_path / "manifest.json").read_text())
    for key in ("preset", "plant", "gain_bounds", "weights", "ga", "env_id", "package_version", "seed"):
        assert key in man["settings"]
    assert man["config_hash"] == c.config_hash()


def test_workers_and_engine_grouping_do_not_change_results(
    small_label: Path, small_label_2_workers: Path
) -> None:
    # label.run(..., cfg(), workers=1) and workers=2, each run once per session (tests/conftest.py)
    assert_same_dataset(small_label, small_label_2_workers)


def test_resume_recomputes_nothing_finished(tmp_path: Path) -> None:
    c = cfg()
    seen: list[int] = []
    label.run(tmp_path, c, workers=1, progress=False, on_shard=seen.append)
    assert sorted(seen) == [0, 1, 2, 3]
    mtimes = {p: p.stat().st_mtime_ns for p in (tmp_path / "shards").iterdir()}
    again: list[int] = []
    label.run(tmp_path, c, workers=1, progress=False, on_shard=again.append)
    assert again == []
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "shards").iterdir()} == mtimes
    # a lost shard is the only one recomputed
    (tmp_path / "shards" / "shard-000002.npz").unlink()
    label.run(tmp_path, c, workers=1, progress=False, on_shard=again.append)
    assert again == [2]


def test_kill_9_then_rerun_equals_uninterrupted(tmp_path: Path) -> None:
    # 12 shards of 0.3-1 s (the CLI's labeller polishes each GA result): a kill after the third lands well
    # before the end even on a loaded machine (it lands within ~10 ms: the loop polls every 5 ms). No
    # audit: it runs after the last shard (differential evolution on 10 labels, half a minute per run)
    # and writes quality.json only, which is not compared
    args = ["--n", "24", "--seed", "9", "--population", "12", "--generations", "6", "--shard-size", "2"]
    args += ["--audit", "0"]
    ref, killed = tmp_path / "ref", tmp_path / "killed"
    cmd = [sys.executable, "-m", "experiments.cli", "label", *args, "--workers", "1", "--no-progress"]
    subprocess.run([*cmd, "--out", str(ref)], check=True, capture_output=True)
    proc = subprocess.Popen(
        [*cmd, "--out", str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        done = list((killed / "shards").glob("shard-*.npz")) if (killed / "shards").exists() else []
        if len(done) >= 3:
            break
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_done = len(list((killed / "shards").glob("shard-*.npz")))
    assert 3 <= n_done < 12 and not (killed / "labels.csv").exists()
    subprocess.run([*cmd, "--out", str(killed)], check=True, capture_output=True)
    assert_same_dataset(ref, killed)


def test_other_settings_are_refused_naming_the_difference(tmp_path: Path, small_label: Path) -> None:
    copy_dataset(small_label, tmp_path)  # what label.run(tmp_path, cfg(), workers=1) writes
    with pytest.raises(DatasetError, match=r"seed: 4 in the folder, 5 now"):
        label.run(tmp_path, LabelConfig(n=12, seed=5, shard_size=3, ga=SMALL), workers=1, progress=False)
    with pytest.raises(DatasetError, match=r"ga.population: 8 in the folder, 9 now"):
        label.run(tmp_path, cfg(ga=GAConfig(population=9, generations=3)), workers=1, progress=False)


def test_corrupt_or_truncated_shard_is_named(tmp_path: Path, small_label: Path) -> None:
    c = cfg()
    copy_dataset(small_label, tmp_path)  # what label.run(tmp_path, c, workers=1) writes
    bad = tmp_path / "shards" / "shard-000001.npz"
    blob = bad.read_bytes()
    bad.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(DatasetError, match=r"shard-000001\.npz"):
        label.run(tmp_path, c, workers=1, progress=False)
    with pytest.raises(DatasetError, match=r"shard-000001\.npz"):
        LabelDataset.load(tmp_path)
    # flipped bytes inside a member fail the zip CRC
    flipped = bytearray(blob)
    flipped[len(blob) // 2] ^= 0xFF
    bad.write_bytes(bytes(flipped))
    with pytest.raises(DatasetError, match=r"shard-000001\.npz"):
        LabelDataset.load(tmp_path)


@pytest.mark.parametrize(
    ("key", "edit", "match"),
    [
        ("gains", lambda a: a.__setitem__((1, 0), 123.0), r"gain Kp = 123\.0 of condition 4 is outside"),
        ("features", lambda a: a.__setitem__((2, 5, 1), np.nan), r"features of condition 5 is not finite"),
        ("gains", lambda a: a[:, :2].copy(), r"gains has shape \(3, 2\), must be \(3, 3\)"),
        ("features", lambda a: a[..., :2].copy(), r"features has shape"),
        ("objective", lambda a: -a, r"objective must be >= 0"),
    ],
)
def test_a_rewritten_shard_is_refused_naming_file_entry_and_rule(
    tmp_path: Path, small_label: Path, key, edit, match
) -> None:
    copy_dataset(small_label, tmp_path)  # what label.run(tmp_path, cfg(), workers=1) writes
    path = tmp_path / "shards" / "shard-000001.npz"
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    new = edit(data[key])
    if new is not None:
        data[key] = new
    dataset.write_shard(path, {k: v for k, v in data.items() if k != "config_hash"}, str(data["config_hash"]))
    with pytest.raises(DatasetError, match=r"shard-000001\.npz: " + match):
        LabelDataset.load(tmp_path)


def test_leftover_temp_files_are_ignored(tmp_path: Path) -> None:
    c = cfg()
    (tmp_path / "shards").mkdir(parents=True)
    label.prepare(tmp_path, c)
    (tmp_path / "shards" / ".shard-000000.npz.abc.tmp").write_bytes(b"half a shard")
    label.run(tmp_path, c, workers=1, progress=False)
    assert not list((tmp_path / "shards").glob(".*.tmp"))


def test_dask_local_cluster_equals_loky(tmp_path: Path, small_label_2_workers: Path) -> None:
    pytest.importorskip("distributed")
    # the loky run: label.run(..., cfg(), workers=2), once per session (tests/conftest.py)
    label.run(tmp_path / "dask", cfg(), workers=2, backend="dask", progress=False)
    assert_same_dataset(small_label_2_workers, tmp_path / "dask")


def test_dataset_split_by_condition_with_train_only_statistics(tmp_path: Path) -> None:
    label.run(tmp_path, cfg(n=20, shard_size=5), workers=1, progress=False)
    ds = LabelDataset.load(tmp_path)
    s = ds.split(seed=1)
    assert len(s.test) == 4 and len(s.train) == 16
    assert not set(s.train) & set(s.test) and sorted([*s.train, *s.test]) == list(range(20))
    f = ds.features[s.train].reshape(-1, 3)
    np.testing.assert_allclose(s.mean, f.mean(axis=0))
    np.testing.assert_allclose(s.std, f.std(axis=0))
    assert not np.allclose(s.mean, ds.features.reshape(-1, 3).mean(axis=0))
    assert ds.split(seed=1).train.tolist() == s.train.tolist()
    assert ds.split(seed=2).test.tolist() != s.test.tolist()
    stored = json.loads((tmp_path / "splits" / "split-seed1-test0.2.json").read_text())
    assert stored["train"] == s.train.tolist() and stored["mean"] == s.mean.tolist()


def test_dataset_made_by_another_version_still_loads(tmp_path: Path, small_label: Path) -> None:
    # Regression: loading recomputed the hash from today's settings (e.g. a PlantConfig field added
    # since), so a dataset written by an earlier version could not be loaded at all.
    c = cfg()
    copy_dataset(small_label, tmp_path)  # what label.run(tmp_path, c, workers=1) writes
    man = json.loads((tmp_path / "manifest.json").read_text())
    man["settings"]["plant"].pop("speed_noise_std_rpm")  # as written before that field existed
    old_hash = dataset.settings_hash(man["settings"])
    man["config_hash"] = old_hash
    (tmp_path / "manifest.json").write_text(json.dumps(man))
    for p in sorted((tmp_path / "shards").glob("shard-*.npz")):
        k = int(p.stem.split("-")[1])
        d = dataset.read_shard(p, c.config_hash(), c.shard_range(k))
        dataset.write_shard(p, d, old_hash)
    ds = LabelDataset.load(tmp_path)
    assert len(ds) == 12 and ds.config_hash == old_hash
    # resuming it with today's settings is refused, naming the difference
    with pytest.raises(DatasetError, match="speed_noise_std_rpm"):
        label.run(tmp_path, c, workers=1, progress=False)


def test_every_dataset_records_its_label_quality(tmp_path: Path) -> None:
    label.run(
        tmp_path, cfg(n=6, ga=GAConfig(population=8, generations=2)), workers=1, progress=False, audit=2
    )
    q = json.loads((tmp_path / "quality.json").read_text())
    assert q["config_hash"] == cfg(n=6, ga=GAConfig(population=8, generations=2)).config_hash()
    assert q["labels"]["n"] == 6 and q["audit"]["indices"] == [0, 5]
    a = q["audit"]
    ratio = np.array(a["objective_label"]) / np.array(a["objective_reference"])
    assert a["all"]["geomean_ratio"] == pytest.approx(float(np.exp(np.mean(np.log(ratio)))))
    # a tiny GA (8 x 2) is worse than the reference, which is the point of recording it
    assert a["all"]["geomean_ratio"] >= 0.99
    before = (tmp_path / "quality.json").stat().st_mtime_ns
    label.run(
        tmp_path, cfg(n=6, ga=GAConfig(population=8, generations=2)), workers=1, progress=False, audit=2
    )
    assert (tmp_path / "quality.json").stat().st_mtime_ns == before  # kept, not recomputed


def test_a_folder_made_before_the_stability_check_names_the_flag_that_resumes_it(tmp_path: Path) -> None:
    from dataclasses import replace

    from agents.ga import LABELLER

    old = dataset.LabelConfig(n=4, seed=0, ga=replace(LABELLER, stable_only=False))
    label.prepare(tmp_path, old)
    assert "stable_only" not in (tmp_path / "manifest.json").read_text()  # the hash of older folders
    with pytest.raises(dataset.DatasetError, match=r"ga\.stable_only.*add --allow-unstable"):
        label.prepare(tmp_path, dataset.LabelConfig(n=4, seed=0))
    label.prepare(tmp_path, old)  # the same settings resume


def test_low_setpoint_share_moves_only_the_chosen_set_points(tmp_path: Path) -> None:
    paper, low = cfg(), cfg(low_setpoint_share=0.5, low_setpoint_range_rpm=(0.0, 30.0))
    # a paper-range dataset's settings (so its config hash, which checkpoints record) do not change
    assert "low_setpoints" not in paper.settings() and paper.config_hash() != low.config_hash()
    assert low.settings()["low_setpoints"] == {"share": 0.5, "range_rpm": [0.0, 30.0]}
    assert LabelConfig.from_settings(low.settings()) == low
    assert cfg(low_setpoint_share=np.float32(0.5)).low_setpoint_share == 0.5  # any real number
    label.run(tmp_path, low, workers=1, progress=False)
    d = shards(tmp_path)
    moved = 0
    for i in range(low.n):
        a, b = paper.condition(i)[0], low.condition(i)[0]
        assert (a.omega0_rpm, a.load_at(0.0)) == (b.omega0_rpm, b.load_at(0.0))  # same draws
        if a != b:
            moved += 1
            assert 0.0 <= b.setpoint_at(0.0) <= 30.0
        assert d["setpoint_rpm"][i] == b.setpoint_at(0.0)
    assert 3 <= moved <= 9  # about half of 12


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"low_setpoint_share": 1.5}, r"low_setpoint_share = 1\.5: must be a number in \[0, 1\]"),
        ({"low_setpoint_share": True}, r"low_setpoint_share = True"),
        ({"low_setpoint_range_rpm": (30.0, 0.0)}, r"low_setpoint_range_rpm = \(30\.0, 0\.0\): must satisfy"),
        ({"low_setpoint_range_rpm": (0.0,)}, r"low_setpoint_range_rpm = \(0\.0,\): must be two numbers"),
        # a range the share 0 would leave unused
        ({"low_setpoint_range_rpm": (0.0, 60.0)}, r"\(0\.0, 60\.0\): needs low_setpoint_share > 0"),
    ],
)
def test_bad_low_setpoint_settings_are_named(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        cfg(**kw)
