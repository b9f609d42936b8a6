"""The trajectory dataset's layout: schema, arrays, chunking, compression, commit rule.

Shared by the reader (:mod:`densnav_data.dataset`) and the writer
(:mod:`densnav_data.dataset_writer`); the layout itself is described in ``docs/datasets.md``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SCHEMA = "densnav.trajectories"
SCHEMA_VERSION = 1
CHUNK_ROWS = 65536
DATA_ARRAYS = ("x", "u", "xdot", "t")
SAMPLINGS = ("end_of_hold", "start_of_hold", "unknown")


def compressors() -> list:
    """Blosc/zstd, then a CRC-32C checksum of every chunk (a corrupt chunk fails to read)."""
    from zarr.codecs import BloscCodec, BloscShuffle, Crc32cCodec

    return [BloscCodec(cname="zstd", clevel=5, shuffle=BloscShuffle.bitshuffle), Crc32cCodec()]


def is_zarr_store(path: Path) -> bool:
    return (path / "zarr.json").is_file() or (path / ".zgroup").is_file()


def committed_ends(ends: np.ndarray) -> np.ndarray:
    """The episode ends a writer committed: a trailing run of zeros is dropped.

    The writer grows ``meta/episode_ends`` (a metadata write) before it writes the new ends
    (a chunk write); a writer killed between the two leaves entries that read as the fill
    value 0, which no committed end can be (ends are positive). Only for stores that are not
    ``complete``.
    """
    nonzero = np.flatnonzero(ends != 0)
    return ends[: int(nonzero[-1]) + 1 if nonzero.size else 0]
