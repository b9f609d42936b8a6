"""The inequality rows of a linear program as dense, row-normalised blocks.

The dense interior-point method (:mod:`synthesis.dense_ipm`) and constraint generation
(:mod:`synthesis.cutting`) work on the navigation program's grid rows as dense per-group,
per-variable-block arrays: those rows are dense in their blocks (``docs/solvers.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synthesis.lp import LinearProgram

__all__ = ["DenseRowBlocks"]


@dataclass
class DenseRowBlocks:
    """The inequality rows of a program as dense per-group, per-block parts (row-normalised).

    ``parts[g]`` is a list of ``(column slice, (R_g, width) array)``; rows of group g occupy
    ``rows[g]`` of the stacked ``A_ub`` (the order of :meth:`LinearProgram.matrices`). Each
    row is divided by its Euclidean norm (``norms``), so slacks are distances in z.
    """

    n: int
    rows: list[slice]
    parts: list[list[tuple[slice, np.ndarray]]]
    b: np.ndarray
    norms: np.ndarray
    names: list[str]

    @classmethod
    def from_program(cls, lp: LinearProgram, drop: set[str] | None = None) -> DenseRowBlocks:
        drop = drop or set()
        rows, parts, bs, norms, names = [], [], [], [], []
        start = 0
        for g, gparts, b in lp.row_groups("ub"):
            if g.name in drop:
                continue
            dense = [(s, np.asarray(Mb.toarray(), dtype=float)) for s, Mb in gparts]
            nrm = np.sqrt(sum(np.einsum("ij,ij->i", M, M) for _, M in dense))
            nrm = np.where(nrm > 0, nrm, 1.0)
            parts.append([(s, M / nrm[:, None]) for s, M in dense])
            rows.append(slice(start, start + b.shape[0]))
            start += b.shape[0]
            bs.append(b / nrm)
            norms.append(nrm)
            names.append(g.name)
        b = np.concatenate(bs) if bs else np.zeros(0)
        return cls(lp.n_variables, rows, parts, b, np.concatenate(norms) if norms else b, names)

    @property
    def n_rows(self) -> int:
        return int(self.b.shape[0])

    def matvec(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros(self.n_rows)
        for r, gparts in zip(self.rows, self.parts, strict=True):
            for s, M in gparts:
                out[r] += M @ x[s]
        return out

    def rmatvec(self, y: np.ndarray) -> np.ndarray:
        out = np.zeros(self.n)
        for r, gparts in zip(self.rows, self.parts, strict=True):
            for s, M in gparts:
                out[s] += M.T @ y[r]
        return out

    def times(self, N: np.ndarray) -> np.ndarray:
        """``A_ub @ N`` (dense, row-normalised) for an (n, k) matrix N."""
        out = np.zeros((self.n_rows, N.shape[1]))
        for r, gparts in zip(self.rows, self.parts, strict=True):
            for s, M in gparts:
                out[r] += M @ N[s]
        return out
