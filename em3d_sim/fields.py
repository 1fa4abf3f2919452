"""Validators of parsed TOML values (scene files, the material library): each checks one value and
raises :class:`~em3d_core.errors.InputError` naming its key (``objects[2].radius``), which the
command line turns into one line and exit status 2."""
from __future__ import annotations

import math
from typing import Any

from em3d_core.errors import InputError


def table(v: Any, key: str) -> dict:
    if not isinstance(v, dict):
        raise InputError(f"must be a table, got {type(v).__name__}", field=key)
    return v


def no_unknown(d: dict, allowed: set[str], key: str) -> None:
    """Raise on the first key of ``d`` (alphabetically) not in ``allowed``; ``key`` is the table's."""
    unknown = sorted(set(d) - set(allowed))
    if unknown:
        prefix = f"{key}." if key else ""
        raise InputError(f"unknown key {unknown[0]!r}; expected one of {', '.join(sorted(allowed))}",
                         field=f"{prefix}{unknown[0]}")


def text(v: Any, key: str) -> str:
    if not isinstance(v, str):
        raise InputError(f"must be a string, got {v!r}", field=key)
    return v


def flag(v: Any, key: str) -> bool:
    if not isinstance(v, bool):
        raise InputError(f"must be true or false, got {v!r}", field=key)
    return v


def number(v: Any, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(f"must be a finite number, got {v!r}", field=key)
    return float(v)


def positive(v: Any, key: str) -> float:
    x = number(v, key)
    if not x > 0:
        raise InputError(f"must be positive, got {v!r}", field=key)
    return x


def nonneg(v: Any, key: str) -> float:
    x = number(v, key)
    if x < 0:
        raise InputError(f"must be non-negative, got {v!r}", field=key)
    return x


def in_range(v: Any, lo: float, hi: float, key: str) -> float:
    x = number(v, key)
    if not lo <= x <= hi:
        raise InputError(f"must be in [{lo}, {hi}], got {v!r}", field=key)
    return x


def integer(v: Any, key: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise InputError(f"must be an integer, got {v!r}", field=key)
    return v


def positive_int(v: Any, key: str) -> int:
    i = integer(v, key)
    if i <= 0:
        raise InputError(f"must be a positive integer, got {v!r}", field=key)
    return i


def floats(v: Any, n: int, key: str) -> list[float]:
    if not isinstance(v, list) or len(v) != n:
        raise InputError(f"must be an array of {n} numbers, got {v!r}", field=key)
    return [number(x, f"{key}[{i}]") for i, x in enumerate(v)]


def ints(v: Any, n: int, key: str) -> list[int]:
    if not isinstance(v, list) or len(v) != n:
        raise InputError(f"must be an array of {n} integers, got {v!r}", field=key)
    return [integer(x, f"{key}[{i}]") for i, x in enumerate(v)]
