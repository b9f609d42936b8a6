"""Trajectory datasets: a zarr v3 store in the "replay buffer" layout (``docs/datasets.md``).

Layout::

    OUT.zarr/
      data/x     (T, n)  float64   state x(t_k)
      data/u     (T, m)  float64   input in effect at t_k (see ``sampling`` below)
      data/xdot  (T, n)  float64   time derivative of x at t_k (MuJoCo qvel); absent for logs
      data/t     (T,)    float64   sample time t_k within its episode
      meta/episode_ends (E,) int64 episode k is rows ends[k-1]:ends[k] (ends[-1] = 0)

Root attributes: ``schema = "densnav.trajectories"``, ``schema_version = 1``, ``dt``,
``state_names``/``state_units``, ``control_names``/``control_units``, ``domain`` (box),
``robot`` (name, model hash, ...), ``excitation``, ``initial``, ``seed``, ``sampling``
(``"end_of_hold"`` for MuJoCo collection), ``control_hold``, ``xdot_source``, ``status``
(``"writing"`` | ``"complete"`` | ``"interrupted"``) and ``provenance`` (package versions...).

Crash safety: the writer appends data rows BEFORE the episode ends that commit them, and zarr's
local store writes every file atomically, so a store killed mid-write opens and holds every
episode whose end was recorded; rows past ``episode_ends[-1]`` are an uncommitted tail and are
ignored, and so are trailing zero entries of ``episode_ends`` in a store that is not
``complete`` (the array was grown, the killed writer never wrote the new ends into it).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from densnav_data.dataset_layout import (
    CHUNK_ROWS,
    DATA_ARRAYS,
    SAMPLINGS,
    SCHEMA,
    SCHEMA_VERSION,
    committed_ends,
    is_zarr_store,
)
from densnav_data.dataset_writer import DatasetWriter, prepare_output
from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from densnav_data.store_check import check_chunks, read_block

# the writer's names are importable from here too (the dataset module is the format's front)
__all__ = ["CHUNK_ROWS", "DATA_ARRAYS", "SAMPLINGS", "SCHEMA", "SCHEMA_VERSION", "Chunk",
           "DatasetWriter", "TrajectoryDataset", "prepare_output"]


def _open_group(p: Path) -> Any:
    """The zarr group at ``p`` (a DensnavError for anything else)."""
    import zarr

    if not p.exists():
        raise DensnavError(f"{p}: no such dataset")
    if not p.is_dir() or not is_zarr_store(p):
        raise DensnavError(f"{p}: not a zarr store (expected a directory with zarr.json)")
    try:
        return zarr.open_group(str(p), mode="r")
    except Exception as exc:  # noqa: BLE001 - any zarr failure is a bad store
        raise DensnavError(
            f"{p}: not a readable zarr group ({type(exc).__name__}: {exc})"
        ) from exc


def _check_attrs(p: Path, attrs: dict[str, Any]) -> None:
    """Schema and version, ``dt`` > 0, non-empty state and control names."""
    schema = attrs.get("schema")
    if schema != SCHEMA:
        raise DensnavError(
            f"{p}: not a densnav trajectory dataset (schema {schema!r}, expected {SCHEMA!r})"
        )
    version = attrs.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DensnavError(
            f"{p}: schema_version {version!r} is not supported "
            f"(this densnav reads version {SCHEMA_VERSION})"
        )
    dt = attrs.get("dt")
    if (
        not isinstance(dt, int | float)
        or isinstance(dt, bool)
        or not math.isfinite(dt)
        or dt <= 0
    ):
        raise DensnavError(f"{p}: attribute dt must be a finite number > 0, got {dt!r}")
    for key in ("state_names", "control_names"):
        names = attrs.get(key)
        if not isinstance(names, list) or not names:
            raise DensnavError(f"{p}: attribute {key} must be a non-empty list, got {names!r}")


def _check_arrays(p: Path, group: Any, attrs: dict[str, Any]) -> dict[str, Any]:
    """The data arrays present, each of the shape its names say."""
    for key in ("x", "u", "t"):
        if f"data/{key}" not in group:
            raise DensnavError(f"{p}: missing array data/{key}")
    if "meta/episode_ends" not in group:
        raise DensnavError(f"{p}: missing array meta/episode_ends")
    arrays = {k: group[f"data/{k}"] for k in DATA_ARRAYS if f"data/{k}" in group}
    n_state = len(attrs.get("state_names", []))
    n_inputs = len(attrs.get("control_names", []))
    expect = {"x": (2, n_state), "u": (2, n_inputs), "xdot": (2, n_state), "t": (1, None)}
    for k, a in arrays.items():
        ndim, width = expect[k]
        if a.ndim != ndim or (width is not None and a.shape[1] != width):
            want = "(T,)" if ndim == 1 else f"(T, {width})"
            raise DensnavError(f"{p}: data/{k} has shape {a.shape}, expected {want}")
    return arrays


def _read_ends(p: Path, group: Any, attrs: dict[str, Any], arrays: dict[str, Any]
               ) -> np.ndarray:
    """The committed episode ends: strictly increasing, within the data; a complete store's
    arrays all end at the last one."""
    ends_arr = group["meta/episode_ends"]
    if ends_arr.ndim != 1 or not np.issubdtype(ends_arr.dtype, np.integer):
        raise DensnavError(
            f"{p}: meta/episode_ends must be a 1-D integer array, got shape {ends_arr.shape} "
            f"dtype {ends_arr.dtype}"
        )
    check_chunks(p, group, ["meta/episode_ends"], 0)
    ends = np.asarray(read_block(p, ends_arr, "meta/episode_ends"), dtype=np.int64)
    if attrs.get("status") != "complete":
        ends = committed_ends(ends)
    if ends.size:
        steps = np.diff(np.concatenate([[0], ends]))
        if np.any(steps <= 0):
            k = int(np.flatnonzero(steps <= 0)[0])
            raise DensnavError(
                f"{p}: meta/episode_ends must be strictly increasing and positive; entry {k} "
                f"is {int(ends[k])} after {int(ends[k - 1]) if k else 0}"
            )
    n = int(ends[-1]) if ends.size else 0
    for k, a in arrays.items():
        if a.shape[0] < n:
            raise DensnavError(
                f"{p}: meta/episode_ends reaches row {n} but data/{k} has only "
                f"{a.shape[0]} rows"
            )
    if attrs.get("status") == "complete":
        lengths = {k: a.shape[0] for k, a in arrays.items()}
        if len(set(lengths.values()) | {n}) > 1:
            desc = ", ".join(f"data/{k} {v}" for k, v in lengths.items())
            raise DensnavError(f"{p}: mismatched lengths ({desc}; episode_ends[-1] {n})")
    return ends


@dataclass
class Chunk:
    """A block of whole episodes: rows of ``x, u, xdot (or None), t`` and their episode index."""

    x: np.ndarray
    u: np.ndarray
    xdot: np.ndarray | None
    t: np.ndarray
    episode_ids: np.ndarray

    def __len__(self) -> int:
        return int(self.x.shape[0])


class TrajectoryDataset:
    """A validated, read-only view of a trajectory dataset. Use :meth:`open`."""

    def __init__(self, path: Path, group: Any, attrs: dict, ends: np.ndarray) -> None:
        self.path = path
        self._group = group
        self.attrs = attrs
        self.episode_ends = ends
        self._cache: dict[str, np.ndarray | None] = {}

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(cls, path: str | Path, check_values: bool = True) -> TrajectoryDataset:
        """Open and validate the dataset at ``path``.

        Parameters
        ----------
        path
            A zarr store written by :class:`DatasetWriter` (or an importer).
        check_values
            Also scan every committed row for NaN/Inf (default; one pass in chunks).

        Raises
        ------
        DensnavError
            Missing or non-zarr path, another schema or version, missing arrays, bad shapes,
            episode_ends not increasing or past the data length, mismatched lengths,
            NaN/Inf values, dt <= 0, a missing chunk file, a chunk that does not decode.
        """
        p = Path(path)
        group = _open_group(p)
        attrs = dict(group.attrs)
        _check_attrs(p, attrs)
        arrays = _check_arrays(p, group, attrs)
        ends = _read_ends(p, group, attrs, arrays)
        check_chunks(p, group, [f"data/{k}" for k in arrays], int(ends[-1]) if ends.size else 0)
        ds = cls(p, group, attrs, ends)
        if check_values:
            ds._check_values()
        return ds

    def _check_values(self) -> None:
        """Raise naming the first non-finite row (global row index and its episode)."""
        offset = 0
        for chunk in self.iter_chunks():
            for name in DATA_ARRAYS:
                val = getattr(chunk, name)
                if val is None or np.isfinite(val).all():
                    continue
                bad = ~np.isfinite(val.reshape(val.shape[0], -1)).all(axis=1)
                local = int(np.flatnonzero(bad)[0])
                raise DensnavError(
                    f"{self.path}: data/{name} holds NaN or Inf (first at row {offset + local}) "
                    f"in episode {int(chunk.episode_ids[local])}"
                )
            offset += len(chunk)

    # ------------------------------------------------------------------ metadata
    @property
    def dt(self) -> float:
        return float(self.attrs["dt"])

    @property
    def n_samples(self) -> int:
        return int(self.episode_ends[-1]) if self.episode_ends.size else 0

    @property
    def n_episodes(self) -> int:
        return int(self.episode_ends.size)

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    @property
    def episode_lengths(self) -> np.ndarray:
        return np.diff(np.concatenate([[0], self.episode_ends])).astype(np.int64)

    @property
    def has_xdot(self) -> bool:
        return "data/xdot" in self._group

    @property
    def state_names(self) -> list[str]:
        return list(self.attrs["state_names"])

    @property
    def control_names(self) -> list[str]:
        return list(self.attrs["control_names"])

    @property
    def n_state(self) -> int:
        return len(self.state_names)

    @property
    def n_inputs(self) -> int:
        return len(self.control_names)

    @property
    def box(self) -> Box | None:
        d = self.attrs.get("domain")
        return Box.from_dict(d) if d else None

    @property
    def robot_name(self) -> str | None:
        robot = self.attrs.get("robot") or {}
        return robot.get("name")

    @property
    def sampling(self) -> str:
        return str(self.attrs.get("sampling", "unknown"))

    @property
    def status(self) -> str:
        return str(self.attrs.get("status", "unknown"))

    # ------------------------------------------------------------------ arrays
    def _full(self, key: str) -> np.ndarray | None:
        if key not in self._cache:
            name = f"data/{key}"
            self._cache[key] = (
                read_block(self.path, self._group[name], name, 0, self.n_samples)
                if name in self._group else None
            )
        return self._cache[key]

    @property
    def x(self) -> np.ndarray:
        return self._full("x")

    @property
    def u(self) -> np.ndarray:
        return self._full("u")

    @property
    def xdot(self) -> np.ndarray | None:
        return self._full("xdot")

    @property
    def t(self) -> np.ndarray:
        return self._full("t")

    @property
    def episode_ids(self) -> np.ndarray:
        """Episode index of every row, (n_samples,)."""
        return np.repeat(np.arange(self.n_episodes), self.episode_lengths)

    def _rows(self, start: int, stop: int) -> dict[str, np.ndarray | None]:
        out = {}
        for key in DATA_ARRAYS:
            name = f"data/{key}"
            out[key] = (read_block(self.path, self._group[name], name, start, stop)
                        if name in self._group else None)
        return out

    def episode(self, k: int) -> dict[str, np.ndarray | None]:
        """Arrays ``x, u, xdot (or None), t`` of episode ``k``."""
        if not -self.n_episodes <= k < self.n_episodes:
            raise DensnavError(f"{self.path}: episode {k} out of range (0..{self.n_episodes - 1})")
        k %= self.n_episodes
        return self._rows(int(self.episode_starts[k]), int(self.episode_ends[k]))

    def chunk_groups(self, rows: int = CHUNK_ROWS) -> list[tuple[int, int]]:
        """Episode ranges ``(first, last + 1)`` of at most ``rows`` rows (at least one episode)."""
        if rows <= 0:
            raise DensnavError(f"chunk rows must be > 0, got {rows}")
        groups, first = [], 0
        starts, ends = self.episode_starts, self.episode_ends
        while first < self.n_episodes:
            limit = starts[first] + rows
            last = int(np.searchsorted(ends, limit, side="right"))
            last = max(last, first + 1)
            groups.append((first, last))
            first = last
        return groups

    def iter_chunks(self, rows: int = CHUNK_ROWS) -> Iterator[Chunk]:
        """Yield :class:`Chunk` blocks of whole episodes, at most ``rows`` rows (or one episode)."""
        starts, ends = self.episode_starts, self.episode_ends
        for first, last in self.chunk_groups(rows):
            a, b = int(starts[first]), int(ends[last - 1])
            arr = self._rows(a, b)
            ids = np.repeat(np.arange(first, last), self.episode_lengths[first:last])
            yield Chunk(arr["x"], arr["u"], arr["xdot"], arr["t"], ids)

    def to_dask(self, rows: int = CHUNK_ROWS) -> dict[str, Any]:
        """Dask arrays (``da.from_zarr``) of the committed rows, blocks made of whole episodes.

        Returns a dict with keys ``x, u, t``, ``xdot`` when present, and ``episode_ids``.
        """
        import dask.array as da

        groups = self.chunk_groups(rows)
        sizes = tuple(
            int(self.episode_ends[b - 1] - self.episode_starts[a]) for a, b in groups
        ) or (0,)
        out: dict[str, Any] = {}
        for key in DATA_ARRAYS:
            name = f"data/{key}"
            if name not in self._group:
                continue
            arr = da.from_zarr(self._group[name])[: self.n_samples]
            chunks = (sizes,) + tuple((s,) for s in arr.shape[1:])
            out[key] = arr.rechunk(chunks)
        out["episode_ids"] = da.from_array(self.episode_ids, chunks=(sizes,))
        return out

    def summary(self) -> str:
        """A few human-readable lines describing the dataset."""
        lengths = self.episode_lengths
        lines = [
            f"{self.path}: {self.n_episodes} episodes, {self.n_samples} samples, "
            f"dt = {self.dt:g} s, status {self.status}",
            f"  state {self.state_names}  controls {self.control_names}  xdot: "
            f"{self.attrs.get('xdot_source', 'yes') if self.has_xdot else 'absent'}",
        ]
        if self.n_episodes:
            lines.append(
                f"  episode length min/mean/max = "
                f"{lengths.min()}/{lengths.mean():.1f}/{lengths.max()}"
            )
        robot = self.attrs.get("robot") or {}
        if robot:
            lines.append(
                f"  robot {robot.get('name')} (model sha256 {str(robot.get('model_hash'))[:12]})"
            )
        box = self.box
        if box is not None:
            lines.append(f"  domain lo={list(box.lo)} hi={list(box.hi)}")
        return "\n".join(lines)
