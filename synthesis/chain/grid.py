"""Regular cell grids on the state box: the cells of the Markov-chain discretisation.

A :class:`CellGrid` splits the box ``X = [lo, hi]`` into ``shape[0] x ... x shape[n-1]`` equal
cells, numbered in C order (the last axis fastest). It gives the cells' centres, the neighbour
of every cell across each of its ``2 n`` faces, Gauss rules on cells and on faces (for cell
averages of densities and objectives, and face averages of vector fields), the cell holding a
point, and the parent map between a grid and its refinement.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box

#: points evaluated per chunk when a function is averaged over many cells
CHUNK_POINTS = 1 << 18


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


def slot(d: int, side: int) -> int:
    """Index of the face of a cell normal to axis ``d`` on ``side`` +1 (upper) or -1 (lower)."""
    return 2 * d + (0 if side > 0 else 1)


def gauss_unit(nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes on [-1/2, 1/2] and weights summing to 1."""
    s, w = np.polynomial.legendre.leggauss(int(nodes))
    return 0.5 * s, 0.5 * w


def tensor_offsets(nodes: int, dims: int) -> tuple[np.ndarray, np.ndarray]:
    """Tensor Gauss rule on the unit cube [-1/2, 1/2]^dims: offsets (Q, dims), weights (Q,)."""
    s, w = gauss_unit(nodes)
    if dims == 0:
        return np.zeros((1, 0)), np.ones(1)
    mesh = np.meshgrid(*([s] * dims), indexing="ij")
    wmesh = np.meshgrid(*([w] * dims), indexing="ij")
    offsets = np.stack([m.ravel() for m in mesh], axis=1)
    weights = np.prod(np.stack([m.ravel() for m in wmesh], axis=1), axis=1)
    return offsets, weights


@dataclass(frozen=True)
class CellGrid:
    """``shape`` equal cells on ``box``.

    Parameters
    ----------
    box
        The state box.
    shape
        Cells per axis, each >= 2.
    """

    box: Box
    shape: tuple[int, ...]

    def __post_init__(self) -> None:
        shape = tuple(int(s) for s in np.atleast_1d(self.shape))
        if len(shape) != self.box.n:
            raise DensnavError(f"cell grid: {len(shape)} cell counts {list(shape)} for a "
                               f"{self.box.n}-D box")
        if any(s < 2 for s in shape):
            raise DensnavError(f"cell grid: need at least 2 cells per axis, got {list(shape)}")
        object.__setattr__(self, "shape", shape)

    @classmethod
    def from_cells(cls, box: Box, cells: int | Sequence[int]) -> CellGrid:
        """A grid with ``cells`` per axis (one number for every axis, or one per axis)."""
        arr = np.atleast_1d(np.asarray(cells))
        if arr.dtype.kind not in "iu" and not np.all(np.mod(arr, 1) == 0):
            raise DensnavError(f"cell grid: cells must be whole numbers, got {cells!r}")
        arr = arr.astype(int)
        if arr.size == 1:
            arr = np.full(box.n, int(arr[0]))
        return cls(box, tuple(int(a) for a in arr))

    # ------------------------------------------------------------------ sizes
    @property
    def n_dims(self) -> int:
        return self.box.n

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape))

    @cached_property
    def h(self) -> np.ndarray:
        """Cell widths (n,) (read-only)."""
        return _frozen(self.box.widths / np.asarray(self.shape))

    @cached_property
    def lo(self) -> np.ndarray:
        """The box's lower corner (n,) (read-only)."""
        return _frozen(self.box.lo_array)

    @cached_property
    def hi(self) -> np.ndarray:
        """The box's upper corner (n,) (read-only)."""
        return _frozen(self.box.hi_array)

    @property
    def cell_volume(self) -> float:
        return float(np.prod(self.h))

    def to_dict(self) -> dict[str, Any]:
        return {"box": self.box.to_dict(), "shape": list(self.shape)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CellGrid:
        try:
            return cls(Box.from_dict(d["box"]), tuple(int(s) for s in d["shape"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise DensnavError(f"cell grid: expected {{'box': ..., 'shape': [...]}}, got "
                               f"{d!r}") from exc

    # ------------------------------------------------------------------ geometry
    def axes(self) -> list[np.ndarray]:
        """Cell centres along each axis."""
        return [lo + h * (np.arange(s) + 0.5)
                for lo, h, s in zip(self.box.lo, self.h, self.shape, strict=True)]

    def multi_index(self, cells: np.ndarray | None = None) -> np.ndarray:
        """(N, n) integer coordinates of ``cells`` (flat indices; default every cell)."""
        flat = np.arange(self.n_cells) if cells is None else np.asarray(cells)
        return np.stack(np.unravel_index(flat, self.shape), axis=1)

    def centres(self, cells: np.ndarray | None = None) -> np.ndarray:
        """(N, n) cell centres of ``cells`` (default every cell)."""
        return self.box.lo_array + self.h * (self.multi_index(cells) + 0.5)

    def cell_of(self, X: np.ndarray) -> np.ndarray:
        """Flat index of the cell holding each row of X (points outside go to the nearest)."""
        X = np.asarray(X, dtype=float)
        k = np.floor((X - self.lo) / self.h).astype(np.int64)
        k = np.clip(k, 0, np.asarray(self.shape) - 1)
        return np.ravel_multi_index(tuple(k.T), self.shape)

    def stencil(self, X: np.ndarray, extrapolate: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The multilinear stencil between cell centres at the rows of X (R, n): the flat
        indices (R, 2^n) of the 2^n centres around each row and their weights (R, 2^n). In the
        outer half cells the weights extrapolate linearly (``extrapolate``) or hold the edge
        centre's value."""
        X = np.asarray(X, dtype=float)
        shape = np.asarray(self.shape)
        t = (X - self.lo) / self.h - 0.5  # position in centre-index units
        i0 = np.clip(np.floor(t).astype(np.int64), 0, shape - 2)
        f = t - i0
        if not extrapolate:
            f = np.clip(f, 0.0, 1.0)
        offsets, strides = self._stencil_offsets
        cells = (i0 @ strides)[:, None] + offsets[None, :]
        # the corners' weights, axis 0 most significant: the outer product of (1 - f, f)
        weights = np.ones((X.shape[0], 1))
        for d in range(self.n_dims):
            pair = np.stack([1.0 - f[:, d], f[:, d]], axis=1)
            weights = (weights[:, :, None] * pair[:, None, :]).reshape(X.shape[0], 2 << d)
        return cells, weights

    @cached_property
    def _stencil_offsets(self) -> tuple[np.ndarray, np.ndarray]:
        """(2^n,) the corners' flat offsets (axis 0 most significant), (n,) the strides."""
        n = self.n_dims
        shape = np.asarray(self.shape)
        strides = np.concatenate([np.cumprod(shape[::-1])[-2::-1], [1]]).astype(np.int64)
        bits = (np.arange(1 << n)[:, None] >> (n - 1 - np.arange(n))[None, :]) & 1
        return bits @ strides, strides

    def interpolate(self, values: np.ndarray, X: np.ndarray) -> np.ndarray:
        """Multilinear interpolation of per-cell ``values`` (N,) or (N, k) between the cell
        centres at the rows of X (R, n), extrapolated linearly in the outer half cells (as
        ``scipy.interpolate.RegularGridInterpolator(..., fill_value=None)``, without its
        per-call overhead). Returns (R,) or (R, k)."""
        V = np.asarray(values)
        cells, w = self.stencil(X)
        if V.ndim == 1:
            return np.matmul(V[cells][:, None, :], w[:, :, None])[:, 0, 0]
        return np.matmul(w[:, None, :], V[cells])[:, 0, :]

    def neighbours(self) -> np.ndarray:
        """(N, 2n) flat index of the neighbour across each face (:func:`slot` order), -1
        where the face is a face of the box."""
        idx = np.arange(self.n_cells).reshape(self.shape)
        out = np.full((self.n_cells, 2 * self.n_dims), -1, dtype=np.int64)
        for d in range(self.n_dims):
            for side in (1, -1):
                nb = np.full(self.shape, -1, dtype=np.int64)
                src = [slice(None)] * self.n_dims
                dst = [slice(None)] * self.n_dims
                if side > 0:
                    src[d], dst[d] = slice(0, -1), slice(1, None)
                else:
                    src[d], dst[d] = slice(1, None), slice(0, -1)
                nb[tuple(src)] = idx[tuple(dst)]
                out[:, slot(d, side)] = nb.ravel()
        return out

    def chunks(self, points_per_cell: int) -> Iterator[np.ndarray]:
        """Flat cell ranges small enough that ``points_per_cell`` points each fit a chunk."""
        step = max(1, CHUNK_POINTS // max(1, points_per_cell))
        for start in range(0, self.n_cells, step):
            yield np.arange(start, min(self.n_cells, start + step))

    def cell_average(self, f: Callable[[np.ndarray], np.ndarray], nodes: int = 3) -> np.ndarray:
        """Average of ``f(X) -> (P,)`` over every cell, by a tensor Gauss rule with ``nodes``
        points per axis; (N,)."""
        off, w = tensor_offsets(nodes, self.n_dims)
        out = np.empty(self.n_cells)
        for cells in self.chunks(w.size):
            P = self.centres(cells)[:, None, :] + off[None] * self.h
            vals = np.asarray(f(P.reshape(-1, self.n_dims)), dtype=float)
            out[cells] = vals.reshape(cells.size, w.size) @ w
        return out

    def face_rule(self, d: int, nodes: int) -> tuple[np.ndarray, np.ndarray]:
        """Gauss rule on a face normal to axis ``d``: offsets (Q, n) from the face centre in
        units of the cell widths (zero along ``d``) and weights (Q,) summing to 1."""
        off, w = tensor_offsets(nodes, self.n_dims - 1)
        full = np.zeros((w.size, self.n_dims))
        full[:, [k for k in range(self.n_dims) if k != d]] = off
        return full, w

    def face_points(self, cells: np.ndarray, d: int, side: int, offsets: np.ndarray
                    ) -> np.ndarray:
        """Points (len(cells), Q, n) on the ``side`` face normal to ``d`` of ``cells``."""
        centre = self.centres(cells)
        centre[:, d] += 0.5 * side * self.h[d]
        return centre[:, None, :] + offsets[None] * self.h

    # ------------------------------------------------------------------ hierarchy
    def refined(self, factor: int = 2) -> CellGrid:
        """The grid with every cell split into ``factor`` per axis."""
        return CellGrid(self.box, tuple(int(factor) * s for s in self.shape))

    def halved(self) -> CellGrid | None:
        """The next coarser grid of the coarse-to-fine hierarchy: an even count halved, an odd
        count to the largest odd count at most half of it (an axis with a cell centred on its
        midpoint, e.g. v = 0, keeps one); every spacing at least doubles. None if a count would
        fall below 4 cells."""
        out = []
        for s in self.shape:
            c = s // 2 if s % 2 == 0 else (s // 2 if (s // 2) % 2 else s // 2 - 1)
            if c < 4:
                return None
            out.append(c)
        return CellGrid(self.box, tuple(out))

    def parents_in(self, coarse: CellGrid) -> np.ndarray:
        """(N,) flat index in ``coarse`` of the cell holding each of this grid's centres."""
        return coarse.cell_of(self.centres())
