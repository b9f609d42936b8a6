"""Validation helpers for problem specifications: allowed keys, vectors, positive numbers.

Every helper raises :class:`DensnavError` with one line naming the field (``where``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError


def check_keys(
    d: Mapping[str, Any], allowed: Iterable[str], where: str, required: Iterable[str] = ()
) -> None:
    """Reject unknown keys and missing required keys of the table ``d`` at ``where``."""
    if not isinstance(d, Mapping):
        raise DensnavError(f"{where}: expected a table, got {type(d).__name__} {d!r}")
    allowed = set(allowed)
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise DensnavError(
            f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}"
        )
    missing = [k for k in required if k not in d]
    if missing:
        raise DensnavError(f"{where}: missing required key(s) {missing}")


def vector(value: Any, n: int | None, where: str) -> np.ndarray:
    """A finite float vector (of length ``n`` if given)."""
    try:
        a = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise DensnavError(f"{where}: expected a list of numbers, got {value!r}") from exc
    if n is not None and a.shape[0] != n:
        raise DensnavError(f"{where}: expected {n} numbers, got {a.shape[0]} ({value!r})")
    if not np.all(np.isfinite(a)):
        raise DensnavError(f"{where}: values must be finite, got {value!r}")
    return a


def number(value: Any, where: str, *, positive: bool = False, nonnegative: bool = False) -> float:
    """A finite float, optionally > 0 or >= 0."""
    if isinstance(value, bool):
        raise DensnavError(f"{where}: expected a number, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise DensnavError(f"{where}: expected a number, got {value!r}") from exc
    if not np.isfinite(x):
        raise DensnavError(f"{where}: must be finite, got {value!r}")
    if positive and x <= 0:
        raise DensnavError(f"{where}: must be > 0, got {x:g}")
    if nonnegative and x < 0:
        raise DensnavError(f"{where}: must be >= 0, got {x:g}")
    return x


def kind_of(d: Mapping[str, Any], vocabulary: Iterable[str], where: str) -> str:
    """The ``kind`` of table ``d``, checked against ``vocabulary``."""
    if not isinstance(d, Mapping):
        raise DensnavError(f"{where}: expected a table with a 'kind', got {d!r}")
    vocabulary = list(vocabulary)
    kind = d.get("kind")
    if kind not in vocabulary:
        raise DensnavError(f"{where}.kind: {kind!r} is not one of {vocabulary}")
    return str(kind)
