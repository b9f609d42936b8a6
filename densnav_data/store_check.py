"""Missing and corrupt chunks of a dataset store, found before they are read as numbers.

zarr reads a missing chunk file as the fill value (zeros), so a deleted chunk would silently
turn into zero rows. :func:`check_chunks` therefore requires, on open, a chunk file for every
chunk holding committed rows (the writer stores empty chunks too, ``write_empty_chunks``), and
:func:`read_block` turns a chunk that fails to decode (bad bytes, a failed CRC-32C checksum on
stores written since the checksum codec was added) into one line naming the store and array.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError

__all__ = ["check_chunks", "read_block"]


def check_chunks(p: Path, group: Any, names: list[str], n_rows: int) -> None:
    """Raise :class:`DensnavError` if a chunk file holding rows ``0 .. n_rows - 1`` of one of
    the arrays ``names`` of the store ``p`` is missing (local stores only)."""
    for name in names:
        if name not in group:
            continue
        arr = group[name]
        rows = arr.shape[0] if name.startswith("meta/") else min(n_rows, arr.shape[0])
        if rows == 0:
            continue
        encode = getattr(arr.metadata, "encode_chunk_key", None)
        if encode is None:  # zarr v2 layout: not written by densnav
            continue
        tail = (0,) * (arr.ndim - 1)
        for i in range(math.ceil(rows / arr.chunks[0])):
            key = encode((i, *tail))
            if not (p / name / key).is_file():
                raise DensnavError(
                    f"{p}: {name} chunk {key} (rows {i * arr.chunks[0]}..) is missing; the "
                    "store is incomplete (copy it again or re-collect it)"
                )


def read_block(p: Path, arr: Any, name: str, start: int | None = None,
               stop: int | None = None) -> np.ndarray:
    """Rows ``start:stop`` of the zarr array ``arr`` (``name`` in the store ``p``), or a
    :class:`DensnavError` if a chunk cannot be decoded (corrupt bytes, failed checksum)."""
    try:
        return np.asarray(arr[start:stop])
    except (MemoryError, KeyboardInterrupt):
        raise
    except Exception as exc:  # noqa: BLE001 - any codec failure is a corrupt chunk
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise DensnavError(
            f"{p}: {name} has a corrupt chunk ({type(exc).__name__}: {first[:120]})"
        ) from exc
