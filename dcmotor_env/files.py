"""Files shared by every artifact writer: atomic writes, strict JSON, output folders and their locks."""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO


def loads_strict(text: str | bytes) -> Any:
    """Strict JSON (RFC 8259) of a file a user hands us: ValueError for a syntax error, for the non-standard
    tokens NaN / Infinity, for a number that overflows a float (1e400), for a key that appears twice in an
    object (json keeps the last silently) and for nesting too deep to parse."""

    def refuse(token: str) -> Any:
        raise ValueError(f"non-strict JSON token {token}")

    def pairs(items: list[tuple[str, Any]]) -> dict[str, Any]:
        d: dict[str, Any] = {}
        for k, v in items:
            if k in d:
                raise ValueError(f"key {k!r} appears twice in an object")
            d[k] = v
        return d

    def number(token: str) -> float:
        x = float(token)
        if not math.isfinite(x):  # 1e400 parses as inf
            raise ValueError(f"number {token[:20]} overflows a float")
        return x

    try:
        return json.loads(text, parse_constant=refuse, parse_float=number, object_pairs_hook=pairs)
    except RecursionError:
        raise ValueError("nested too deeply") from None


def non_finite(value: Any, path: str = "") -> tuple[str, float] | None:
    """The dotted path and value of the first NaN or infinity in a JSON-like ``value`` (dicts, lists,
    tuples of numbers), or None: what strict JSON cannot write, named before a writer refuses it."""
    if isinstance(value, float) and not math.isfinite(value):
        return path, value
    if isinstance(value, dict):
        items: Any = value.items()
    else:
        items = enumerate(value) if isinstance(value, (list, tuple)) else ()
    for k, x in items:
        found = non_finite(x, f"{path}.{k}" if path else str(k))
        if found is not None:
            return found
    return None


def blank_folder(out: str | os.PathLike[str], flag: str = "--out") -> None:
    """ValueError for a blank folder name: ``Path("")`` is the current folder, never what was meant."""
    if not str(out).strip():
        raise ValueError(f"{flag} {str(out)!r}: must name a folder")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike[str], write: Callable[[BinaryIO], None]) -> Path:
    """Call ``write(f)`` on a temp file beside ``path``, fsync, then ``os.replace`` it onto ``path``.

    Readers see the old file or the whole new one, never a part; a crash leaves at most a ``.*.tmp`` file.
    The file gets the usual permissions (0666 less the umask), not mkstemp's 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    return atomic_write(path, lambda f: f.write(data))  # type: ignore[arg-type]


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


LOCK_NAME = ".dcmotor.lock"


def output_folder(out: str | os.PathLike[str], flag: str = "--out") -> Path:
    """Create ``out`` (and its parents) before any work, or say in one line, naming ``flag``, why it
    cannot be."""
    blank_folder(out, flag)
    p = Path(out)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ValueError(f"{flag} {p}: a file is in the way (it or a parent is not a folder)") from None
    except OSError as e:  # no permission, a name too long, a read-only or virtual file system
        raise ValueError(f"{flag} {p}: cannot create it ({e.strerror or e})") from None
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


def sha256_file(path: str | os.PathLike[str]) -> str:
    """The sha256 of a file, hex, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
