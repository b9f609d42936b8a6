"""The one exception type densnav raises for bad input or an unsolvable request.

Every message names the culprit (file, field, shape, value) on one line; the CLI prints it
without a traceback.
"""

from __future__ import annotations


class DensnavError(ValueError):
    """A user-facing error: bad input, an invalid artifact, or a request that cannot be met."""


def check_finite(name: str, array, where: str = "") -> None:
    """Raise :class:`DensnavError` if ``array`` holds NaN or Inf, naming the first bad row.

    Parameters
    ----------
    name
        What the array is (``"x"``, ``"data/u"``...), used in the message.
    array
        Array of shape (N, ...) to check.
    where
        Optional location (a file path) prefixed to the message.
    """
    import numpy as np

    a = np.asarray(array)
    if a.size == 0 or np.isfinite(a).all():
        return
    bad = ~np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1) if a.ndim else np.array([True])
    row = int(np.flatnonzero(bad)[0])
    prefix = f"{where}: " if where else ""
    raise DensnavError(f"{prefix}{name} holds NaN or Inf (first at row {row})")


def check_int(name: str, value, minimum: int = 0, maximum: int | None = None) -> int:
    """``value`` as an int, or a :class:`DensnavError` naming ``name`` unless it is an integer
    (not a bool) in ``[minimum, maximum]``."""
    import numbers

    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if ok and value >= minimum and (maximum is None or value <= maximum):
        return int(value)
    bound = f">= {minimum}" if maximum is None else f"in {minimum}..{maximum}"
    kind = "a non-negative integer" if minimum == 0 and maximum is None else f"an integer {bound}"
    raise DensnavError(f"{name} must be {kind}, got {value!r}")
