"""Resource limits: the one place where densnav bounds what a request may allocate.

Every large allocation is estimated before it is made (dictionary size x samples in a fit,
grid cells in a synthesis, rollouts x steps in an evaluation, array sizes in an artifact) and
refused above a limit with the estimate in the message, instead of running for minutes and
dying with a MemoryError. The limits are documented in ``docs/limits.md``.

``DENSNAV_MEMORY_LIMIT`` (bytes, or with a suffix ``K``, ``M``, ``G``) overrides
:data:`MEMORY_LIMIT` for one process.
"""

from __future__ import annotations

import os

from densnav_data.errors import DensnavError

__all__ = ["MAX_DEGREE", "MAX_DICTIONARY", "MAX_GRID_CELLS", "MAX_ROLLOUTS", "MEMORY_LIMIT",
           "check_count", "check_memory", "format_bytes", "memory_limit"]

#: bytes one request may allocate for its largest arrays (default 4 GiB)
MEMORY_LIMIT = 4 * 2**30
#: functions in one dictionary (estimation or synthesis)
MAX_DICTIONARY = 20_000
#: polynomial degree per coordinate in a dictionary spec or an artifact header
MAX_DEGREE = 200
#: cells of a synthesis grid (all dimensions together)
MAX_GRID_CELLS = 4_000_000
#: Monte-Carlo rollouts of one evaluation
MAX_ROLLOUTS = 100_000

_SUFFIX = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}


def memory_limit() -> int:
    """:data:`MEMORY_LIMIT`, or ``DENSNAV_MEMORY_LIMIT`` when set."""
    text = os.environ.get("DENSNAV_MEMORY_LIMIT", "").strip().upper().removesuffix("B")
    if not text:
        return MEMORY_LIMIT
    scale = _SUFFIX.get(text[-1], 1)
    try:
        value = float(text[:-1] if text[-1] in _SUFFIX else text) * scale
    except ValueError as exc:
        raise DensnavError(
            f"DENSNAV_MEMORY_LIMIT={os.environ['DENSNAV_MEMORY_LIMIT']!r}: expected bytes, "
            "e.g. 8G or 500M"
        ) from exc
    if not value > 0:
        raise DensnavError(f"DENSNAV_MEMORY_LIMIT must be > 0, got {value:g}")
    return int(value)


def format_bytes(n: float) -> str:
    """``n`` bytes in the largest binary unit that keeps it >= 1 (``1.9 GiB``)."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} TiB"  # pragma: no cover


def check_memory(what: str, n_bytes: float, hint: str = "") -> None:
    """Refuse a request whose estimated allocation ``n_bytes`` exceeds :func:`memory_limit`.

    Parameters
    ----------
    what
        The request and its sizes, e.g. ``"fit: 165 functions x 2,000,000 samples"``.
    n_bytes
        The estimate.
    hint
        What to change (appended to the message).
    """
    limit = memory_limit()
    if n_bytes > limit:
        tail = f"; {hint}" if hint else ""
        raise DensnavError(
            f"{what} needs about {format_bytes(n_bytes)}, above the limit of "
            f"{format_bytes(limit)} (DENSNAV_MEMORY_LIMIT, docs/limits.md){tail}"
        )


def check_count(what: str, value: int, limit: int, hint: str = "") -> None:
    """Refuse a count (functions, cells, rollouts, degree) above its documented ``limit``."""
    if value > limit:
        tail = f"; {hint}" if hint else ""
        raise DensnavError(f"{what} is {value:,}, above the limit of {limit:,} "
                           f"(docs/limits.md){tail}")
