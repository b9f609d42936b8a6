"""Solve a linear program: one entry, :func:`solve`, choosing its path from size and structure.

Paths (``method``):

* ``"full"``: one library solve on every row (:mod:`synthesis.lp_solvers`: HiGHS or
  Clarabel on the flat matrices, OSQP's ridge QP through cvxpy);
* ``"dense"`` (what ``"auto"`` takes on the paper's programs from :data:`DENSE_MIN_NNZ`
  inequality nonzeros on): the dense interior-point method (:mod:`synthesis.dense_ipm`) on the
  LP with its defined blocks substituted away; its point is returned when the certificate
  holds on the full matrices (:func:`synthesis.certificate.certify`, ``CERT_TOL``), an
  improving ray verified the same way returns "unbounded"; a converged but unverified point
  goes on to constraint generation (:mod:`synthesis.cutting`, at most
  :data:`AUTO_CUTTING_ROUNDS` rounds and :data:`CUTTING_MAX_FRACTION` of the rows); anything
  inconclusive falls back to the full solve, so statuses and infeasibility hints are the
  library solver's;
* ``"cutting"``: constraint generation always (the IPM only predicts the active rows).

Every choice and every cap is a function of the LP (sizes, fill, iteration / pivot / round
counts), never of elapsed time: the same LP takes the same path on any machine and under any
load. The thresholds below are the one place they are set; ``docs/solvers.md`` gives the
measurements behind them.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from synthesis.certificate import certify, certify_ray
from synthesis.cutting import generate_constraints
from synthesis.dense_ipm import IPMResult, dense_ipm
from synthesis.dense_rows import DenseRowBlocks
from synthesis.lp import LinearProgram, Solution
from synthesis.lp_solvers import LIBRARY_SOLVERS, solve_with_library

METHODS = ("auto", "dense", "cutting", "full")
#: "auto" takes the dense path from this many inequality nonzeros on (below it one library
#: solve is fast: legendre:8 on example2-wide, 1.0e5 nonzeros, HiGHS 0.4 s)
DENSE_MIN_NNZ = 200_000
#: ... when the inequality rows fill at least this fraction of their dense blocks (the paper's
#: programs fill 0.71 - 0.99; a sparse program, a Markov chain's, goes to the library solver)
DENSE_MIN_FILL = 0.5
#: ... and the dense blocks take at most this many bytes (the suite's largest: 26 MB)
DENSE_MAX_BYTES = 1e9
#: relative primal / dual residual and duality gap under which a dense point is accepted
CERT_TOL = 1e-8
#: constraint generation after an unverified dense point ("auto"): at most this many rounds
#: (measured: 1 on the suite) and this fraction of the rows in the working set, then the full
#: solve
AUTO_CUTTING_ROUNDS = 4
CUTTING_MAX_FRACTION = 0.5

__all__ = ["AUTO_CUTTING_ROUNDS", "CERT_TOL", "CUTTING_MAX_FRACTION", "DENSE_MAX_BYTES",
           "DENSE_MIN_FILL", "DENSE_MIN_NNZ", "METHODS", "dense_path_fits", "solve"]


def dense_path_fits(lp: LinearProgram, mats: dict[str, Any], drop: set[str] | None = None
                    ) -> bool:
    """Whether "auto" takes the dense path on ``lp`` (:data:`DENSE_MIN_NNZ`,
    :data:`DENSE_MIN_FILL`, :data:`DENSE_MAX_BYTES`): a function of its sizes only."""
    A = mats["A_ub"]
    if A is None or A.nnz < DENSE_MIN_NNZ:
        return False
    drop = drop or set()
    cells = sum(b.shape[0] * (s.stop - s.start) for g, parts, b in lp.row_groups("ub")
                if g.name not in drop for s, _ in parts)
    return A.nnz >= DENSE_MIN_FILL * cells and 8.0 * cells <= DENSE_MAX_BYTES


def _verified(pred: IPMResult, mats: dict[str, Any], rows: DenseRowBlocks, solver: str,
              t0: float) -> Solution | None:
    """The dense IPM's own point or ray when its certificate holds on the full LP."""
    if pred.status == "optimal":
        cert = certify(mats, pred.x, pred.lam_ub, pred.y_eq, tol=CERT_TOL)
        if cert.ok:
            sol = Solution("optimal", pred.x, float(mats["c"] @ pred.x), 0.0,
                           time.perf_counter() - t0, solver,
                           method=("dense-ipm + crossover (verified)" if pred.pivots
                                   else "dense-ipm (verified)"),
                           rounds=0, working_rows=rows.n_rows, max_violation=cert.primal,
                           predictor_iterations=pred.iterations, predictor_status=pred.status)
            sol.certificate = cert.describe()
            return sol
    if pred.status == "unbounded":
        ok, why = certify_ray(mats, pred.ray)
        if ok:  # the full LP is unbounded: an improving ray, verified on its matrices
            sol = Solution("unbounded", None, None, 0.0, time.perf_counter() - t0, solver,
                           method="dense-ipm (verified ray)", rounds=0,
                           predictor_iterations=pred.iterations, predictor_status=pred.status)
            sol.certificate = why
            return sol
    return None


def _dense_path(lp: LinearProgram, mats: dict[str, Any], solver: str, *, drop: set[str] | None,
                verbose: bool, solver_options: dict[str, Any] | None, feas_tol: float,
                max_rounds: int, cutting_only: bool) -> Solution | str:
    """The dense IPM, its verified point, else constraint generation; the reason if
    inconclusive. ``cutting_only``: constraint generation always, uncapped but by
    ``max_rounds``."""
    t0 = time.perf_counter()
    if mats["A_ub"] is None or mats["A_ub"].shape[0] == 0:
        return "no inequality rows"
    rows = DenseRowBlocks.from_program(lp, drop)
    A_eq = mats["A_eq"].toarray() if mats["A_eq"] is not None else None
    pred = dense_ipm(mats["c"], A_eq, mats["b_eq"], rows)
    if not cutting_only:
        sol = _verified(pred, mats, rows, solver, t0)
        if sol is not None:
            return sol
    if pred.status in ("numerical", "unbounded") or (pred.status != "optimal"
                                                     and not cutting_only):
        # measured: a stalled prediction (thin feasible sets: legendre:8, RBFs) ranks the rows
        # poorly and the working LPs grow to 40-100 % of the rows; the full solve is faster
        return f"predictor {pred.status} after {pred.iterations} iterations"
    return generate_constraints(
        rows, mats, pred, solver, feas_tol=feas_tol,
        max_rounds=max_rounds if cutting_only else min(max_rounds, AUTO_CUTTING_ROUNDS),
        max_fraction=None if cutting_only else CUTTING_MAX_FRACTION, verbose=verbose,
        solver_options=solver_options)


def solve(lp: LinearProgram, method: str = "auto", *, solver: str = "highs", ridge: float = 1e-6,
          drop: set[str] | None = None, verbose: bool = False,
          solver_options: dict[str, Any] | None = None, feas_tol: float = 1e-7,
          max_rounds: int = 20) -> Solution:
    """Solve ``lp`` (maximise) by ``method`` with the library ``solver`` (module docstring).

    Parameters
    ----------
    lp
        The linear program.
    method
        ``"auto"`` (the dense path when :func:`dense_path_fits`, else ``"full"``),
        ``"dense"`` (the dense path whatever the size), ``"cutting"`` or ``"full"``. The
        osqp solver (the ridge QP) always takes ``"full"``.
    solver
        ``"highs"`` (default), ``"clarabel"`` or ``"osqp"``.
    ridge
        The QP's ridge (osqp).
    drop
        Row groups left out.
    solver_options
        Passed to the library solver.
    feas_tol
        Largest violation of a full-grid row (relative to its largest coefficient) accepted at
        the returned point on the cutting path.
    max_rounds
        Working LPs of constraint generation at most.

    Returns
    -------
    Solution
        ``z`` is always the built LP's (defined blocks evaluated); ``method`` says which path
        answered.
    """
    solver = solver.lower()
    if solver not in LIBRARY_SOLVERS:
        raise DensnavError(f"solver {solver!r} is not one of {list(LIBRARY_SOLVERS)}")
    if method not in METHODS:
        raise DensnavError(f"method must be one of {list(METHODS)}, got {method!r}")
    if solver == "osqp":
        method = "full"
    t0 = time.perf_counter()
    # the fast paths work on the LP with its defined blocks substituted away (the split
    # control bounds Clarabel factors faster are the same rows on fewer variables there);
    # the library's full solve on the LP as built
    lift: Callable[[np.ndarray], np.ndarray] | None = None
    lp_fast, lift = lp.without_definitions() if method != "full" else (lp, None)
    fast = lp_fast.matrices(drop)
    build = time.perf_counter() - t0
    if method == "auto":
        method = "dense" if dense_path_fits(lp_fast, fast, drop) else "full"
    reason, fallback = "", 0.0
    if method != "full":
        sol = _dense_path(lp_fast, fast, solver, drop=drop, verbose=verbose,
                          solver_options=solver_options, feas_tol=feas_tol,
                          max_rounds=max_rounds, cutting_only=method == "cutting")
        if isinstance(sol, Solution):
            sol.compile_seconds += build
            if sol.z is not None and lift is not None:  # the definitions are exact
                sol.z = lift(sol.z)
            return sol
        reason, fallback = sol, time.perf_counter() - t0 - build
    t1 = time.perf_counter()
    mats = fast if lp_fast is lp else lp.matrices(drop)
    build += time.perf_counter() - t1
    sol = solve_with_library(mats, solver, ridge=ridge, verbose=verbose,
                             solver_options=solver_options)
    sol.compile_seconds += build
    sol.solve_seconds += fallback
    sol.method = f"full ({reason})" if reason else "full"
    return sol
