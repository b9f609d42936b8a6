"""Writing trajectory datasets: :class:`DatasetWriter` appends episodes, crash-safely.

The store is written under a staging name beside its destination (``.NAME.writing-*``) and
renamed into place by :meth:`DatasetWriter.close`, so a failed write leaves the old store (or
nothing) at the destination. Inside the staging store the writer appends data rows BEFORE the
episode ends that commit them, and zarr's local store writes every file atomically, so a store
killed mid-write opens and holds every episode whose end was recorded (``docs/datasets.md``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from densnav_data.atomic import check_replaceable, commit_dir, discard_dir, staging_dir
from densnav_data.dataset_layout import (
    CHUNK_ROWS,
    SAMPLINGS,
    SCHEMA,
    SCHEMA_VERSION,
    compressors,
    is_zarr_store,
)
from densnav_data.errors import DensnavError, check_finite
from densnav_data.geometry import Box

__all__ = ["DatasetWriter", "prepare_output"]


def prepare_output(path: str | Path, overwrite: bool) -> Path:
    """Check that ``path`` may receive a new dataset (nothing is removed here).

    Refuses an existing path unless ``overwrite``; even then only a zarr store or an empty
    directory may be replaced (never an arbitrary file or folder). The old store is replaced
    only when the new one is complete (:meth:`DatasetWriter.close`).
    """
    return check_replaceable(path, overwrite, is_zarr_store, "a dataset")


class DatasetWriter:
    """Append episodes to a new trajectory dataset.

    Episodes are buffered and flushed once the buffer holds at least ``chunk_rows`` rows (and at
    :meth:`close`); each flush writes the data rows first, then the episode ends that commit them.

    Parameters
    ----------
    path
        Output store (``*.zarr``). An existing path is refused unless ``overwrite``.
    state_names, control_names
        Names of the state and input columns (n and m).
    dt
        Sampling period (s), > 0.
    has_xdot
        Whether episodes carry ``xdot``.
    attrs
        Further root attributes (robot, excitation, seed, provenance, sampling...). Must be
        JSON-able.
    state_units, control_units
        Units per column (default ``""``).
    box
        Domain of the state, recorded as ``domain``.
    chunk_rows
        Rows per zarr chunk (and minimum flush size).
    overwrite
        Replace an existing dataset at ``path``.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        state_names: list[str],
        control_names: list[str],
        dt: float,
        has_xdot: bool = True,
        attrs: dict | None = None,
        state_units: list[str] | None = None,
        control_units: list[str] | None = None,
        box: Box | None = None,
        chunk_rows: int = CHUNK_ROWS,
        overwrite: bool = False,
    ) -> None:
        import zarr

        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            raise DensnavError(f"dt must be a finite number > 0, got {dt!r}")
        if chunk_rows <= 0:
            raise DensnavError(f"chunk_rows must be > 0, got {chunk_rows}")
        self.n = len(state_names)
        self.m = len(control_names)
        if box is not None:
            box.check_dim(self.n, "dataset domain")
        self.path = prepare_output(path, overwrite)
        self.staging = staging_dir(self.path)
        self.has_xdot = has_xdot
        self.chunk_rows = int(chunk_rows)
        sampling = (attrs or {}).get("sampling", "unknown")
        if sampling not in SAMPLINGS:
            raise DensnavError(f"sampling must be one of {', '.join(SAMPLINGS)}, got {sampling!r}")
        root_attrs = {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "dt": float(dt),
            "state_names": list(state_names),
            "state_units": list(state_units or [""] * self.n),
            "control_names": list(control_names),
            "control_units": list(control_units or [""] * self.m),
            "domain": box.to_dict() if box is not None else None,
            "sampling": sampling,
            "status": "writing",
        } | {k: v for k, v in (attrs or {}).items() if k != "sampling"}
        self._root = zarr.open_group(str(self.staging), mode="w", zarr_format=3)
        self._root.attrs.update(root_attrs)
        data = self._root.require_group("data")
        meta = self._root.require_group("meta")
        widths = {"x": self.n, "u": self.m, "xdot": self.n, "t": None}
        self._arrays = {}
        for key, width in widths.items():
            if key == "xdot" and not has_xdot:
                continue
            shape = (0,) if width is None else (0, width)
            chunks = (self.chunk_rows,) if width is None else (self.chunk_rows, width)
            self._arrays[key] = data.create_array(
                key,
                shape=shape,
                chunks=chunks,
                dtype="float64",
                compressors=compressors(),
                fill_value=0.0,
                config={"write_empty_chunks": True},
            )
        self._ends = meta.create_array(
            "episode_ends", shape=(0,), chunks=(65536,), dtype="int64", fill_value=0,
            compressors=compressors(), config={"write_empty_chunks": True},
        )
        self._buffer: list[dict[str, np.ndarray]] = []
        self._buffer_rows = 0
        self.n_rows = 0
        self.n_episodes = 0
        self.closed = False

    # ------------------------------------------------------------------ appending
    def append_episode(
        self,
        x: np.ndarray,
        u: np.ndarray,
        xdot: np.ndarray | None = None,
        t: np.ndarray | None = None,
    ) -> None:
        """Buffer one episode (rows of ``x (T, n)``, ``u (T, m)``, ``xdot (T, n)``, ``t (T,)``).

        ``t`` defaults to ``(k + 1) dt``. Empty episodes are refused (episode ends increase
        strictly).
        """
        if self.closed:
            raise DensnavError(f"{self.path}: writer is closed")
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        T = x.shape[0] if x.ndim == 2 else -1
        where = f"{self.path} episode {self.n_appended}"
        if x.ndim != 2 or x.shape[1] != self.n or T == 0:
            raise DensnavError(f"{where}: x must have shape (T>0, {self.n}), got {x.shape}")
        if u.shape != (T, self.m):
            raise DensnavError(f"{where}: u must have shape ({T}, {self.m}), got {u.shape}")
        rows = {"x": x, "u": u}
        if self.has_xdot:
            if xdot is None:
                raise DensnavError(f"{where}: xdot is required (dataset was created with xdot)")
            xdot = np.asarray(xdot, dtype=np.float64)
            if xdot.shape != (T, self.n):
                raise DensnavError(
                    f"{where}: xdot must have shape ({T}, {self.n}), got {xdot.shape}")
            rows["xdot"] = xdot
        if t is None:
            t = (np.arange(T) + 1.0) * float(self._root.attrs["dt"])
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        if t.shape != (T,):
            raise DensnavError(f"{where}: t must have shape ({T},), got {t.shape}")
        rows["t"] = t
        for name, val in rows.items():
            check_finite(
                name, val, where=f"{self.path} episode {self.n_episodes + len(self._buffer)}"
            )
        self._buffer.append(rows)
        self._buffer_rows += T
        if self._buffer_rows >= self.chunk_rows:
            self.flush()

    @property
    def n_appended(self) -> int:
        """Episodes appended so far (written or still buffered)."""
        return self.n_episodes + len(self._buffer)

    def flush(self) -> None:
        """Write buffered episodes: data rows first, then their episode ends."""
        if not self._buffer:
            return
        start = self.n_rows
        stop = start + self._buffer_rows
        for key, arr in self._arrays.items():
            block = np.concatenate([ep[key] for ep in self._buffer], axis=0)
            arr.resize((stop,) + arr.shape[1:])
            arr[start:stop] = block
        lengths = np.array([ep["x"].shape[0] for ep in self._buffer], dtype=np.int64)
        ends = start + np.cumsum(lengths)
        e0 = self.n_episodes
        self._ends.resize((e0 + ends.size,))
        self._ends[e0:] = ends
        self.n_rows = stop
        self.n_episodes += ends.size
        self._buffer.clear()
        self._buffer_rows = 0

    def update_attrs(self, **attrs: Any) -> None:
        """Add or replace root attributes (JSON-able)."""
        self._root.attrs.update(attrs)

    def close(self, status: str = "complete", **attrs: Any) -> None:
        """Flush, mark the store ``status`` (``"complete"`` or ``"interrupted"``) and rename it
        into place (replacing an old store at :attr:`path`)."""
        if self.closed:
            return
        self.flush()
        self._root.attrs.update(
            attrs | {"status": status, "n_episodes": self.n_episodes, "n_samples": self.n_rows}
        )
        self.closed = True
        commit_dir(self.staging, self.path)

    def abort(self) -> None:
        """Drop the staging store: :attr:`path` keeps what it held before (or stays absent)."""
        self.closed = True
        discard_dir(self.staging)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
            return
        try:
            self.close("complete")
        except BaseException:  # Ctrl-C while closing: the old store (or none) stays
            self.abort()
            raise
