"""Constraint generation on the navigation LP's grid rows, exact for the full-grid LP.

The program has ~5 G dense grid rows over ~3 D columns, of which only ~n - n_eq are active at
a vertex. Given a prediction of the active rows (the dense interior-point method's
multipliers and slacks), the library solver solves the LP on all equality rows plus the
predicted inequality rows and every small row group; every full-grid row is then evaluated at
the working solution, rows violated by more than ``feas_tol`` (relative to the row's largest
coefficient) are added and the working LP re-solved, until none is.

Exactness: the working LP is a relaxation of the full-grid LP (a subset of its rows). Its
optimum z* also satisfies every full-grid row, so z* is feasible for the full LP and at least
as good as any full-LP point: it is optimal for the full-grid LP, to the solver's and
``feas_tol``'s tolerance (``docs/solvers.md``).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from synthesis.dense_ipm import IPMResult
from synthesis.dense_rows import DenseRowBlocks
from synthesis.lp import OK_STATUSES, Solution
from synthesis.lp_solvers import solve_with_library

SMALL_GROUP = 8  # row groups with at most this many rows are always in the working set

__all__ = ["SMALL_GROUP", "generate_constraints", "predicted_rows", "violated_rows"]


def predicted_rows(rows: DenseRowBlocks, pred: IPMResult, n_free: int, *,
                   ratio: float = 1e-2, factor: float = 1.5) -> np.ndarray:
    """Rows the predictor sees as active: ``lam_i >= ratio * s_i``, and at least the
    ``factor * n_free`` rows of largest ``lam_i / s_i`` (a vertex has ``n_free`` = n - n_eq
    active rows), plus every small group."""
    score = np.divide(pred.lam, pred.slack, out=np.full_like(pred.lam, np.inf),
                      where=pred.slack > 0)
    keep = score >= ratio
    k = min(rows.n_rows, int(np.ceil(factor * max(n_free, 1))))
    keep[np.argsort(-score)[:k]] = True
    for r in rows.rows:
        if r.stop - r.start <= SMALL_GROUP:
            keep[r] = True
    return np.flatnonzero(keep)


def violated_rows(rows: DenseRowBlocks, z: np.ndarray, working: np.ndarray,
                  feas_tol: float) -> tuple[np.ndarray, float]:
    """Rows outside ``working`` violated at z by more than ``feas_tol`` x the row's largest
    coefficient (and the largest such relative violation over all rows)."""
    scale = np.zeros(rows.n_rows)
    for r, gparts in zip(rows.rows, rows.parts, strict=True):
        scale[r] = np.max([np.abs(M).max(axis=1) for _, M in gparts], axis=0)
    viol = (rows.matvec(z) - rows.b) / np.where(scale > 0, scale, 1.0)
    inside = np.zeros(rows.n_rows, dtype=bool)
    inside[working] = True
    bad = np.flatnonzero((viol > feas_tol) & ~inside)
    return bad, float(np.max(viol, initial=0.0))


def _working_options(solver: str, solver_options: dict[str, Any] | None) -> dict[str, Any]:
    """The solver's options for the small working LPs: HiGHS by dual simplex (an exact vertex,
    no crossover)."""
    opts = dict(solver_options or {})
    if solver == "highs":
        opts["highs_options"] = {"solver": "simplex", **opts.get("highs_options", {})}
        if opts["highs_options"].get("solver") == "ipm":
            opts["highs_options"]["solver"] = "simplex"
    return opts


def generate_constraints(rows: DenseRowBlocks, mats: dict[str, Any], pred: IPMResult,
                         solver: str, *, feas_tol: float, max_rounds: int,
                         max_fraction: float | None, verbose: bool = False,
                         solver_options: dict[str, Any] | None = None) -> Solution | str:
    """Constraint generation from the predictor's ranking; the reason if inconclusive.

    Parameters
    ----------
    rows, mats
        The LP's inequality rows as dense blocks, and its sparse matrices.
    pred
        The dense IPM's outcome (its multipliers and slacks rank the rows).
    solver
        The library solver of the working LPs.
    feas_tol
        Largest violation of a full-grid row (relative to its largest coefficient) accepted.
    max_rounds
        Working LPs solved at most.
    max_fraction
        Give up once the working set holds this fraction of the rows (None: never).
    """
    t0 = time.perf_counter()
    n_eq = 0 if mats["A_eq"] is None else mats["A_eq"].shape[0]
    n_free = mats["c"].shape[0] - n_eq
    factor = 1.5
    working = predicted_rows(rows, pred, n_free, factor=factor)
    compile_s = 0.0
    opts = _working_options(solver, solver_options)
    for rnd in range(1, max_rounds + 1):
        if rnd > 1 and max_fraction is not None and working.size > max_fraction * rows.n_rows:
            return (f"constraint generation stopped at {working.size} of {rows.n_rows} rows "
                    f"after {rnd - 1} rounds")
        sub = dict(mats, A_ub=mats["A_ub"][working], b_ub=mats["b_ub"][working])
        sol = solve_with_library(sub, solver, ridge=0.0, verbose=verbose, solver_options=opts)
        compile_s += sol.compile_seconds
        if (sol.status.startswith(("unbounded", "solver_error"))
                and working.size < rows.n_rows):
            # too few rows to bound the objective: take more of the predictor's ranking
            factor *= 2.0
            working = np.union1d(working, predicted_rows(rows, pred, n_free, factor=factor))
            continue
        if sol.status not in OK_STATUSES or sol.z is None:
            return (f"working LP ({working.size} rows, round {rnd}) {sol.status}, predictor "
                    f"{pred.status}")
        bad, worst = violated_rows(rows, sol.z, working, feas_tol)
        if bad.size == 0 and worst > 10.0 * feas_tol and working.size < rows.n_rows:
            # the solver left its own working rows violated (measured: Clarabel,
            # optimal_inaccurate, on a near-square working set): take more of the ranking
            factor *= 2.0
            working = np.union1d(working, predicted_rows(rows, pred, n_free, factor=factor))
            continue
        if bad.size == 0:
            sol.compile_seconds, sol.solve_seconds = compile_s, time.perf_counter() - t0
            sol.method, sol.rounds, sol.working_rows = "cutting", rnd, int(working.size)
            sol.max_violation = worst
            sol.predictor_iterations = pred.iterations
            sol.predictor_status = pred.status
            return sol
        working = np.union1d(working, bad)
    return f"still violated rows after {max_rounds} rounds"
