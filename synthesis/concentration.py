"""The navigation program on a dictionary that concentrates at the objective's peaks.

:func:`synthesize_concentrated` is synth's program (:func:`synthesis.program.build_program`
and :func:`synthesis.solve.solve`) with two additions that narrow RBFs need:

* **collocation points** resolving the narrow functions (positivity and the control bound hold
  only where they are imposed; a uniform grid coarser than the finest width lets rho dip below
  zero between its points and the recovered feedback then loses what the program predicted);
* **fine quadrature** for the weak form (``quadrature_nodes`` >= 6 per finest width).

The recovered controller is a :class:`synthesis.controller.DensityController` on the base RBF
dictionary (the orthonormalising transform is folded into the coefficients: same function,
cheaper to evaluate in long rollouts).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.provenance import provenance
from estimation.adaptive import objective_peaks, refined_points
from estimation.dictionaries import Dictionary, OrthonormalDictionary
from estimation.operators import GeneratorOperators
from estimation.rbf import RBFDictionary, multiresolution_rbf, patch_centers
from synthesis.absorbing import AbsorbingSet, StabilizedController
from synthesis.controller import DensityController
from synthesis.lp import OK_STATUSES
from synthesis.problem import NavigationProblem
from synthesis.program import NavigationProgram, build_program
from synthesis.solve import solve
from synthesis.synthesizer import SynthesisResult

__all__ = ["add_pointwise_rows", "concentrated_dictionary", "fold_orthonormal",
           "spread_initial_mass", "synthesize_concentrated"]


def concentrated_dictionary(
    problem: NavigationProblem,
    *,
    levels: Sequence[float] = (0.1, 0.05),
    coarse: int = 10,
    half: int = 1,
    peaks: int = 1,
    include_equilibrium: bool = False,
    orthonormal: bool = True,
    quadrature_nodes: int | None = None,
) -> RBFDictionary | OrthonormalDictionary:
    """The multi-resolution dictionary for a navigation problem (peaks of its objective).

    Parameters
    ----------
    problem
        Uses ``box``, ``terms`` (``basis(X)``, ``weight.integral()`` or ``weight.value``),
        ``equilibrium``.
    levels, coarse, half
        See :func:`estimation.rbf.multiresolution_rbf`.
    peaks
        Number of objective peaks refined.
    include_equilibrium
        Add a patch at the equilibrium too (for the stabilised programs).
    orthonormal
        Wrap in :class:`OrthonormalDictionary` (Gram by ``quadrature_nodes`` Gauss nodes,
        default ``max(40, 5 * max width / finest level)``).
    """
    box = problem.box

    def integrated(X: np.ndarray) -> np.ndarray:
        out = np.zeros(X.shape[0])
        for term in problem.terms:
            w = term.weight
            wint = float(w.integral()) if hasattr(w, "integral") else 1.0
            out += wint * np.asarray(term.basis(X), dtype=float)
        return out

    P = objective_peaks(integrated, box, count=peaks)
    base = multiresolution_rbf(box, P, coarse=coarse, levels=levels, half=half)
    if include_equilibrium and levels:
        # a 3^n patch at the equilibrium at the middle level
        mid = float(levels[len(levels) // 2])
        E = patch_centers(np.asarray(problem.equilibrium, dtype=float), mid, 1, box)
        k = E.shape[0] + base.centers.shape[0]
        base = RBFDictionary(box, np.concatenate([base.centers, E]),
                             np.concatenate([base.widths, np.full(E.shape[0], mid)]),
                             constant=True, label=f"rbf:custom,k={k}")
    if not orthonormal:
        return base
    finest = float(np.min(base.widths))
    q = quadrature_nodes or int(max(40, np.ceil(5.0 * float(np.max(box.widths)) / finest)))
    return OrthonormalDictionary(base, quadrature_nodes=q)


def add_pointwise_rows(program: NavigationProgram, points: np.ndarray, tag: str = "refined"
                       ) -> int:
    """Impose rho >= 0 and |rho_bar_j| <= u_max_j rho at extra ``points`` on every positive
    density of ``program`` (in place); returns the number of rows added."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    if points.shape[0] == 0:
        return 0
    Phi = program.dictionary.eval(points)
    zero = np.zeros(points.shape[0])
    added = 0
    for blk in program.densities:
        if not blk.positive:
            continue
        program.lp.add_rows("ub", f"positivity {blk.name} ({tag})", {blk.name: -Phi}, zero,
                            hint="rho >= 0 on the refined points")
        added += points.shape[0]
        for j in range(program.n_inputs):
            u = program.u_max[j]
            for sgn in (1.0, -1.0):
                program.lp.add_rows("ub", f"control bound {blk.name} u{j}{'+-'[sgn < 0]} ({tag})",
                                    {blk.bar(j): sgn * Phi, blk.name: -u * Phi}, zero,
                                    hint=f"|u_{j}| <= u_max on the refined points")
                added += points.shape[0]
    program.grid = np.concatenate([program.grid, points])
    return added


def spread_initial_mass(program: NavigationProgram, fraction: float) -> set[str]:
    """Replace the K = 1 weak-form rows ``(A - lambda) rho = -d`` by ones with
    ``d + fraction * mass / vol * int Psi`` (in place); returns the row groups to drop.

    Programs with Proposition 1 chains (K > 1) are left unchanged (empty set)."""
    if any(b.role == "chain" for b in program.densities):
        return set()
    prob = program.problem
    extra = fraction * prob.initial.mass / prob.box.volume * program.quad.integrate(
        program.dictionary.eval(program.quad.points))
    drop = set()
    for blk in program.densities:
        if blk.role != "objective":
            continue
        name = f"weak form {blk.name}"
        terms = {blk.name: program.W[0] - blk.rate * program.M}
        for j in range(program.n_inputs):
            terms[blk.bar(j)] = program.W[j + 1]
        program.lp.add_rows("eq", f"{name} (spread)", terms, -(program.d + extra),
                            hint="(A - lambda) rho = -(delta_0 + spread)")
        drop.add(name)
    return drop


def fold_orthonormal(dictionary: Dictionary, coef: np.ndarray) -> tuple[Dictionary, np.ndarray]:
    """Coefficients on the base of an orthonormalised dictionary: ``c.(T Psi) = (T^T c).Psi``."""
    if isinstance(dictionary, OrthonormalDictionary):
        return dictionary.base, np.asarray(coef) @ dictionary.transform
    return dictionary, np.asarray(coef)


def synthesize_concentrated(
    problem: NavigationProblem,
    operators: GeneratorOperators,
    dictionary: Dictionary | None = None,
    solver: str = "highs",
    *,
    levels: tuple[float, ...] = (0.1, 0.05),
    half: int = 1,
    coarse: int = 10,
    per_width: float = 2.0,
    quadrature_nodes: int | None = None,
    grid: int | None = 20,
    floor: float = 1e-4,
    spread: float = 0.0,
    capture: bool = True,
    capture_gain: float = 2.0,
    program_hook: Any = None,
) -> SynthesisResult:
    """The navigation program solved on the concentrated dictionary.

    Parameters
    ----------
    problem, operators, solver
        As for :func:`synthesis.synthesize`.
    dictionary
        Default :func:`concentrated_dictionary` with ``levels``, ``half``,
        ``coarse``.
    per_width
        Collocation points per finest width around every narrow centre.
    quadrature_nodes
        Gauss nodes per axis (default 6 per finest width across the box, at least 48).
    grid
        Uniform grid points per axis (None: synth's default); the refined points resolve the
        narrow functions, so a coarse uniform grid suffices.
    floor
        Relative floor on rho in the recovered feedback; tiny, because the occupancy peaks at
        ~1e4 x its transit level (``docs/stabilization.md``).
    spread
        Fraction of delta_0's mass added uniformly over the box in the program (0: off), so
        that u = rho_bar / rho is defined where the occupancy vanishes.
    capture, capture_gain
        Hold the parked mass: inside the ball of radius = finest width around the program's
        parking point (argmax of rho), use ``u = sat(-capture_gain (x - x*))`` (the weak form
        cannot resolve the creeping velocities there). The controller is then a
        :class:`synthesis.absorbing.StabilizedController`.
    program_hook
        Optional callable ``hook(program)`` run after assembly (used by the stabilised
        variants to add their rows).
    """
    t0 = time.perf_counter()
    if dictionary is None:
        dictionary = concentrated_dictionary(problem, levels=levels, half=half, coarse=coarse)
    base = dictionary.base if isinstance(dictionary, OrthonormalDictionary) else dictionary
    finest = float(np.min(base.widths)) if isinstance(base, RBFDictionary) else None
    if quadrature_nodes is None:
        quadrature_nodes = 48 if finest is None else int(
            max(48, np.ceil(6.0 * float(np.max(problem.box.widths)) / (2.0 * finest))))
    program = build_program(problem, operators, dictionary,
                            grid=grid, quadrature_nodes=quadrature_nodes)
    extra = refined_points(problem.box, base, per_width) if isinstance(base, RBFDictionary) \
        else np.zeros((0, problem.n_dims))
    add_pointwise_rows(program, extra)
    drop: set[str] = set()
    if spread > 0:
        drop = spread_initial_mass(program, spread)
    if program_hook is not None:
        program_hook(program)
    build = time.perf_counter() - t0
    sol = solve(program.lp, solver=solver, drop=drop)
    if sol.status not in OK_STATUSES or sol.z is None:
        raise DensnavError(f"synthesis of {problem.name!r} with {dictionary.spec} / {solver}: "
                           f"status {sol.status}")
    rho, bar = program.controller_coefficients(sol.z)
    top = float(np.max(dictionary.eval(program.grid) @ rho))
    if not top > 0:
        raise DensnavError(f"synthesis of {problem.name!r}: recovered density is not positive")
    cdict, rho_b = fold_orthonormal(dictionary, rho)
    _, bar_b = fold_orthonormal(dictionary, bar)
    settings = {"solver": solver, "dictionary": dictionary.spec, "floor_relative": floor,
                "quadrature_nodes": quadrature_nodes, "refined_points": int(extra.shape[0]),
                "operators": getattr(operators, "name", type(operators).__name__)}
    u_max = problem.u_max_vector(program.n_inputs)
    ctrl: Any = DensityController(cdict, rho_b, bar_b, floor * top, u_max,
                                  problem=problem.to_dict(), objective_predicted=sol.objective,
                                  provenance=provenance(**settings),
                                  info={"status": sol.status, "solver": solver,
                                        "synthesis_dictionary": dictionary.spec})
    if capture and finest is not None:
        G = program.grid
        star = G[int(np.argmax(dictionary.eval(G) @ rho))]
        hold = AbsorbingSet(star, finest, float(capture_gain), u_max)
        ctrl = StabilizedController(cdict, rho_b, bar_b, u_max, floor * top, hold,
                                    float(sol.objective), problem.to_dict(),
                                    provenance=ctrl.provenance)
    return SynthesisResult(
        status=sol.status, objective_predicted=float(sol.objective), controller=ctrl,
        n_variables=program.lp.n_variables, n_constraints=program.lp.n_constraints,
        build_seconds=build, solve_seconds=sol.solve_seconds,
        coefficients=program.coefficient_arrays(sol.z), program=program, solver=solver,
        compile_seconds=sol.compile_seconds, notes=list(program.notes))
