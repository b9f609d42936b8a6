"""The paper's program (method ``paper``): build it, solve it and recover the feedback.

``synthesize_paper(problem, operators, dictionary=None, solver="highs", **options)`` builds the
weak-form program of Theorem 1 (:func:`synthesis.program.build_program`), solves it
(:func:`synthesis.solve.solve`) and returns a :class:`SynthesisResult` whose ``controller`` is a
:class:`~synthesis.controller.DensityController`. Infeasible / unbounded programs raise
:class:`DensnavError` with the solver status and the constraint group most likely responsible
(:func:`diagnose`, re-solving with one group dropped at a time); no controller is produced then.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.provenance import provenance
from estimation.dictionaries import Dictionary, make_dictionary
from estimation.operators import GeneratorOperators
from synthesis.controller import DensityController
from synthesis.lp import OK_STATUSES
from synthesis.lp_solvers import LIBRARY_SOLVERS
from synthesis.problem import NavigationProblem
from synthesis.program import NavigationProgram, build_program
from synthesis.solve import solve

SOLVERS = LIBRARY_SOLVERS
DEFAULT_DICTIONARY = "legendre:8"
DEFAULT_FLOOR = 1e-3

__all__ = ["DEFAULT_DICTIONARY", "SOLVERS", "SynthesisResult", "diagnose", "synthesize_paper"]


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
        sol = solve(program.lp, solver=solver, drop=drop)
        if sol.status in OK_STATUSES:
            hint = next(g.hint for g in program.lp.groups if g.name.startswith(key))
            return f"the constraint '{key}' ({hint}) makes it infeasible"
    return ("the weak-form equalities themselves (the dictionary cannot represent a nonnegative "
            "density for this delta_0; try a richer dictionary or finer quadrature)")


_diagnose = diagnose


def synthesize_paper(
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
    solve_path: str = "auto",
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
    solve_path
        Solve path, passed to :func:`synthesis.solve.solve` (``"auto"``: the dense path where
        it applies, else one full solve).
    diagnose
        On an infeasible/unbounded program, search for the culprit constraint group (re-solves
        once per group; default True). False raises at once with the status and the command
        that runs the search.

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
    for k, term in enumerate(problem.terms):
        if not getattr(term.weight, "stationary", True):
            raise DensnavError(f"{problem.source}: objective[{k}] has a "
                               f"{term.weight.spec.get('kind')} weight; the paper program "
                               "needs linear-ODE weights (use method 'clock')")
    for region in problem.unsafe:
        if getattr(region, "moving", False):
            raise DensnavError(f"{problem.source}: unsafe set {region.name!r} moves; the paper "
                               "program needs fixed sets (use method 'clock')")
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
    sol = solve(program.lp, solve_path, solver=solver, ridge=ridge, verbose=verbose,
                solver_options=solver_options)
    if sol.status not in OK_STATUSES or sol.z is None:
        if not sol.status.startswith(("infeasible", "unbounded")):
            culprit = "solver failure"
        elif diagnose:
            culprit = _diagnose(program, solver, sol.status)
        else:
            culprit = None
        cause = (f"likely cause: {culprit}" if culprit else
                 "the constraint responsible was not searched for (the search re-solves the "
                 "program once per constraint group); `densnav synthesize --method paper` on "
                 "this problem and model names it")
        raise DensnavError(f"synthesis of {problem.name!r} with {dictionary.spec} / {solver}: "
                           f"status {sol.status}; {cause}")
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
