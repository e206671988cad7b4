"""Small validators shared by the frozen config dataclasses: each error names the field, value and rule."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


def finite(owner: str, name: str, value: Any) -> float:
    # float("500") and float(True) succeed: a string or a bool here is a mistake, not a number
    if isinstance(value, (str, bytes, bool, np.bool_)):
        raise ValueError(f"{owner}.{name} = {value!r}: must be a real number")
    try:
        # a float32 is read as the decimal it prints as (np.float32(0.3) -> 0.3, not 0.30000001, which is
        # off the 0.01 s grid): the number its author wrote
        x = float(str(value)) if isinstance(value, np.floating) and value.dtype.itemsize < 8 else float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name} = {value!r}: must be a real number") from None
    except OverflowError:  # an int of hundreds of digits
        raise ValueError(f"{owner}.{name} = {str(value)[:20]}...: must be a finite real number") from None
    if not math.isfinite(x):
        raise ValueError(f"{owner}.{name} = {value!r}: must be a finite real number")
    return x


def positive(owner: str, name: str, value: Any) -> float:
    x = finite(owner, name, value)
    if x <= 0.0:
        raise ValueError(f"{owner}.{name} = {value!r}: must be > 0")
    return x


def non_negative(owner: str, name: str, value: Any) -> float:
    x = finite(owner, name, value)
    if x < 0.0:
        raise ValueError(f"{owner}.{name} = {value!r}: must be >= 0")
    return x


def triple(owner: str, name: str, value: Any) -> tuple[float, float, float]:
    """``value`` as 3 finite real numbers (Kp, Ki, Kd order); a string is not a sequence of numbers."""
    try:
        if isinstance(value, (str, bytes)):
            raise TypeError
        items = list(value)
    except TypeError:
        raise ValueError(f"{owner}.{name} = {value!r}: must be 3 numbers") from None
    if len(items) != 3:
        raise ValueError(f"{owner}.{name} = {value!r}: must be 3 numbers")
    a, b, c = (finite(owner, f"{name}[{k}]", x) for k, x in enumerate(items))
    return a, b, c


def reject_unknown(owner: str, given: Mapping[str, Any], allowed: set[str] | frozenset[str]) -> None:
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise ValueError(f"{owner}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def int_fields(owner: str, obj: Any, bounds: Sequence[tuple[str, int]]) -> None:
    """Each field ``name`` of ``obj`` an int (not a bool) >= its ``lo``, for ``(name, lo)`` in ``bounds``."""
    for name, lo in bounds:
        val = getattr(obj, name)
        if isinstance(val, bool) or not isinstance(val, int) or val < lo:
            raise ValueError(f"{owner}.{name} = {val!r}: must be an int >= {lo}")


def positive_fields(owner: str, obj: Any, names: Sequence[str]) -> None:
    """Each field of ``obj`` in ``names`` a finite number > 0 (not a bool)."""
    for name in names:
        val = getattr(obj, name)
        if isinstance(val, bool) or not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
            raise ValueError(f"{owner}.{name} = {val!r}: must be a finite number > 0")
