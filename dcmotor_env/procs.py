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
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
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


def check_backend(backend: str, scheduler: str | None) -> None:
    """A pool's ``backend`` (loky or dask) and Dask ``scheduler``, refused before any work."""
    if backend not in ("loky", "dask"):
        raise ValueError(f"backend = {backend!r}: must be 'loky' or 'dask'")
    if scheduler and backend != "dask":  # it would be ignored: the run would go to local processes
        raise ValueError(f"--scheduler {scheduler}: needs --backend dask")


def dask_client(workers: int, scheduler: str | None) -> tuple[Any, Any]:
    """A Dask client and the cluster it started: on the scheduler at ``scheduler`` (its workers are not
    ours; cluster None), else on a ``LocalCluster`` of ``workers`` single-threaded processes that die with
    this process. An unreachable scheduler is a ``ValueError`` (one line). Close both when done."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, TimeoutError, ValueError, TypeError) as e:
            raise ValueError(
                f"--scheduler {scheduler}: cannot reach a dask scheduler there within 10 s"
                f" ({type(e).__name__}: {str(e)[:120]})"
            ) from None
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    client = Client(cluster)
    client.run(die_with_parent)
    return client, cluster


class CandidatePool:
    """Where an optimiser scores a generation's candidates: in this process (``workers = 1`` on loky), in
    ``workers`` local loky processes, or on Dask (a ``LocalCluster`` of ``workers`` processes, or the
    scheduler at ``scheduler``, whose workers then set the number of groups). One pool serves every
    generation; close it (or use it as a context manager). The caller's results must not depend on how
    the candidates are grouped, so that the same search gives the same result wherever it runs."""

    @staticmethod
    def check(workers: int, backend: str, scheduler: str | None) -> None:
        """The arguments, refused before any work."""
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"--workers {workers!r}: must be an int >= 1")
        check_backend(backend, scheduler)

    def __init__(self, workers: int = 1, backend: str = "loky", scheduler: str | None = None) -> None:
        self.check(workers, backend, scheduler)
        self.workers = workers
        self.client: Any = None
        self.cluster: Any = None
        self.loky: Any = None
        if backend == "dask":
            self.client, self.cluster = dask_client(workers, scheduler)
            if scheduler:
                self.workers = max(1, len(self.client.scheduler_info().get("workers", {})))
        elif workers > 1:
            self.loky = parallel(workers).__enter__()

    @property
    def inline(self) -> bool:
        """Whether the calls run in this process."""
        return self.client is None and self.loky is None

    def groups(self, n: int) -> list[Any]:
        """``range(n)`` in at most ``workers`` contiguous, non-empty index arrays."""
        import numpy as np

        return [g for g in np.array_split(np.arange(n), min(self.workers, max(n, 1))) if g.size]

    def map(self, fn: Callable[..., Any], calls: list[tuple[Any, ...]]) -> list[Any]:
        """``[fn(*args) for args in calls]``, the calls run where the pool runs them."""
        if self.client is not None:
            return list(self.client.gather([self.client.submit(fn, *c, pure=False) for c in calls]))
        if self.loky is not None:
            from joblib import delayed

            return list(self.loky(delayed(fn)(*c) for c in calls))
        return [fn(*c) for c in calls]

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        if self.loky is not None:
            self.loky.__exit__(None, None, None)
        self.client = self.cluster = self.loky = None

    def __enter__(self) -> CandidatePool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def close_quietly(results: Any) -> None:
    """Close a generator of pool results now, whatever ended its loop (an interrupt above all).

    Left to the garbage collector, a joblib generator suspended at a ``yield`` was closed only when
    the interrupt's traceback was freed, after the CLI's one-line message (then joblib warned about
    the tasks it dropped), or not until interpreter exit, while its callback thread kept dispatching
    tasks. Closing aborts the pool's remaining tasks; the warning about them is expected here."""
    import warnings

    close = getattr(results, "close", None)
    if close is None:
        return
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=UserWarning, module="joblib.parallel")  # "tasks cancelled"
        close()


# loky's resource tracker is a separate interpreter that writes to our stderr after we exit. When an
# interrupt kills the workers mid-task it unlinks their semaphores (its job) and warns about each "leak",
# which would print after the CLI's one-line message. It starts with our interpreter's -W flags.
_TRACKER_QUIET = "ignore::UserWarning:joblib.externals.loky.backend.resource_tracker"


def quiet_resource_tracker() -> None:
    """Silence the cleanup warnings of loky's resource tracker (call before the first pool starts)."""
    if _TRACKER_QUIET not in sys.warnoptions:
        sys.warnoptions.append(_TRACKER_QUIET)


#: seconds an interrupted command has to clean up before it is ended anyway (its workers die with it)
INTERRUPT_GRACE_S = 10.0


class _Watchdog:
    """Ends the process ``grace_s`` after the first SIGINT or SIGTERM if it is still alive then: a
    clean-up that hangs (a pool's abort joins threads and processes) must not turn Ctrl-C into a hang."""

    def __init__(self, last_words: Callable[[bool], str] | None, grace_s: float) -> None:
        self.last_words, self.grace_s = last_words, grace_s
        self.said = False  # set once the CLI has printed its line: the watchdog then only exits
        self._timer: threading.Timer | None = None

    def arm(self, terminated: bool) -> None:
        if self._timer is None:
            self._timer = threading.Timer(self.grace_s, self._fire, (terminated,))
            self._timer.daemon = True
            self._timer.start()

    def _fire(self, terminated: bool) -> None:
        if not self.said and self.last_words is not None:
            try:
                sys.stderr.write(self.last_words(terminated) + "\n")
                sys.stderr.flush()
            except Exception:  # ending the process matters more than the line
                pass
        os._exit(143 if terminated else 130)


@contextmanager
def sigterm_as_interrupt(
    last_words: Callable[[bool], str] | None = None, grace_s: float = INTERRUPT_GRACE_S
) -> Iterator[_Watchdog]:
    """Within the block, SIGTERM raises ``Terminated`` in the main thread, SIGINT ``KeyboardInterrupt``
    (restored afterwards); either arms a watchdog that ends the process ``grace_s`` later if the
    clean-up hangs, printing ``last_words(terminated)`` unless ``watchdog.said`` was set."""
    dog = _Watchdog(last_words, grace_s)

    def on_term(signum: int, frame: Any) -> None:
        dog.arm(True)
        raise Terminated()

    def on_int(signum: int, frame: Any) -> None:
        dog.arm(False)
        raise KeyboardInterrupt()

    try:
        old_term = signal.signal(signal.SIGTERM, on_term)
    except ValueError:  # not the main thread: leave signals alone
        yield dog
        return
    old_int = (
        signal.signal(signal.SIGINT, on_int)
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler
        else None
    )
    try:
        yield dog
    finally:
        signal.signal(signal.SIGTERM, old_term)
        if old_int is not None:
            signal.signal(signal.SIGINT, old_int)
