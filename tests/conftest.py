"""Shared fixtures. The whole jobs several tests read (the main job `make reproduce` runs, `bench` on the
trials, ...) run once per session, also under pytest-xdist: the first worker that needs one computes it
under a file lock in the session's shared temporary folder and pickles its result there; the other
workers read it (https://pytest-xdist.readthedocs.io/en/stable/how-to.html, "Making session-scoped
fixtures execute only once"). Tests get the job's value and its output folder; they must not write in it.
"""

from __future__ import annotations

import os
import pickle
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from filelock import FileLock

import dcmotor_env

if TYPE_CHECKING:
    from agents.dataset import LabelConfig


@pytest.fixture(scope="session")
def trial1() -> dcmotor_env.Scenario:
    return dcmotor_env.Scenario.trial(1)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


def _shared_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.getbasetemp()
    # under xdist each worker's basetemp is a folder of the session's; without xdist, the parent would be
    # shared with earlier sessions, so the session's own folder is used
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def shared_job(
    tmp_path_factory: pytest.TempPathFactory, name: str, make: Callable[[Path], Any]
) -> tuple[Any, Path]:
    """``make(folder)``'s value (picklable) and ``folder``, computed once per test session."""
    root = _shared_root(tmp_path_factory)
    folder = root / f"shared-{name}"
    done = root / f"shared-{name}.pickle"
    with FileLock(str(root / f"shared-{name}.lock")):
        if not done.exists():
            if folder.exists():  # an attempt that failed: start again
                shutil.rmtree(folder)
            folder.mkdir()
            value = make(folder)
            tmp = done.with_suffix(".tmp")
            tmp.write_bytes(pickle.dumps(value))
            tmp.replace(done)
            return value, folder
    return pickle.loads(done.read_bytes()), folder


@pytest.fixture(scope="session")
def paper_main_job(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[dict], Path]:
    """`make reproduce`'s first command: ``reproduce.run(out, "paper", workers=1)`` (with robustness);
    its records and ``out``."""

    def make(out: Path) -> list[dict]:
        from experiments import reproduce

        return reproduce.run(out, "paper", workers=1)

    return shared_job(tmp_path_factory, "paper-main-job", make)


@pytest.fixture(scope="session")
def realistic_main_job(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[dict], Path]:
    """`make reproduce`'s second command's trials: ``reproduce.run(out, "realistic", workers=1,
    robustness=False)``; its records and ``out``."""

    def make(out: Path) -> list[dict]:
        from experiments import reproduce

        return reproduce.run(out, "realistic", workers=1, robustness=False)

    return shared_job(tmp_path_factory, "realistic-main-job", make)


@pytest.fixture(scope="session")
def paper_bench_trials(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[dict], Path]:
    """``bench`` of reproduce's controllers on the trials (paper preset); its records and its ``out``."""

    def make(out: Path) -> list[dict]:
        from experiments import bench, reproduce

        runs = bench.run(
            list(reproduce.CONTROLLERS), bench.parse_scenarios("trials"), "paper", out, progress=False
        )
        return [r.record() for r in runs]

    return shared_job(tmp_path_factory, "paper-bench-trials", make)


#: the small labelling most of tests/experiments/test_label.py reads (its ``cfg()``): 12 conditions in
#: shards of 3, seed 4, a GA of 8 x 3
def small_label_config() -> LabelConfig:  # imported late: collection stays light
    from agents.dataset import LabelConfig
    from agents.ga import GAConfig

    return LabelConfig(n=12, seed=4, shard_size=3, ga=GAConfig(population=8, generations=3))


def _small_label(tmp_path_factory: pytest.TempPathFactory, workers: int) -> Path:
    def make(out: Path) -> None:
        from experiments import label

        label.run(out, small_label_config(), workers=workers, progress=False)

    return shared_job(tmp_path_factory, f"small-label-{workers}-workers", make)[1]


@pytest.fixture(scope="session")
def small_label(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder of ``label.run(out, small_label_config(), workers=1, progress=False)`` (read only:
    tests that change a dataset copy it with ``copy_dataset``)."""
    return _small_label(tmp_path_factory, 1)


@pytest.fixture(scope="session")
def small_label_2_workers(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same labelling with ``workers=2`` (loky); read only."""
    return _small_label(tmp_path_factory, 2)


def copy_dataset(src: Path, dst: Path) -> Path:
    """A copy of a shared dataset folder (file times kept) that a test may change."""
    shutil.copytree(src, dst, copy_function=shutil.copy2, dirs_exist_ok=True)
    return dst


# Scheduling. `make test` runs `pytest -n 2 --dist worksteal`: each worker first gets half of the tests
# (in the order below), then an idle worker takes the end of the other's queue. The suite's wall time is
# bounded below by its longest chains, so the long tests are split into two lanes of about equal total
# time (longest first, each to the lighter lane), one at the head of each half; the rest follow in
# collection order. Tests that read one shared job (the main job) are one entry: one lane, so that no
# worker waits on the lock while the other computes it. Times: seconds on a busy 2-core machine, warm
# numba cache (rough, from --durations).
LONG_TESTS: dict[tuple[str, ...], float] = {
    ("tests/dcmotor_env/test_kernel.py::test_cached_variants_do_not_collide",): 110.0,  # compiles, cold
    ("tests/experiments/test_bench.py::test_reproduce_full_pipeline_small",): 60.0,
    (  # paper_main_job and paper_bench_trials
        "tests/test_readme.py::test_bench_and_reproduce_agree_record_for_record",
        "tests/test_readme.py::test_readme_objective_table_is_the_main_jobs",
        "tests/test_readme.py::test_readme_table1_is_the_main_jobs",
    ): 85.0,
    ("tests/dcmotor_env/test_env.py::test_no_nan_over_3e4_random_steps",): 24.0,
    ("tests/agents/test_phase.py::test_train_phase_writes_a_checkpoint_the_bench_loads",): 20.0,
    ("tests/test_readme.py::test_readme_realistic_tables_are_the_main_jobs",): 72.0,
    ("tests/experiments/test_label.py::test_kill_9_then_rerun_equals_uninterrupted",): 47.0,
    ("tests/test_rl_zoo.py::test_rl_zoo_trains_with_the_repo_conf_file[sac]",): 45.0,
    ("tests/dcmotor_env/test_procs.py::test_two_simultaneous_starts_one_writes_the_other_is_told_why",): 42.0,
    ("tests/dcmotor_env/test_procs.py::test_a_killed_label_run_leaves_no_worker_alive",): 35.0,
    ("tests/dcmotor_env/test_procs.py::test_a_second_writer_is_refused_before_it_touches_the_folder",): 29.0,
    ("tests/dcmotor_env/test_procs.py::test_ctrl_c_prints_one_line_and_keeps_the_finished_shards",): 23.0,
    ("tests/test_rl_zoo.py::test_rl_zoo_trains_with_the_repo_conf_file[ppo]",): 23.0,
    ("tests/agents/test_sb3.py::test_smoke_training_writes_zip_metadata_and_logs",): 22.0,
    ("tests/agents/test_labeller.py::test_gain_table_without_the_library_records_it_and_labels_as_",): 18.0,
    ("tests/dcmotor_env/test_procs.py::test_an_interrupt_between_shards_stops_the_pool_at_once_and_",): 13.0,
    ("tests/experiments/test_label.py::test_dask_local_cluster_equals_loky",): 12.0,
}


def pytest_collection_modifyitems(
    session: pytest.Session, config: pytest.Config, items: list[pytest.Item]
) -> None:
    entries: dict[tuple[str, ...], list[pytest.Item]] = {key: [] for key in LONG_TESTS}
    rest: list[pytest.Item] = []
    for item in items:
        key = next((k for k in LONG_TESTS if item.nodeid.startswith(k)), None)
        (entries[key] if key is not None else rest).append(item)
    lanes: list[list[pytest.Item]] = [[], []]
    load = [0.0, 0.0]
    for key in sorted(LONG_TESTS, key=LONG_TESTS.__getitem__, reverse=True):
        if entries[key]:
            lane = load.index(min(load))
            lanes[lane] += entries[key]
            load[lane] += LONG_TESTS[key]
    half = len(items) // 2  # worksteal's first share: the first half of the order
    fill = max(0, half - len(lanes[0]))
    items[:] = [*lanes[0], *rest[:fill], *lanes[1], *rest[fill:]]
