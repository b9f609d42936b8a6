"""Quantitative stabilisation: make the recovered feedback converge, at a measured objective cost.

The discounted program alone parks the mass at the objective's peak (0 % converge,
``docs/stabilization.md``): the supremum over stabilising feedbacks is the parking value and is
not attained.
This module asks for convergence quantitatively. Mechanism (a), ``kind = "absorbing"``:

* an **absorbing neighbourhood** ``N = {|x - x_e| < radius}`` of the equilibrium with a local
  stabiliser ``u = sat(-gain (x - x_e))`` inside it. The density rho becomes the discounted
  occupancy *outside* N: its weak form is tested over ``Omega = X minus N`` with the boundary
  term of the mass flowing into N,

      int_Omega psi_i (A - lambda) rho
          = W_Omega c - sum_l a_l psi_i(s_l) phi(s_l) - lambda M_Omega c = -int_Omega psi_i delta_0,
      phi = (rho f_0 + sum_j rho_bar_j f_j) . nu >= 0        (nu points into N; no mass leaves N)

  and the objective is ``int_Omega b rho + sum_l a_l V(s_l) phi(s_l)`` where V is the exact
  discounted value of the local closed loop entered at s (linear in the occupancy);
* optionally the **Rantzer-type multiplier** (density ``rho / |x - x_e|^alpha``): pointwise on
  the grid outside N, ``div(rho F) - alpha (x - x_e).(rho F) / |x - x_e|^2 >= eps rho``
  (linear in rho, rho_bar; it forbids attractors outside N and, through eps, sets how long
  the mass may linger at the objective's peak);
* optionally a **time budget** ``int_Omega rho <= budget * mass`` (the expected discounted time
  to reach N, ``E[(1 - e^{-lambda tau}) / lambda]``, linear in the occupancy).

The program is synth's :func:`synthesis.program.build_program` with its weak-form row group
replaced by the one over Omega, plus the rows above. Mechanism (b), ``kind = "alternating"``
(the paper's Example 2 route: u parameterised directly), lives in :mod:`synthesis.alternating`.
:func:`stabilize` dispatches on the problem's ``[stabilization]`` table.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.provenance import provenance
from estimation.dictionaries import Dictionary, make_dictionary
from estimation.operators import GeneratorOperators
from estimation.quadrature import Quadrature, gram_matrix
from synthesis.absorbing import (
    AbsorbingSet,
    StabilizationResult,
    StabilizedController,
    check_velocity_model,
    continuation_value,
    model_divergence,
    model_fields,
)
from synthesis.alternating import ALTERNATING_KEYS, synthesize_alternating
from synthesis.concentration import fold_orthonormal
from synthesis.lp import OK_STATUSES
from synthesis.problem import NavigationProblem
from synthesis.program import NavigationProgram, build_program
from synthesis.solve import solve

KINDS = ("none", "absorbing", "alternating")
DEFAULT_DICTIONARY = "ortho:rbf:grid=10,width=0.25"
ABSORBING_KEYS = ("kind", "radius", "gain", "multiplier", "alpha", "budget", "circle_points",
                  "disk_nodes", "floor")

__all__ = ["KINDS", "check_stabilization_table", "stabilize", "synthesize_absorbing"]


# ----------------------------------------------------------------------------- mechanism (a)
def _single_rate(prog: NavigationProgram) -> tuple[str, float]:
    dens = [b for b in prog.densities if b.role == "objective"]
    if len(dens) != 1 or any(b.role == "chain" for b in prog.densities):
        raise DensnavError(
            f"stabilization (absorbing): problem {prog.problem.name!r} needs K = 1 objective "
            "terms sharing one exponential rate (got "
            f"{[t.weight.to_dict() for t in prog.problem.terms]})")
    return dens[0].name, float(dens[0].rate)


def synthesize_absorbing(
    problem: NavigationProblem,
    operators: GeneratorOperators,
    dictionary: Dictionary | str,
    *,
    radius: float = 0.3,
    gain: float = 2.0,
    multiplier: float | None = 0.01,
    alpha: float = 4.0,
    budget: float | None = None,
    circle_points: int = 128,
    disk_nodes: int = 32,
    floor: float = 1e-6,
    solver: str = "highs",
    **program_options: Any,
) -> StabilizationResult:
    """Mechanism (a): absorbing neighbourhood, Rantzer multiplier, optional time budget.

    Parameters
    ----------
    problem, operators, dictionary
        As for :func:`synthesis.synthesize` (operators must carry ``fields``).
    radius, gain
        The absorbing ball around the equilibrium and the local stabiliser's gain.
    multiplier
        eps of the multiplier condition (None: off). The knob between lingering at the
        objective's peak (small eps) and converging fast (large eps).
    alpha
        Exponent of the multiplier density ``rho / |x - x_e|^alpha``.
    budget
        Bound on the expected discounted time outside N per unit mass (None: off).
    circle_points, disk_nodes
        Discretisation of the boundary of N and of the disk quadrature.
    floor
        Floor on rho in the recovered feedback, relative to max rho on the grid (small: the
        occupancy is sharply peaked, a floor of 1e-3 x max stalls trajectories in transit).
    solver
        As for :func:`synthesis.solve.solve` (highs, clarabel).
    program_options
        Passed to :func:`synthesis.program.build_program` (grid, quadrature_nodes, ...).
    """
    t0 = time.perf_counter()
    if isinstance(dictionary, str):
        dictionary = make_dictionary(dictionary, problem.box)
    if problem.n_dims != 2:
        raise DensnavError(f"stabilization (absorbing): needs a 2-D state, problem "
                           f"{problem.name!r} has {problem.n_dims}")
    if radius <= 0 or gain <= 0:
        raise DensnavError(f"stabilization (absorbing): radius ({radius}) and gain ({gain}) "
                           "must be > 0")
    check_velocity_model(operators, problem)
    prog = build_program(problem, operators, dictionary,
                         certificate=False, **program_options)
    rho_name, rate = _single_rate(prog)
    nset = AbsorbingSet(np.asarray(problem.equilibrium, float), float(radius), float(gain),
                        prog.u_max)
    qN, qO, PO, S, a, flux_rows = _weak_form_outside(prog, operators, nset, rho_name, rate,
                                                     disk_nodes, circle_points)
    const = _objective_with_continuation(prog, operators, nset, rho_name, rate, qN, S, a,
                                         flux_rows)
    notes = [f"absorbing set |x - x_e| < {radius:g}, local u = -{gain:g} (x - x_e); "
             f"objective constant from delta_0 inside N = {const:.4g}"]
    if multiplier is not None:
        notes.append(_multiplier_rows(prog, operators, nset, rho_name, float(multiplier), alpha))
    if budget is not None:
        ones = qO.integrate(PO)
        prog.lp.add_rows("ub", "time budget", {rho_name: ones[None, :]},
                         [float(budget) * problem.initial.mass],
                         hint=f"time budget {budget:g} too small to reach N")
    build = time.perf_counter() - t0
    drop = {f"weak form {rho_name}"}
    sol = solve(prog.lp, solver=solver, drop=drop)
    if sol.status not in OK_STATUSES or sol.z is None:
        raise DensnavError(f"stabilization (absorbing) of {problem.name!r} with "
                           f"{dictionary.spec} / {solver}: status {sol.status}; likely cause: the "
                           "multiplier eps or the time budget is too demanding")
    opt = float(sol.objective)
    coef = prog.coefficient_arrays(sol.z)
    rho = coef[rho_name]
    bar = np.stack([coef[f"{rho_name}.bar{j}"] for j in range(prog.n_inputs)])
    top = float(np.max(dictionary.eval(prog.grid) @ rho))
    cdict, rho_b = fold_orthonormal(dictionary, rho)
    _, bar_b = fold_orthonormal(dictionary, bar)
    ctrl = StabilizedController(cdict, rho_b, bar_b, prog.u_max, floor * top, nset,
                                opt + const, problem.to_dict())
    mats = prog.lp.matrices(drop=drop)
    n_con = sum(v.shape[0] for k, v in mats.items() if k.startswith("A_") and v is not None)
    settings = {"kind": "absorbing", "radius": radius, "gain": gain, "multiplier": multiplier,
                "alpha": alpha, "budget": budget, "circle_points": circle_points,
                "disk_nodes": disk_nodes, "floor": floor, "dictionary": dictionary.spec,
                **{k: v for k, v in program_options.items() if np.isscalar(v)}}
    return StabilizationResult(sol.status, opt + const, ctrl, prog.lp.n_variables, n_con, build,
                               sol.solve_seconds, coef, provenance(**settings),
                               prog.notes + notes)


def _weak_form_outside(prog: NavigationProgram, operators: GeneratorOperators,
                       nset: AbsorbingSet, rho_name: str, rate: float, disk_nodes: int,
                       circle_points: int) -> tuple:
    """The weak form over Omega = X minus N (box rule plus the disk rule with negative
    weights) with the flux into N, and ``phi >= 0`` (no mass leaves N). Returns the disk and
    Omega rules, Psi on Omega's nodes, the circle's points and arc weights, and the flux rows
    phi(s_l) per block."""
    problem, dictionary, lp, m = prog.problem, prog.dictionary, prog.lp, prog.n_inputs
    qN = nset.quadrature(disk_nodes)
    qO = Quadrature(np.concatenate([prog.quad.points, qN.points]),
                    np.concatenate([prog.quad.weights, -qN.weights]))
    W = np.asarray(operators.weak_form(dictionary, qO))
    M = gram_matrix(dictionary.eval, qO)
    PO = dictionary.eval(qO.points)
    d = qO.integrate(PO * problem.initial.pdf(qO.points)[:, None])
    S, a, nu = nset.circle(circle_points)
    PS = dictionary.eval(S)
    fn = np.einsum("ljn,ln->lj", model_fields(operators, S), nu)  # (L, m+1)
    flux_rows = {rho_name: PS * fn[:, :1]}
    for j in range(m):
        flux_rows[f"{rho_name}.bar{j}"] = PS * fn[:, j + 1: j + 2]
    weak = {rho_name: W[0] - rate * M - PS.T @ (a[:, None] * flux_rows[rho_name])}
    for j in range(m):
        key = f"{rho_name}.bar{j}"
        weak[key] = W[j + 1] - PS.T @ (a[:, None] * flux_rows[key])
    lp.add_rows("eq", "weak form outside N", weak, -d,
                hint="(A - lambda) rho = -delta_0 on X minus N, with the flux into N")
    lp.add_rows("ub", "inflow into N", {k: -v for k, v in flux_rows.items()},
                np.zeros(S.shape[0]), hint="no mass leaves the absorbing set")
    return qN, qO, PO, S, a, flux_rows


def _objective_with_continuation(prog: NavigationProgram, operators: GeneratorOperators,
                                 nset: AbsorbingSet, rho_name: str, rate: float,
                                 qN: Quadrature, S: np.ndarray, a: np.ndarray,
                                 flux_rows: dict[str, np.ndarray]) -> float:
    """Objective ``int_Omega b rho + sum_l a_l V(s_l) phi_l`` (V the local loop's value);
    returns the constant of the delta_0 mass that starts inside N."""
    problem, dictionary, lp = prog.problem, prog.dictionary, prog.lp
    w0 = float(problem.terms[0].weight.derivatives_at_zero()[0])
    for term in problem.terms:
        if abs(float(term.weight.derivatives_at_zero()[0]) - w0) > 1e-12:
            raise DensnavError("stabilization (absorbing): objective terms need equal weights")
    bN = np.sum([t.basis(qN.points) for t in problem.terms], axis=0)
    lp.set_objective(rho_name, -w0 * qN.integrate(dictionary.eval(qN.points) * bN[:, None]))
    V = continuation_value(problem, operators, nset, S, rate, w0)
    for k, v in flux_rows.items():
        lp.set_objective(k, (a * V) @ v)
    VN = continuation_value(problem, operators, nset, qN.points, rate, w0)
    return float(qN.integrate(problem.initial.pdf(qN.points) * VN))


def _multiplier_rows(prog: NavigationProgram, operators: GeneratorOperators,
                     nset: AbsorbingSet, rho_name: str, eps: float, alpha: float) -> str:
    """Rantzer's condition ``div(rho F) - alpha (x - x_e).(rho F) / |x - x_e|^2 >= eps rho``
    on the grid outside N; returns the note."""
    dictionary, m = prog.dictionary, prog.n_inputs
    G = prog.grid[~nset.contains(prog.grid)]
    y = G - nset.center
    r2 = np.einsum("ij,ij->i", y, y)
    PG, GG, FG = dictionary.eval(G), dictionary.grad(G), model_fields(operators, G)
    divF = model_divergence(operators, G)
    rows = {}
    for j in range(m + 1):
        key = rho_name if j == 0 else f"{rho_name}.bar{j - 1}"
        div_part = np.einsum("gdn,gn->gd", GG, FG[:, j, :]) + PG * divF[:, j:j + 1]
        radial = np.einsum("gn,gn->g", y, FG[:, j, :]) / r2
        blockrow = div_part - alpha * radial[:, None] * PG
        if j == 0:
            blockrow = blockrow - eps * PG
        rows[key] = -blockrow
    prog.lp.add_rows("ub", "multiplier", rows, np.zeros(G.shape[0]),
                     hint=f"Rantzer multiplier eps = {eps:g} too large for the problem")
    return (f"Rantzer multiplier rho/|x - x_e|^{alpha:g} with eps = {eps:g} on "
            f"{G.shape[0]} grid points outside N")


# ----------------------------------------------------------------------------- dispatch
def stabilize(problem: NavigationProblem, operators: GeneratorOperators,
              dictionary: Dictionary | str | None = None, **overrides: Any
              ) -> StabilizationResult:
    """Synthesize with the mechanism named by the problem's ``[stabilization]`` table.

    ``kind = "absorbing"`` (keys radius, gain, multiplier, alpha, budget, circle_points,
    disk_nodes, floor) or ``kind = "alternating"`` (see :mod:`synthesis.alternating`);
    keyword ``overrides`` take precedence over the table. The dictionary of the densities is
    the argument, else the table's ``dictionary`` key, else ``ortho:rbf:grid=10,width=0.25``
    (NOT the problem's ``[synthesis] dictionary``, which is tuned for the plain program:
    measured with legendre:8 the alternating Galerkin prediction is 28 % optimistic).
    """
    table = {**problem.stabilization, **overrides}
    kind = check_stabilization_table(problem, table)
    table.pop("kind", None)
    table_dict = table.pop("dictionary", None)
    if dictionary is None:
        dictionary = table_dict or DEFAULT_DICTIONARY
    if kind == "absorbing":
        opts = {k: v for k, v in table.items() if k in ABSORBING_KEYS}
        extra = {k: table[k] for k in ("grid", "quadrature_nodes", "boundary") if k in table}
        if opts.get("multiplier") is False:  # TOML has no null: multiplier = false turns it off
            opts["multiplier"] = None
        return synthesize_absorbing(problem, operators, dictionary, **opts, **extra)
    if kind == "alternating":
        return synthesize_alternating(problem, operators, dictionary, **table)
    raise DensnavError(f"{problem.source}: stabilization.kind 'none' is the plain program "
                       "(synthesis.synthesize)")


def check_stabilization_table(problem: NavigationProblem, table: dict[str, Any] | None = None
                              ) -> str:
    """The kind of the problem's ``[stabilization]`` table (or of ``table``), its keys checked
    against the kind's (a one-line :class:`DensnavError` naming the file otherwise)."""
    table = dict(problem.stabilization if table is None else table)
    kind = table.pop("kind", "none")
    table.pop("dictionary", None)
    if kind not in KINDS:
        raise DensnavError(f"{problem.source}: stabilization.kind {kind!r} is not one of {KINDS} "
                           "('none' is the plain program: synthesis.synthesize)")
    allowed = {"none": (), "absorbing": ABSORBING_KEYS + ("grid", "quadrature_nodes", "boundary"),
               "alternating": ALTERNATING_KEYS}[kind]
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise DensnavError(f"{problem.source}: stabilization: unknown key(s) {unknown} for "
                           f"kind {kind!r}; allowed: {sorted(set(allowed) - {'kind'})}")
    return str(kind)
