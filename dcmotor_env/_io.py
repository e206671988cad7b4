"""Atomic file writes shared by every artifact writer (datasets, checkpoints, results, figures)."""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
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
