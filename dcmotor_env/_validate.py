"""Small validators shared by the frozen config dataclasses: each error names the field, value and rule."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


def finite(owner: str, name: str, value: Any) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name} = {value!r}: must be a real number") from None
    if isinstance(value, bool) or not math.isfinite(x):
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


def reject_unknown(owner: str, given: Mapping[str, Any], allowed: set[str] | frozenset[str]) -> None:
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise ValueError(f"{owner}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")
