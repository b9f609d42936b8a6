"""Solve the navigation program and recover the feedback: :func:`synthesize`.

The sparse LP of :mod:`synthesis.program` is handed to cvxpy once, as ``A @ z <= b`` on one
variable vector. Solvers: ``highs`` (default) and ``clarabel`` for the LP, ``osqp`` for the QP
variant with a small ridge on z. Infeasible / unbounded programs raise :class:`DensnavError`
with the solver status and the constraint group most likely responsible (found by re-solving
with one group dropped at a time); no controller is produced then.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.provenance import provenance
from estimation.dictionaries import Dictionary, make_dictionary
from estimation.operators import GeneratorOperators
from synthesis import cutting
from synthesis.controller import DensityController
from synthesis.cutting import DenseRowBlocks, certify, certify_ray, dense_ipm, violated_rows
from synthesis.lp import LinearProgram
from synthesis.problem import NavigationProblem
from synthesis.program import NavigationProgram, build_program

SOLVERS = ("highs", "clarabel", "osqp")
DEFAULT_DICTIONARY = "legendre:8"
DEFAULT_FLOOR = 1e-3
OK_STATUSES = ("optimal", "optimal_inaccurate")
# "auto" tries the cutting path only above this many inequality nonzeros: below it the full
# solve takes < 0.3 s (legendre:8 on example2-wide: 1.0e5 nonzeros, HiGHS 0.26 s) and the
# predictor's ~0.2 s would not pay back (legendre:13: 5.3e5, full 2.0 s, cutting 0.45 s)
AUTO_CUTTING_NNZ = 200_000
# the dense IPM predictor may spend at most this fraction of the expected full solve
PREDICTOR_BUDGET = 0.5
# relative primal / dual residual and duality gap under which the dense IPM's point is accepted
CERT_TOL = 1e-8
# the constraint-generation loop gives up (full solve instead) once it has spent this multiple
# of the expected full solve or its working set holds this fraction of the rows (measured:
# the concentrated disk-hard program, 8 rounds and 3,444 working rows, 40 s against 5.2 s)
CUTTING_BUDGET = 1.0
CUTTING_MAX_FRACTION = 0.5


@dataclass
class Solution:
    """Raw solver outcome."""

    status: str
    z: np.ndarray | None
    objective: float | None
    compile_seconds: float
    solve_seconds: float
    solver: str
    method: str = "full"
    rounds: int = 1
    working_rows: int | None = None
    max_violation: float | None = None
    predictor_iterations: int | None = None
    predictor_status: str | None = None
    certificate: str | None = None


@dataclass
class SynthesisResult:
    """Outcome of :func:`synthesize` (see the contract)."""

    status: str
    objective_predicted: float
    controller: DensityController
    n_variables: int
    n_constraints: int
    build_seconds: float
    solve_seconds: float
    coefficients: dict[str, np.ndarray]
    program: NavigationProgram
    solver: str
    compile_seconds: float = 0.0
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """JSON-able summary (what ``densnav synthesize --json`` prints)."""
        return {
            "status": self.status,
            "objective_predicted": self.objective_predicted,
            "n_variables": self.n_variables,
            "n_constraints": self.n_constraints,
            "build_seconds": round(self.build_seconds, 4),
            "solve_seconds": round(self.solve_seconds, 4),
            "compile_seconds": round(self.compile_seconds, 4),
            "solver": self.solver,
            "dictionary": self.controller.dictionary.spec,
            "relaxation": self.program.relaxation,
            "notes": self.notes,
        }


def _solve_matrices(mats: dict[str, Any], solver: str, *, ridge: float, verbose: bool,
                    solver_options: dict[str, Any] | None) -> Solution:
    """One cvxpy solve of ``max c.z`` on the given matrices (``A_eq``/``A_ub`` may be None)."""
    import cvxpy as cp

    t0 = time.perf_counter()
    n = mats["c"].shape[0]
    z = cp.Variable(n)
    cons = []
    if mats["A_eq"] is not None and mats["A_eq"].shape[0]:
        cons.append(mats["A_eq"] @ z == mats["b_eq"])
    if mats["A_ub"] is not None and mats["A_ub"].shape[0]:
        cons.append(mats["A_ub"] @ z <= mats["b_ub"])
    c = mats["c"]
    if solver == "osqp":
        scale = max(1.0, float(np.abs(c).max()))
        objective = cp.Minimize(-(c / scale) @ z + ridge * cp.sum_squares(z))
    else:
        objective = cp.Maximize(c @ z)
    prob = cp.Problem(objective, cons)
    name = {"highs": cp.HIGHS, "clarabel": cp.CLARABEL, "osqp": cp.OSQP}[solver]
    opts = dict(solver_options or {})
    if solver == "highs":
        opts.setdefault("highs_options", {"solver": "ipm"})
    if solver == "osqp":
        opts.setdefault("max_iter", 20000)
        opts.setdefault("eps_abs", 1e-6)
        opts.setdefault("eps_rel", 1e-6)
    t1 = time.perf_counter()
    try:
        prob.solve(solver=name, verbose=verbose, **opts)
    except (cp.error.SolverError, ValueError) as exc:
        return Solution(f"solver_error: {exc}".splitlines()[0], None, None, 0.0,
                        time.perf_counter() - t1, solver)
    wall = time.perf_counter() - t1
    stats = prob.solver_stats
    inner = float(stats.solve_time) if stats is not None and stats.solve_time is not None else wall
    status = str(prob.status)
    zval = None if z.value is None else np.asarray(z.value, dtype=float)
    obj = float(c @ zval) if zval is not None else None
    return Solution(status, zval, obj, (t1 - t0) + max(0.0, wall - inner), wall, solver)


def _solve_cutting(lp: LinearProgram, mats: dict[str, Any], solver: str, *,
                   drop: set[str] | None, verbose: bool, solver_options: dict[str, Any] | None,
                   feas_tol: float, max_rounds: int, trust_stalled: bool,
                   accept_ipm: bool = True) -> Solution | str:
    """Predictor + constraint generation (:mod:`synthesis.cutting`); the reason if
    inconclusive."""
    t0 = time.perf_counter()
    if mats["A_ub"] is None or mats["A_ub"].shape[0] == 0:
        return "no inequality rows"
    rows = DenseRowBlocks.from_program(lp, drop)
    A_eq = mats["A_eq"].toarray() if mats["A_eq"] is not None else None
    # the predictor fails fast (stall / divergence within a few iterations, or this budget:
    # a fraction of the expected full solve, ~1.2e-8 s x nonzeros x columns measured with
    # HiGHS ipm on legendre:13, 2 s)
    expected_full = 1.2e-8 * mats["A_ub"].nnz * mats["c"].shape[0]
    pred = dense_ipm(mats["c"], A_eq, mats["b_eq"], rows, budget=PREDICTOR_BUDGET * expected_full)
    cert = None
    if pred.status == "optimal":
        cert = certify(mats, pred.x, pred.lam_ub, pred.y_eq, tol=CERT_TOL)
        if cert.ok and accept_ipm:
            # the dense IPM's own point, optimal for the full LP by its verified certificate
            sol = Solution("optimal", pred.x, float(mats["c"] @ pred.x), 0.0,
                           time.perf_counter() - t0, solver,
                           method=("dense-ipm + crossover (verified)" if pred.pivots
                                   else "dense-ipm (verified)"),
                           rounds=0, working_rows=rows.n_rows, max_violation=cert.primal,
                           predictor_iterations=pred.iterations, predictor_status=pred.status)
            sol.certificate = cert.describe()
            return sol
    if pred.status == "unbounded" and accept_ipm:
        ok, why = certify_ray(mats, pred.ray)
        if ok:  # the full LP is unbounded: an improving ray, verified on its matrices
            sol = Solution("unbounded", None, None, 0.0, time.perf_counter() - t0, solver,
                           method="dense-ipm (verified ray)", rounds=0,
                           predictor_iterations=pred.iterations, predictor_status=pred.status)
            sol.certificate = why
            return sol
    if pred.status in ("numerical", "unbounded") or (pred.status != "optimal"
                                                     and not trust_stalled):
        # measured: a stalled prediction (thin feasible sets: legendre:8, RBFs) ranks the rows
        # poorly and the working LPs grow to 40-100 % of the rows; the full solve is faster
        return f"predictor {pred.status} after {pred.iterations} iterations"
    n_free = mats["c"].shape[0] - (0 if A_eq is None else A_eq.shape[0])
    factor = 1.5
    working = cutting.predicted_rows(rows, pred, n_free, factor=factor)
    compile_s = 0.0
    sub_opts = dict(solver_options or {})
    if solver == "highs":  # small working LPs: dual simplex (exact vertex, no crossover)
        sub_opts["highs_options"] = {"solver": "simplex",
                                     **sub_opts.get("highs_options", {})}
        if sub_opts["highs_options"].get("solver") == "ipm":
            sub_opts["highs_options"]["solver"] = "simplex"
    for rnd in range(1, max_rounds + 1):
        spent = time.perf_counter() - t0
        if rnd > 1 and not trust_stalled and (
                spent > CUTTING_BUDGET * expected_full
                or working.size > CUTTING_MAX_FRACTION * rows.n_rows):
            return (f"constraint generation over budget ({spent:.1f} s, {working.size} of "
                    f"{rows.n_rows} rows after {rnd - 1} rounds)")
        sub = dict(mats, A_ub=mats["A_ub"][working], b_ub=mats["b_ub"][working])
        sol = _solve_matrices(sub, solver, ridge=0.0, verbose=verbose, solver_options=sub_opts)
        compile_s += sol.compile_seconds
        if (sol.status.startswith(("unbounded", "solver_error"))
                and working.size < rows.n_rows):
            # too few rows to bound the objective: take more of the predictor's ranking
            factor *= 2.0
            working = np.union1d(working, cutting.predicted_rows(rows, pred, n_free, factor=factor))
            continue
        if sol.status not in OK_STATUSES or sol.z is None:
            return (f"working LP ({working.size} rows, round {rnd}) {sol.status}, predictor "
                    f"{pred.status}")
        bad, worst = violated_rows(rows, sol.z, working, feas_tol)
        if bad.size == 0 and worst > 10.0 * feas_tol and working.size < rows.n_rows:
            # the solver left its own working rows violated (measured: Clarabel,
            # optimal_inaccurate, on a near-square working set): take more of the ranking
            factor *= 2.0
            working = np.union1d(working, cutting.predicted_rows(rows, pred, n_free, factor=factor))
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


def solve_program(program: NavigationProgram, solver: str = "highs", *, ridge: float = 1e-6,
                  drop: set[str] | None = None, verbose: bool = False,
                  solver_options: dict[str, Any] | None = None, method: str = "auto",
                  feas_tol: float = 1e-7, max_rounds: int = 20) -> Solution:
    """Solve the assembled program with cvxpy (one variable vector, sparse constraints).

    Parameters
    ----------
    method
        ``"auto"`` (default, LP solvers on programs with at least ``AUTO_CUTTING_NNZ``
        inequality nonzeros): the dense interior-point method of :mod:`synthesis.cutting` on
        the full LP; its point is returned when its certificate holds on the full-grid
        matrices (relative primal residual, dual residual and duality gap <= ``CERT_TOL``;
        ``Solution.method`` "dense-ipm (verified)", status "optimal", the residuals in
        ``Solution.certificate``), and an improving recession direction verified the same way
        returns status "unbounded" (method "dense-ipm (verified ray)"); "dense-ipm +
        crossover (verified)" when the IPM's point was pivoted to a vertex first (thin,
        degenerate optima: RBF D = 101). A converged but
        unverified IPM goes on to constraint generation (below); an IPM that stalls fails
        fast (measured: 8-10 iterations, ~3 % of the full solve on thin feasible sets) and
        the full solve answers. ``"cutting"``: constraint generation always (the IPM only
        predicts the active grid rows, the solver solves the LP on those rows, and every
        full-grid row violated by more than ``feas_tol`` is added until none is; the result
        is optimal for the full-grid LP). ``"full"``: one solve with every row (osqp's QP
        always). Inconclusive fast paths fall back to the full solve, so statuses and
        infeasibility hints are the solver's; ``Solution.method`` says which path answered.
        The fast paths run on the LP with its defined blocks substituted away
        (:meth:`~synthesis.program.LinearProgram.without_definitions`: Clarabel's split
        control bounds), the full solve on the LP as built; z is always the built LP's.
    feas_tol
        Largest violation of a full-grid row (relative to its largest coefficient) accepted at
        the returned point on the cutting path.
    """
    solver = solver.lower()
    if solver not in SOLVERS:
        raise DensnavError(f"solver {solver!r} is not one of {list(SOLVERS)}")
    if method not in ("auto", "cutting", "full"):
        raise DensnavError(f"method must be 'auto', 'cutting' or 'full', got {method!r}")
    if method == "auto" and solver == "osqp":
        method = "full"
    t0 = time.perf_counter()
    # the fast paths work on the LP with its defined blocks substituted away (the split
    # control bounds Clarabel factors faster are the same rows on fewer variables there);
    # the solver's full solve on the LP as built
    lp_fast, lift = program.lp.without_definitions() if method != "full" else (program.lp, None)
    fast = lp_fast.matrices(drop)
    build = time.perf_counter() - t0
    if method == "auto" and (fast["A_ub"] is None or fast["A_ub"].nnz < AUTO_CUTTING_NNZ):
        method = "full"
    if method in ("auto", "cutting") and solver != "osqp":
        sol = _solve_cutting(lp_fast, fast, solver, drop=drop, verbose=verbose,
                             solver_options=solver_options, feas_tol=feas_tol,
                             max_rounds=max_rounds, trust_stalled=method == "cutting",
                             accept_ipm=method == "auto")
        if isinstance(sol, Solution):
            sol.compile_seconds += build
            if sol.z is not None:  # same objective value: the definitions are exact
                sol.z = lift(sol.z)
            return sol
        reason = sol
        fallback = time.perf_counter() - t0 - build
    else:
        fallback, reason = 0.0, ""
    t1 = time.perf_counter()
    mats = fast if lp_fast is program.lp else program.lp.matrices(drop)
    build += time.perf_counter() - t1
    sol = _solve_matrices(mats, solver, ridge=ridge, verbose=verbose,
                          solver_options=solver_options)
    sol.compile_seconds += build
    sol.solve_seconds += fallback
    sol.method = "full" if method == "full" else f"full (cutting path inconclusive: {reason})"
    return sol


def diagnose(program: NavigationProgram, solver: str, status: str) -> str:
    """Name the constraint group most likely responsible for an infeasible/unbounded program."""
    prob = program.problem
    if status.startswith("unbounded"):
        return ("the objective is unbounded: the dictionary cannot pin the density's mass "
                "(include the constant function, or use an orthonormalised dictionary), or "
                "the grid is too coarse for its degree and rho can oscillate between grid "
                "points (measured: legendre:27 on the default 49 x 49 grid; a finer grid may help)")
    for reg in prob.unsafe:
        inside = reg.quadrature(prob.box)
        mass_in = float(inside.integrate(prob.initial.pdf(inside.points))) if inside.points.size \
            else 0.0
        if reg.gamma == 0 and mass_in > 1e-9 * max(prob.initial.mass, 1e-300):
            return (f"unsafe region {reg.name!r} has gamma = 0 but delta_0 puts mass "
                    f"{mass_in:.3g} inside it (hard safety is impossible)")
    names: list[str] = []
    for g in program.lp.groups:
        base = g.name.split(" u")[0] if g.name.startswith("control bound") else g.name
        key = "control bound" if base.startswith("control bound") else base
        if key.startswith("safety") or key.startswith("no outflow") or key == "control bound":
            if key not in names:
                names.append(key)
    names.sort(key=lambda k: (not k.startswith("safety"), k.startswith("control bound")))
    for key in names:
        drop = {g.name for g in program.lp.groups if g.name.startswith(key)}
        sol = solve_program(program, solver, drop=drop)
        if sol.status in OK_STATUSES:
            hint = next(g.hint for g in program.lp.groups if g.name.startswith(key))
            return f"the constraint '{key}' ({hint}) makes it infeasible"
    return ("the weak-form equalities themselves (the dictionary cannot represent a nonnegative "
            "density for this delta_0; try a richer dictionary or finer quadrature)")


_diagnose = diagnose


def synthesize(
    problem: NavigationProblem,
    operators: GeneratorOperators,
    dictionary: Dictionary | str | dict | None = None,
    solver: str | None = None,
    *,
    floor: float | None = None,
    ridge: float | None = None,
    orthonormalize: bool | None = None,
    grid: int | None = None,
    boundary: int | None = None,
    quadrature_nodes: int | None = None,
    certificate: bool | None = None,
    boundary_constraint: bool = True,
    split_bounds: bool | None = None,
    boundary_flux: str | None = None,
    solver_options: dict[str, Any] | None = None,
    verbose: bool = False,
    diagnose: bool = True,
    method: str = "auto",
) -> SynthesisResult:
    """Build and solve the navigation program, and recover the feedback.

    Parameters
    ----------
    problem
        The navigation problem.
    operators
        Weak-form generator source (analytic or estimated).
    dictionary
        Dictionary object or spec (default: the problem's ``[synthesis] dictionary``, else
        ``legendre:8``). Non-orthogonal specs (monomial, rbf) are orthonormalised
        (``ortho:``) unless ``orthonormalize=False``.
    solver
        ``"highs"`` (default), ``"clarabel"`` or ``"osqp"`` (QP with ridge).
    floor
        Relative floor on rho for the recovery: floor = floor x max rho on the grid
        (default 1e-3).
    grid, boundary, quadrature_nodes, certificate, boundary_constraint, split_bounds,
    boundary_flux
        Passed to :func:`synthesis.program.build_program` (``split_bounds`` defaults to True
        for Clarabel, which factors the split form ~5x faster, False otherwise).
    method
        Solve path, passed to :func:`solve_program` (``"auto"``: the exact constraint-generation
        fast path when it applies, else one full solve).
    diagnose
        On an infeasible/unbounded program, search for the culprit constraint group (re-solves
        once per group; default True). False raises at once with the status only.

    Returns
    -------
    SynthesisResult

    Raises
    ------
    DensnavError
        If the program is infeasible or unbounded (status and likely culprit in the message)
        or the solver fails.
    """
    cfg = problem.synthesis
    solver = (solver or cfg.get("solver") or "highs").lower()
    if solver not in SOLVERS:
        raise DensnavError(f"solver {solver!r} is not one of {list(SOLVERS)}")
    dictionary = dictionary if dictionary is not None else cfg.get("dictionary", DEFAULT_DICTIONARY)
    orthonormalize = cfg.get("orthonormalize", True) if orthonormalize is None else orthonormalize
    if isinstance(dictionary, (str, dict)):
        spec = dictionary
        if isinstance(spec, str) and orthonormalize and not spec.startswith(("legendre", "ortho:")):
            spec = "ortho:" + spec
        dictionary = make_dictionary(spec, problem.box)
    rel_floor = float(floor if floor is not None else cfg.get("floor", DEFAULT_FLOOR))
    ridge = float(ridge if ridge is not None else cfg.get("ridge", 1e-6))
    program = build_program(problem, operators, dictionary, grid=grid, boundary=boundary,
                            quadrature_nodes=quadrature_nodes or cfg.get("quadrature_nodes"),
                            certificate=certificate, boundary_constraint=boundary_constraint,
                            split_bounds=(solver == "clarabel") if split_bounds is None
                            else split_bounds,
                            boundary_flux=boundary_flux or cfg.get("boundary_flux", "outflow"))
    sol = solve_program(program, solver, ridge=ridge, verbose=verbose,
                        solver_options=solver_options, method=method)
    if sol.status not in OK_STATUSES or sol.z is None:
        if not sol.status.startswith(("infeasible", "unbounded")):
            culprit = "solver failure"
        elif diagnose:
            culprit = _diagnose(program, solver, sol.status)
        else:
            culprit = "not diagnosed (diagnose=False)"
        raise DensnavError(f"synthesis of {problem.name!r} with {dictionary.spec} / {solver}: "
                           f"status {sol.status}; likely cause: {culprit}")
    rho, bar = program.controller_coefficients(sol.z)
    Phi = dictionary.eval(program.grid)
    rho_grid = Phi @ rho
    top = float(np.max(rho_grid))
    if not top > 0:
        raise DensnavError(f"synthesis of {problem.name!r}: the recovered density is not positive "
                           "anywhere on the grid")
    notes = list(program.notes)
    if sol.status != "optimal":
        notes.append(f"solver status {sol.status}")
    info = {
        "status": sol.status, "solver": solver, "relaxation": program.relaxation,
        "notes": notes, "grid_points": int(program.grid.shape[0]),
        "min_rho_over_max_on_grid": float(np.min(rho_grid) / top),
        "operators": getattr(operators, "name", type(operators).__name__),
        "densities": [b.name for b in program.densities],
        "solve_method": sol.method, "solve_rounds": sol.rounds,
        "working_rows": sol.working_rows, "solve_certificate": sol.certificate,
    }
    settings = {"solver": solver, "dictionary": dictionary.spec, "floor_relative": rel_floor,
                "grid": int(program.grid.shape[0]), "ridge": ridge if solver == "osqp" else None,
                "operators": info["operators"]}
    controller = DensityController(
        dictionary, rho, bar, rel_floor * top, problem.u_max_vector(program.n_inputs),
        problem=problem.to_dict(), objective_predicted=sol.objective,
        provenance=provenance(**settings), info=info)
    return SynthesisResult(
        status=sol.status, objective_predicted=float(sol.objective), controller=controller,
        n_variables=program.lp.n_variables, n_constraints=program.lp.n_constraints,
        build_seconds=program.build_seconds, solve_seconds=sol.solve_seconds,
        coefficients=program.coefficient_arrays(sol.z), program=program, solver=solver,
        compile_seconds=sol.compile_seconds, notes=notes)
