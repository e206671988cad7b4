"""Worker processes that never outlive the command that started them, and clean interruptions.

Every process pool of the package (joblib's loky backend, dask's ``LocalCluster``) is made here, with
``die_with_parent`` run in each worker: on Linux it asks the kernel (``prctl(PR_SET_PDEATHSIG)``) to
SIGKILL the worker when its parent dies, however the parent dies (SIGKILL included, when no Python code
of the parent can run). loky's resource tracker then sees its pipe close and exits too. SIGTERM in the
parent becomes ``Terminated`` (a ``KeyboardInterrupt``), so SIGINT and SIGTERM take the same path: the
pools shut their workers down and the CLI prints one line saying what was kept.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

PR_SET_PDEATHSIG = 1


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C."""


def die_with_parent() -> None:
    """In a worker: be SIGKILLed when the parent dies (Linux; elsewhere a no-op). Exits at once if the
    parent is already gone (the worker was reparented to init before it got here)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() == 1:
        os._exit(1)


def parallel(n_jobs: int, **kwargs: Any) -> Any:
    """``joblib.Parallel`` with loky workers that die with this process (sequential for one job)."""
    from joblib import Parallel

    if n_jobs <= 1:
        return Parallel(n_jobs=1, backend="sequential", **kwargs)
    quiet_resource_tracker()
    return Parallel(n_jobs=n_jobs, backend="loky", initializer=die_with_parent, **kwargs)


# loky's resource tracker is a separate interpreter that writes to our stderr after we exit. When an
# interrupt kills the workers mid-task it unlinks their semaphores (its job) and warns about each "leak",
# which would print after the CLI's one-line message. It starts with our interpreter's -W flags.
_TRACKER_QUIET = "ignore::UserWarning:joblib.externals.loky.backend.resource_tracker"


def quiet_resource_tracker() -> None:
    """Silence the cleanup warnings of loky's resource tracker (call before the first pool starts)."""
    if _TRACKER_QUIET not in sys.warnoptions:
        sys.warnoptions.append(_TRACKER_QUIET)


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises ``Terminated`` in the main thread (restored afterwards)."""

    def handler(signum: int, frame: Any) -> None:
        raise Terminated()

    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


LOCK_NAME = ".dcmotor.lock"


def output_folder(out: str | os.PathLike[str]) -> Path:
    """Create ``out`` (and its parents) before any work, or say in one line why it cannot be."""
    p = Path(out)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ValueError(f"--out {p}: a file is in the way (it or a parent is not a folder)") from None
    except PermissionError as e:
        raise ValueError(f"--out {p}: cannot create it ({e.strerror})") from None
    return p


class FolderBusy(RuntimeError):
    """Another live process is writing to the folder."""


@contextmanager
def folder_lock(folder: str | os.PathLike[str]) -> Iterator[None]:
    """One writer per folder: an exclusive lock on ``FOLDER/.dcmotor.lock`` (``filelock``; an OS lock,
    released when its process ends however it ends). A second writer gets ``FolderBusy`` at once."""
    from filelock import FileLock, Timeout

    d = output_folder(folder)
    lock = FileLock(d / LOCK_NAME)
    try:
        lock.acquire(timeout=0)
    except Timeout:
        raise FolderBusy(
            f"{d}: another dcmotor process is writing to it (it holds {d / LOCK_NAME}); "
            "wait for it to finish, or use another --out"
        ) from None
    try:
        yield
    finally:
        lock.release()
