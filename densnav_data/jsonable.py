"""The one JSON encoder of densnav: numpy values and containers to plain JSON values.

Every JSON document densnav writes (artifact headers, ``metrics.json``, the benchmark's
``results.json``, ``--json`` reports, problem specifications) goes through :func:`jsonable`.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np

NonFinite = Literal["null", "string"]


def jsonable(obj: Any, nonfinite: NonFinite = "null") -> Any:
    """``obj`` with numpy scalars and arrays, tuples and mapping keys made JSON-safe.

    Parameters
    ----------
    obj
        Any nesting of mappings, lists, tuples, numpy arrays and scalars.
    nonfinite
        How NaN and +-Inf are written: ``"null"`` (JSON null, the default; ``metrics.json``
        documents null as "infinite / unknown") or ``"string"`` (``"inf"``, ``"-inf"``,
        ``"nan"``: artifact headers, where the value itself is the diagnosis).

    Returns
    -------
    Any
        Dicts with string keys, lists, str, int, float, bool and None only.
    """
    if isinstance(obj, dict):
        return {str(k): jsonable(v, nonfinite) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v, nonfinite) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist(), nonfinite)
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        v = float(obj)
        if math.isfinite(v):
            return v
        return None if nonfinite == "null" else str(v)
    return obj
