"""Sparse solves with the chain's operator ``A = lambda I - Q`` (an M-matrix).

``A`` is strictly diagonally dominant by rows (by ``lambda``) and its transpose by columns, so
both ``A v = b`` (value function) and ``A^T rho = d`` (occupancy) have unique nonnegative
solutions for nonnegative right-hand sides. Small and 2-D systems are factorised once by
SuperLU and both solves reuse the factors. Larger systems in more dimensions (where LU fill-in
grows fast) use BiCGSTAB with a Jacobi preconditioner, started from a previous solution when
one is given; convergence is checked on the residual and a failure raises. The choice depends
only on the system's size and dimension (:data:`DIRECT_MAX_UNKNOWNS`), never on time.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from densnav_data.errors import DensnavError

#: unknowns up to which a chain on a grid of at most 2 dimensions is factorised directly
DIRECT_MAX_UNKNOWNS = 400_000
#: the same for grids of 3 and more dimensions (LU fill-in grows much faster there)
DIRECT_MAX_UNKNOWNS_HIGH_DIM = 60_000
#: relative residual the iterative solver must reach
ITERATIVE_RTOL = 1e-11
ITERATIVE_MAXITER = 20_000


def use_direct(n_unknowns: int, n_dims: int) -> bool:
    """Whether a chain system of this size on an ``n_dims``-D grid is solved by LU."""
    limit = DIRECT_MAX_UNKNOWNS if n_dims <= 2 else DIRECT_MAX_UNKNOWNS_HIGH_DIM
    return n_unknowns <= limit


def _iterative(A: sp.csr_matrix, rhs: np.ndarray, x0: np.ndarray | None, what: str) -> np.ndarray:
    dinv = 1.0 / A.diagonal()
    M = spla.LinearOperator(A.shape, matvec=lambda x: dinv * x, dtype=float)
    x, info = spla.bicgstab(A, rhs, x0=x0, rtol=ITERATIVE_RTOL, atol=0.0,
                            maxiter=ITERATIVE_MAXITER, M=M)
    res = np.linalg.norm(A @ x - rhs) / max(np.linalg.norm(rhs), 1e-300)
    if info != 0 or not np.isfinite(res) or res > 1e3 * ITERATIVE_RTOL:
        raise DensnavError(f"chain: the iterative {what} solve did not converge (relative "
                           f"residual {res:.2e} after {ITERATIVE_MAXITER} iterations)")
    return x


class ChainSolver:
    """Solves ``A v = b`` and ``A^T r = d`` for one chain operator, factorising it at most once
    (see the module docstring for the choice of method)."""

    def __init__(self, A: sp.csr_matrix, n_dims: int) -> None:
        self.A = A
        self.direct = use_direct(A.shape[0], n_dims)
        self._lu = (spla.splu(A.tocsc(), permc_spec="COLAMD")
                    if self.direct and A.shape[0] else None)

    def solve(self, b: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        if self.A.shape[0] == 0:
            return np.zeros(0)
        if self._lu is not None:
            return self._lu.solve(np.asarray(b, dtype=float))
        return _iterative(self.A, b, x0, "value")

    def solve_transposed(self, d: np.ndarray) -> np.ndarray:
        if self.A.shape[0] == 0:
            return np.zeros(0)
        if self._lu is not None:
            return self._lu.solve(np.asarray(d, dtype=float), trans="T")
        return _iterative(self.A.T.tocsr(), d, None, "occupancy")
