"""Sparse solves with the chain's operator ``A = lambda I - Q`` (an M-matrix).

``A`` is strictly diagonally dominant by rows (by ``lambda``) and its transpose by columns, so
both ``A v = b`` (value function) and ``A^T rho = d`` (occupancy) have unique nonnegative
solutions for nonnegative right-hand sides.

* **Direct** (small systems, and 2-D grids up to :data:`DIRECT_MAX_UNKNOWNS`): SuperLU with
  COLAMD, factorised once; both solves reuse the factors.
* **Flow-ordered ILU + BiCGSTAB** (larger grids in 3 and more dimensions, where LU fill-in
  grows too fast: a 4-D LU took 13 s per policy at 12^4 cells). The cells are ordered along the
  policy's flow: the strongly connected components of the transition graph in topological
  order (every transition goes from an earlier component to a later one, so ``A`` permuted is
  block upper triangular and ILU is exact on all its trivial blocks), and inside a component
  by descending value of the previous policy (``hint``), since the chain mostly moves up its
  value function. The incomplete factors (:data:`ILU_DROP_TOL`) precondition BiCGSTAB, which
  starts from the previous value function when one is given and must reach the relative
  residual :data:`ITERATIVE_RTOL`, checked on the true residual; if it breaks down or has not
  converged in :data:`BICGSTAB_MAXITER` iterations, restarted GMRES with the same
  preconditioner continues from its iterate; a failure of both raises.
  The solves are then exact to that residual (the policy-iteration and LP agreement tests
  hold).

The method depends only on the system's size and dimension (:func:`use_direct`), never on time.
See ``docs/markov-chain.md`` for the measurements behind the choice.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components

from densnav_data.errors import DensnavError

#: unknowns up to which a chain on a grid of at most 2 dimensions is factorised directly
DIRECT_MAX_UNKNOWNS = 400_000
#: the same for grids of 3 and more dimensions (LU fill-in grows much faster there)
DIRECT_MAX_UNKNOWNS_HIGH_DIM = 4_096
#: relative residual the iterative solver must reach
ITERATIVE_RTOL = 1e-11
ITERATIVE_MAXITER = 2_000
#: BiCGSTAB iterations before GMRES takes over: policy iteration's solves on the 4-D force
#: chains took at most 65; on a mixed policy's operator (a bootstrap replicate's chain, two
#: atoms per cell) BiCGSTAB stagnated for all 2,000 iterations where GMRES then took 17-116
BICGSTAB_MAXITER = 300
#: restart length of the GMRES fallback (when BiCGSTAB breaks down or stagnates)
GMRES_RESTART = 60
#: drop tolerance and fill factor of the incomplete LU preconditioner (measured, see the docs)
ILU_DROP_TOL = 0.3
ILU_FILL_FACTOR = 10.0


def _residual(M: sp.csr_matrix, x: np.ndarray, rhs: np.ndarray) -> float:
    """Relative residual ``|M x - rhs| / |rhs|`` (inf for a non-finite x)."""
    if not np.all(np.isfinite(x)):
        return float("inf")
    return float(np.linalg.norm(M @ x - rhs) / max(np.linalg.norm(rhs), 1e-300))


def use_direct(n_unknowns: int, n_dims: int) -> bool:
    """Whether a chain system of this size on an ``n_dims``-D grid is solved by LU."""
    limit = DIRECT_MAX_UNKNOWNS if n_dims <= 2 else DIRECT_MAX_UNKNOWNS_HIGH_DIM
    return n_unknowns <= limit


def flow_order(A: sp.csr_matrix, hint: np.ndarray | None = None) -> np.ndarray:
    """A permutation of the unknowns along the chain's flow (see the module docstring).

    Tarjan-type algorithms (scipy's included) number the strongly connected components so that
    every edge between two components goes to a lower number; the components are therefore
    taken by descending number. If a scipy version numbers them otherwise the permutation is
    still valid, only a weaker preconditioner. ``hint`` (n,) orders the cells inside a
    component (descending); without it they keep their grid order."""
    G = (A - sp.diags(A.diagonal())).tocsr()
    _, labels = connected_components(G, directed=True, connection="strong")
    inner = np.zeros(A.shape[0]) if hint is None else -np.nan_to_num(np.asarray(hint, float))
    return np.lexsort((inner, -labels))


class ChainSolver:
    """Solves ``A v = b`` and ``A^T r = d`` for one chain operator, factorising it at most once
    (see the module docstring for the choice of method).

    Parameters
    ----------
    A
        The (n, n) operator ``lambda I - Q`` on the viable cells.
    n_dims
        Dimension of the grid (chooses the method).
    hint
        (n,) values ordering the cells inside a strongly connected component for the
        iterative method (the previous policy's value function); optional.
    """

    def __init__(self, A: sp.csr_matrix, n_dims: int, hint: np.ndarray | None = None) -> None:
        self.A = A
        self.direct = use_direct(A.shape[0], n_dims)
        self.iterations: list[int] = []
        self._lu = None
        self._ilu = None
        if not A.shape[0]:
            return
        if self.direct:
            self._lu = spla.splu(A.tocsc(), permc_spec="COLAMD")
            return
        self._perm = flow_order(A, hint)
        Ap = A[self._perm][:, self._perm].tocsc()
        self._Ap = Ap.tocsr()
        try:
            self._ilu = spla.spilu(Ap, drop_tol=ILU_DROP_TOL, fill_factor=ILU_FILL_FACTOR,
                                   permc_spec="NATURAL", diag_pivot_thresh=0.0,
                                   options={"SymmetricMode": True})
        except RuntimeError as exc:
            raise DensnavError(f"chain: the incomplete LU of the {A.shape[0]}-cell operator "
                               f"failed ({exc})") from exc

    def _iterative(self, b: np.ndarray, x0: np.ndarray | None, trans: bool) -> np.ndarray:
        p = self._perm
        M = self._Ap.T.tocsr() if trans else self._Ap
        ilu = self._ilu
        assert ilu is not None
        prec = spla.LinearOperator(M.shape, dtype=float, matvec=(
            (lambda x: ilu.solve(x, trans="T")) if trans else ilu.solve))
        rhs = np.asarray(b, dtype=float)[p]
        count = [0]

        def tick(_x: np.ndarray) -> None:
            count[0] += 1

        x, info = spla.bicgstab(M, rhs, x0=None if x0 is None else np.asarray(x0, float)[p],
                                rtol=ITERATIVE_RTOL, atol=0.0, maxiter=BICGSTAB_MAXITER,
                                M=prec, callback=tick)
        res = _residual(M, x, rhs)
        if info != 0 or not res <= 1e3 * ITERATIVE_RTOL:
            # BiCGSTAB can break down (a vanishing inner product); restarted GMRES cannot
            start = x if np.all(np.isfinite(x)) else None
            x, info = spla.gmres(M, rhs, x0=start, rtol=ITERATIVE_RTOL, atol=0.0,
                                 restart=GMRES_RESTART, maxiter=ITERATIVE_MAXITER, M=prec,
                                 callback=tick, callback_type="pr_norm")
            res = _residual(M, x, rhs)
        if info != 0 or not np.isfinite(res) or res > 1e3 * ITERATIVE_RTOL:
            what = "occupancy" if trans else "value"
            raise DensnavError(f"chain: the iterative {what} solve did not converge (relative "
                               f"residual {res:.2e} after {count[0]} iterations)")
        self.iterations.append(count[0])
        out = np.empty_like(x)
        out[p] = x
        return out

    def solve(self, b: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        """``A^{-1} b`` (``x0``: a starting guess for the iterative method)."""
        if self.A.shape[0] == 0:
            return np.zeros(0)
        if self._lu is not None:
            return self._lu.solve(np.asarray(b, dtype=float))
        return self._iterative(b, x0, trans=False)

    def solve_transposed(self, d: np.ndarray) -> np.ndarray:
        """``A^{-T} d``."""
        if self.A.shape[0] == 0:
            return np.zeros(0)
        if self._lu is not None:
            return self._lu.solve(np.asarray(d, dtype=float), trans="T")
        return self._iterative(d, None, trans=True)
