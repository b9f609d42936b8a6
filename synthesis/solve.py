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
from synthesis.controller import DensityController
from synthesis.problem import NavigationProblem
from synthesis.program import NavigationProgram, build_program

SOLVERS = ("highs", "clarabel", "osqp")
DEFAULT_DICTIONARY = "legendre:8"
DEFAULT_FLOOR = 1e-3
OK_STATUSES = ("optimal", "optimal_inaccurate")


@dataclass
class Solution:
    """Raw solver outcome."""

    status: str
    z: np.ndarray | None
    objective: float | None
    compile_seconds: float
    solve_seconds: float
    solver: str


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


def solve_program(program: NavigationProgram, solver: str = "highs", *, ridge: float = 1e-6,
                  drop: set[str] | None = None, verbose: bool = False,
                  solver_options: dict[str, Any] | None = None) -> Solution:
    """Solve the assembled program with cvxpy (one variable vector, sparse constraints)."""
    import cvxpy as cp

    solver = solver.lower()
    if solver not in SOLVERS:
        raise DensnavError(f"solver {solver!r} is not one of {list(SOLVERS)}")
    t0 = time.perf_counter()
    mats = program.lp.matrices(drop)
    z = cp.Variable(program.lp.n_variables)
    cons = []
    if mats["A_eq"] is not None:
        cons.append(mats["A_eq"] @ z == mats["b_eq"])
    if mats["A_ub"] is not None:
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


def diagnose(program: NavigationProgram, solver: str, status: str) -> str:
    """Name the constraint group most likely responsible for an infeasible/unbounded program."""
    prob = program.problem
    if status.startswith("unbounded"):
        return ("the objective is unbounded: the dictionary cannot pin the density's mass "
                "(include the constant function, or use an orthonormalised dictionary)")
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
                        solver_options=solver_options)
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
