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
