"""The library solvers on the LP's flat matrices: HiGHS and Clarabel directly, OSQP via cvxpy.

An LP that is already ``A_eq z = b_eq, A_ub z <= b_ub`` goes to HiGHS (``highspy``) or
Clarabel as it is: cvxpy would only pass those rows through, at a compile cost. cvxpy stays
the modelling layer where it models: the QP variant with a ridge on z, solved by OSQP
(``docs/solvers.md``). Statuses are cvxpy's vocabulary ("optimal", "optimal_inaccurate",
"infeasible", "unbounded", "infeasible_or_unbounded", "user_limit", "solver_error: ...").
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from synthesis.lp import Solution

LIBRARY_SOLVERS = ("highs", "clarabel", "osqp")

_HIGHS_STATUS = {
    "kOptimal": "optimal",
    "kInfeasible": "infeasible",
    "kUnboundedOrInfeasible": "infeasible_or_unbounded",
    "kUnbounded": "unbounded",
    "kObjectiveBound": "user_limit",
    "kObjectiveTarget": "user_limit",
    "kTimeLimit": "user_limit",
    "kIterationLimit": "user_limit",
    "kSolutionLimit": "user_limit",
}
_CLARABEL_STATUS = {
    "Solved": "optimal",
    "AlmostSolved": "optimal_inaccurate",
    "PrimalInfeasible": "infeasible",
    "AlmostPrimalInfeasible": "infeasible_inaccurate",
    "DualInfeasible": "unbounded",
    "AlmostDualInfeasible": "unbounded_inaccurate",
    "MaxIterations": "user_limit",
    "MaxTime": "user_limit",
}

__all__ = ["LIBRARY_SOLVERS", "solve_with_library"]


def _stacked(mats: dict[str, Any]) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray, int]:
    """``[A_eq; A_ub]`` (CSR), ``[b_eq; b_ub]``, ``[b_eq; -inf]`` and the number of equalities."""
    n = mats["c"].shape[0]
    parts, upper, lower = [], [], []
    n_eq = 0
    for key, eq in (("eq", True), ("ub", False)):
        A, b = mats[f"A_{key}"], mats[f"b_{key}"]
        if A is None or not A.shape[0]:
            continue
        parts.append(sp.csr_matrix(A))
        upper.append(np.asarray(b, dtype=float))
        lower.append(np.asarray(b, dtype=float) if eq else np.full(A.shape[0], -np.inf))
        n_eq += A.shape[0] if eq else 0
    if not parts:
        return sp.csr_matrix((0, n)), np.zeros(0), np.zeros(0), 0
    return sp.vstack(parts, format="csr"), np.concatenate(upper), np.concatenate(lower), n_eq


@contextlib.contextmanager
def _stdout_silenced():
    """Silence C-level writes to stdout (the HiGHS banner on the first construction)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def quiet_highs() -> Any:
    """A HiGHS instance that prints nothing (not its banner either: every solver's console
    output is off unless asked for, so ``--json`` output stays one JSON document)."""
    import highspy

    with _stdout_silenced():
        h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    return h


def _highs(mats: dict[str, Any], verbose: bool, options: dict[str, Any]) -> tuple[str, Any]:
    """HiGHS on ``min -c.z s.t. lower <= A z <= upper`` (default solver ``ipm``)."""
    import highspy

    A, upper, lower, _ = _stacked(mats)
    A = A.tocsc()
    solver = quiet_highs()
    inf = solver.inf
    model = highspy.HighsModel()
    lp = model.lp_
    lp.num_col_, lp.num_row_ = A.shape[1], A.shape[0]
    lp.offset_ = 0
    lp.col_cost_ = -np.asarray(mats["c"], dtype=float)
    lp.col_lower_ = np.full(A.shape[1], -inf)
    lp.col_upper_ = np.full(A.shape[1], inf)
    lp.row_lower_ = np.where(np.isfinite(lower), lower, -inf)
    lp.row_upper_ = upper
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.start_ = A.indptr
    lp.a_matrix_.index_ = A.indices
    lp.a_matrix_.value_ = A.data
    opts = {"solver": "ipm", **dict(options.get("highs_options", {})),
            **{k: v for k, v in options.items() if k != "highs_options"}}
    solver.setOptionValue("output_flag", bool(verbose))
    solver.setOptionValue("log_to_console", bool(verbose))
    for name, value in opts.items():
        if solver.setOptionValue(name, value) == highspy.HighsStatus.kError:
            return f"solver_error: HiGHS rejects option {name} = {value!r}", None
    solver.passModel(model)
    solver.run()
    status = _HIGHS_STATUS.get(solver.getModelStatus().name, "solver_error: HiGHS "
                               + solver.getModelStatus().name)
    z = np.asarray(solver.getSolution().col_value, dtype=float) if status == "optimal" else None
    return status, z


def _clarabel(mats: dict[str, Any], verbose: bool, options: dict[str, Any]) -> tuple[str, Any]:
    """Clarabel on ``min -c.z s.t. A_eq z + s = b_eq (s = 0), A_ub z + s = b_ub (s >= 0)``."""
    import clarabel

    A, upper, _, n_eq = _stacked(mats)
    n = mats["c"].shape[0]
    cones = [clarabel.ZeroConeT(n_eq)] if n_eq else []
    if A.shape[0] > n_eq:
        cones.append(clarabel.NonnegativeConeT(A.shape[0] - n_eq))
    settings = clarabel.DefaultSettings()
    settings.verbose = bool(verbose)
    for name, value in options.items():
        setattr(settings, name, value)
    solver = clarabel.DefaultSolver(sp.csc_matrix((n, n)), -np.asarray(mats["c"], dtype=float),
                                    A.tocsc(), upper, cones, settings)
    result = solver.solve()
    name = str(result.status)
    status = _CLARABEL_STATUS.get(name, f"solver_error: Clarabel {name}")
    z = np.asarray(result.x, dtype=float) if status.startswith("optimal") else None
    return status, z


def _osqp(mats: dict[str, Any], ridge: float, verbose: bool, options: dict[str, Any]
          ) -> tuple[str, Any]:
    """The QP variant ``min -c.z / max|c| + ridge |z|^2`` modelled in cvxpy, solved by OSQP."""
    import cvxpy as cp

    n = mats["c"].shape[0]
    z = cp.Variable(n)
    cons = []
    if mats["A_eq"] is not None and mats["A_eq"].shape[0]:
        cons.append(mats["A_eq"] @ z == mats["b_eq"])
    if mats["A_ub"] is not None and mats["A_ub"].shape[0]:
        cons.append(mats["A_ub"] @ z <= mats["b_ub"])
    c = mats["c"]
    scale = max(1.0, float(np.abs(c).max()))
    prob = cp.Problem(cp.Minimize(-(c / scale) @ z + ridge * cp.sum_squares(z)), cons)
    opts = {"max_iter": 20000, "eps_abs": 1e-6, "eps_rel": 1e-6, **options}
    try:
        prob.solve(solver=cp.OSQP, verbose=verbose, **opts)
    except cp.error.SolverError as exc:
        return f"solver_error: {exc}".splitlines()[0], None
    return str(prob.status), None if z.value is None else np.asarray(z.value, dtype=float)


def solve_with_library(mats: dict[str, Any], solver: str, *, ridge: float = 1e-6,
                       verbose: bool = False, solver_options: dict[str, Any] | None = None
                       ) -> Solution:
    """One library solve of ``max c.z`` on the matrices of
    :meth:`~synthesis.lp.LinearProgram.matrices` (``A_eq`` / ``A_ub`` may be None).

    Parameters
    ----------
    mats
        ``c, A_eq, b_eq, A_ub, b_ub``.
    solver
        ``"highs"`` (interior point unless ``solver_options["highs_options"]`` says
        otherwise), ``"clarabel"`` or ``"osqp"`` (the ridge QP).
    ridge
        The QP's ridge (osqp only).
    solver_options
        Passed to the solver (HiGHS options, Clarabel settings, OSQP / cvxpy options).
    """
    t0 = time.perf_counter()
    options = dict(solver_options or {})
    try:
        if solver == "highs":
            status, z = _highs(mats, verbose, options)
        elif solver == "clarabel":
            status, z = _clarabel(mats, verbose, options)
        else:
            status, z = _osqp(mats, ridge, verbose, options)
    except (ValueError, TypeError, AttributeError, RuntimeError) as exc:
        return Solution(f"solver_error: {exc}".splitlines()[0], None, None, 0.0,
                        time.perf_counter() - t0, solver)
    obj = float(mats["c"] @ z) if z is not None else None
    return Solution(status, z, obj, 0.0, time.perf_counter() - t0, solver)
