"""``synthesize_chain``: a navigation problem and vector fields in, an exact chain controller out.

The steps: choose the grid (``cells`` per axis, the problem's ``[synthesis] cells``, or
:func:`default_cells`), refuse it before allocating if its memory estimate exceeds the limit,
build the controlled chain coarse to fine and solve it exactly (:mod:`synthesis.chain.solve`),
then read the feedback off the optimal policy (:mod:`synthesis.chain.controller`). The
predicted objective is the exact value of the recovered policy on the chain (one sparse solve),
which equals the program's optimum.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.provenance import provenance
from synthesis.chain.braking import hard_regions
from synthesis.chain.braking_filter import braking_filter
from synthesis.chain.build import build_chain, speed_bounds
from synthesis.chain.chain import ControlledChain, Policy
from synthesis.chain.controller import ChainController
from synthesis.chain.grid import CellGrid
from synthesis.chain.iteration import filled_values, greedy
from synthesis.chain.lookahead import MAX_LANDING, Lookahead, lookahead_zone
from synthesis.chain.solve import SOLVERS, ChainSolution, solve_chain, solve_occupation_constrained
from synthesis.chain.uncertainty import ObjectiveInterval, objective_interval
from synthesis.chain.verify import MAX_ROUNDS, next_bounds, satisfied, simulate_occupations

#: default cells per axis by state dimension (measured: see docs/markov-chain.md)
DEFAULT_CELLS = {1: 512, 2: 128, 3: 40, 4: 21}
DEFAULT_CELLS_HIGH_DIM = 10
#: default limit on the estimated peak memory of one synthesis (bytes)
MEMORY_LIMIT = 4 * 2**30
#: estimated bytes per cell: rates and atoms (about 7 atoms per input), the sparse operator and
#: its factors, the LP's columns when there are occupation rows (calibrated by peak RSS)
BYTES_PER_CELL_BASE = 600
BYTES_PER_CELL_PER_INPUT = 450
BYTES_PER_CELL_CONSTRAINED = 900
#: more per cell on grids of 3 and more dimensions (the flow-ordered copy of the operator and its
#: incomplete factors, the lookahead's fields; measured 4-D peak RSS: 722 MB at 20^4 cells)
BYTES_PER_CELL_HIGH_DIM = 2_500
DEFAULT_INTERPOLATION = "multilinear"
#: Gauss points per face axis by dimension (a face of a 4-D cell has 2^3 = 8 points at 2, and
#: evaluating a fitted model there was most of a 4-D synthesis; 1 is the face's midpoint,
#: exact for fields linear along the face, e.g. the force robot's, but it cannot split a face
#: where a field changes sign on it)
FACE_NODES = {1: 2, 2: 2, 3: 2}
FACE_NODES_HIGH_DIM = 1


def default_cells(n_dims: int) -> int:
    """Cells per axis when neither the caller nor the problem says."""
    return DEFAULT_CELLS.get(n_dims, DEFAULT_CELLS_HIGH_DIM)


def estimate_bytes(grid: CellGrid, n_inputs: int, constrained: bool) -> int:
    """Estimated peak memory of synthesising on ``grid`` (see :data:`BYTES_PER_CELL_BASE`)."""
    per = (BYTES_PER_CELL_BASE + BYTES_PER_CELL_PER_INPUT * n_inputs * max(1, grid.n_dims // 2)
           + (BYTES_PER_CELL_CONSTRAINED if constrained else 0)
           + (BYTES_PER_CELL_HIGH_DIM if grid.n_dims >= 3 else 0))
    return int(grid.n_cells * per)


@dataclass
class ChainResult:
    """Outcome of :func:`synthesize_chain`."""

    status: str
    objective_predicted: float
    controller: ChainController
    solution: ChainSolution
    upper_bound: float
    build_seconds: float
    solve_seconds: float
    notes: list[str] = field(default_factory=list)
    interval: ObjectiveInterval | None = None

    @property
    def grid(self) -> CellGrid:
        return self.controller.grid

    def summary(self) -> dict[str, Any]:
        """JSON-able summary (what ``densnav synthesize --json`` prints)."""
        chain = self.solution.chain
        return {
            "status": self.status,
            "method": "chain",
            "objective_predicted": self.objective_predicted,
            "objective_upper_bound": self.upper_bound,
            "cells": list(self.grid.shape),
            "n_cells": self.grid.n_cells,
            "n_viable_cells": int(chain.live.sum()),
            "atoms": list(chain.action_shape),
            "solver": self.solution.method,
            "levels": [lv.to_dict() for lv in self.solution.levels],
            "occupation": dict(zip([c.name for c in chain.constraints],
                                   chain.occupation(self.solution.policy,
                                                    self.solution.evaluation.rho), strict=True)),
            "multipliers": self.solution.multipliers,
            "interpolation": self.controller.interpolation,
            "solve_seconds": round(self.solve_seconds, 4),
            "objective_interval": None if self.interval is None else self.interval.to_dict(),
            "notes": self.notes,
        }


def problem_grid(problem: Any, cells: int | Sequence[int] | None) -> CellGrid:
    """The grid of ``problem``'s box: ``cells`` per axis, else its ``[synthesis] cells``, else
    :func:`default_cells`."""
    if cells is None:
        cells = problem.synthesis.get("cells", default_cells(problem.n_dims))
    try:
        return CellGrid.from_cells(problem.box, cells)
    except DensnavError as exc:
        raise DensnavError(f"{problem.source}: [synthesis] cells: {exc}") from exc


def fields_of(operators: Any, problem: Any) -> Callable[[np.ndarray], np.ndarray]:
    """``operators.fields`` checked against ``problem`` (dimension, inputs, vector fields at
    all), as a function ``X (N, n) -> (N, m + 1, n)``."""
    name = getattr(operators, "name", type(operators).__name__)
    fields = getattr(operators, "fields", None)
    if not callable(fields):
        raise DensnavError(f"model {name}: gives no vector fields (the chain program evaluates "
                           "f_0..f_m at the cell faces; use the model's 'fields' operators)")
    if int(operators.n_dims) != problem.n_dims:
        raise DensnavError(f"model {name}: state dimension {operators.n_dims} does not match the "
                           f"problem {problem.name!r} (dimension {problem.n_dims})")
    return fields


def refinement_change(solution: ChainSolution) -> float | None:
    """``|J_h - J_H|`` over the last refinement of the coarse-to-fine solve, whose coarser
    level has at least twice the spacing on every axis (None without such a level): the grid
    term of the objective's interval."""
    levels = [lv for lv in solution.levels if lv.method == "policy-iteration"]
    if len(levels) < 2:
        return None
    fine, coarse = levels[-1], levels[-2]
    if any(f < 2 * c for f, c in zip(fine.shape, coarse.shape, strict=True)):
        return None
    return abs(fine.value - coarse.value)


def reflected_flux(solution: ChainSolution) -> float | None:
    """``sum_i rho_i r_i / sum_i d_i``, r_i the drift rate cell i's mass would jump at into
    cells the brakes cannot save (reflected by the chain), or None without brakes: the
    discounted number of such jumps per unit of initial mass, the size of the bias reflection
    may put into the prediction."""
    chain = solution.chain
    if chain.braking is None:
        return None
    rho = np.nan_to_num(solution.evaluation.rho)
    return float(rho @ chain.braked_rate / max(float(chain.initial.sum()), 1e-300))


def escape_policy(chain: ControlledChain, policy: Policy, V: np.ndarray) -> Policy:
    """``policy`` on viable cells; on blocked cells the greedy step out of the blocked region."""
    out = greedy(chain, V)
    return Policy(np.where(chain.live[:, None], policy.weights, out.weights))


def synthesize_chain(
    problem: Any,
    operators: Any,
    *,
    cells: int | Sequence[int] | None = None,
    solver: str = "exact",
    interpolation: str | None = None,
    hold: float | None = None,
    face_nodes: int | None = None,
    memory_limit: int = MEMORY_LIMIT,
    replicates: Sequence[Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> ChainResult:
    """Solve ``problem``'s chain program exactly and recover the feedback.

    Parameters
    ----------
    problem
        A :class:`synthesis.problem.NavigationProblem` (K = 1 weights with one rate).
    operators
        Anything with ``fields(X) -> (N, m + 1, n)``, ``n_dims`` and ``n_inputs``: an analytic
        model or the ``"fields"`` operators of a fitted model.
    cells
        Cells per axis (one number or one per axis); default the problem's ``[synthesis]
        cells``, else :func:`default_cells`.
    solver
        ``"exact"`` (policy iteration, column generation for occupation rows) or ``"lp"``.
    interpolation
        How the controller reads the per-cell controls (default multilinear).
    hold
        Control period the controller will be sampled at (hard sets are grown by one period's
        travel, see :func:`synthesis.chain.build.build_chain`); default the problem's
        ``[evaluation] control_dt``, else 0.1 s. 0: a continuous-time controller.
    face_nodes
        Gauss points per face axis where a field changes sign on a face (default
        :data:`FACE_NODES` by dimension).
    memory_limit
        Refuse grids whose estimated peak memory exceeds this many bytes.
    replicates
        Bootstrap replicates of the fit (operators like ``operators``): the predicted
        objective then gets a confidence interval (:mod:`synthesis.chain.uncertainty`).
    progress
        Called with a short message as each level starts.
    """
    if solver not in SOLVERS:
        raise DensnavError(f"chain: solver must be one of {SOLVERS}, got {solver!r}")
    fields = fields_of(operators, problem)
    m = int(operators.n_inputs)
    grid = problem_grid(problem, cells)
    need = estimate_bytes(grid, m, any(r.gamma > 0 for r in problem.unsafe))
    if need > memory_limit:
        raise DensnavError(
            f"chain: a grid of {'x'.join(map(str, grid.shape))} = {grid.n_cells:,} cells needs "
            f"about {need / 2**30:.1f} GiB, over the limit of {memory_limit / 2**30:.1f} GiB; "
            "use fewer cells")
    if hold is None:
        hold = float((problem.evaluation or {}).get("control_dt", 0.1))
    if face_nodes is None:
        face_nodes = FACE_NODES.get(grid.n_dims, FACE_NODES_HIGH_DIM)
    t0 = time.perf_counter()

    def build(g: CellGrid) -> ControlledChain:
        return build_chain(problem, fields, g, n_inputs=m, face_nodes=face_nodes, hold=hold)

    solution = solve_chain(build, grid, solver=solver, progress=progress)
    notes = list(solution.chain.notes)
    checks: list[dict[str, Any]] = []
    controller = _controller(problem, operators, fields, solution, hold, interpolation)
    flux = reflected_flux(solution)
    if flux is not None:
        controller.info["braking_reflected_flux"] = flux
        notes.append(f"the optimal occupancy reflects drift at the braking edge at a discounted "
                     f"flux of {flux:.3g} per unit of initial mass (jumps the chain forbids and "
                     "the continuum robot avoids by braking)")
    if solution.chain.constraints and hold > 0:
        solution, controller, checks = _meet_held_bounds(problem, operators, fields, solution,
                                                         controller, hold, interpolation,
                                                         progress)
        last = checks[-1]
        if not last["satisfied"]:
            notes.append("the held feedback's simulated occupation "
                         f"{last['simulated']} still exceeds gamma after "
                         f"{len(checks)} rounds of tightening")
    controller.info["held_checks"] = checks
    interval = None
    if replicates:
        chain = solution.chain

        def build_for(f: Callable[[np.ndarray], np.ndarray]) -> ControlledChain:
            # the controller's braking filter keeps the robot in the nominal admissible cells,
            # whatever the replicate: its chain keeps the nominal braking set
            return build_chain(problem, f, chain.grid, n_inputs=m, face_nodes=face_nodes,
                               hold=hold, braking=chain.braking)

        interval = objective_interval(
            build_for, [fields_of(r, problem) for r in replicates],
            chain.controls(solution.policy), hint=solution.evaluation.V, progress=progress)
        error = refinement_change(solution)
        if error is not None:
            interval = interval.with_grid_error(error)
        controller.info["objective_interval"] = interval.to_dict()
    seconds = time.perf_counter() - t0
    return ChainResult("optimal", solution.evaluation.value, controller, solution,
                       solution.chain.upper_bound(), 0.0, seconds, notes, interval)


def _controller(problem: Any, operators: Any, fields: Callable, solution: ChainSolution,
                hold: float, interpolation: str | None) -> ChainController:
    """The feedback read off ``solution``'s policy (see :mod:`synthesis.chain.controller`)."""
    chain = solution.chain
    grid = chain.grid
    policy = escape_policy(chain, solution.policy, solution.evaluation.V)
    value = solution.evaluation.value
    info = {"cells": list(grid.shape), "solver": solution.method, "hold": hold,
            "levels": [lv.to_dict() for lv in solution.levels],
            "objective_upper_bound": chain.upper_bound(), "atoms": list(chain.action_shape),
            "principal_inputs": chain.rates.principal,
            "occupation_bounds": [c.gamma for c in chain.constraints],
            "operators": getattr(operators, "name", type(operators).__name__)}
    parking = chain.recurrent_cells(policy) if hold > 0 else None
    lookahead = _lookahead(chain, parking, solution.evaluation.V, fields, hold)
    # a robot with inertia gets the braking filter in a sampled loop even without hard sets:
    # its stall rule moves the robots the lookahead holds at rest below V's peak
    brakes = (braking_filter(grid, chain.brakes, chain.live, chain.blocked, fields,
                             filled_values(chain, solution.evaluation.V),
                             hard_regions(problem.unsafe)) if hold > 0 else None)
    return ChainController(
        grid, chain.controls(policy), chain.rates.u_max, value=solution.evaluation.V,
        occupancy=solution.evaluation.rho,
        interpolation=(interpolation or (problem.synthesis or {}).get("interpolation")
                       or DEFAULT_INTERPOLATION), exact=chain.hold_zone,
        lookahead=lookahead, brakes=brakes, problem=problem.to_dict(),
        objective_predicted=value,
        provenance=provenance(method="chain", cells=list(grid.shape), solver=solution.method,
                              hold=hold, operators=info["operators"]),
        info=info)


def _lookahead(chain: ControlledChain, parking: np.ndarray | None, V: np.ndarray,
               fields: Callable,
               hold: float) -> Lookahead | None:
    """The one-period lookahead of a sampled controller (:mod:`synthesis.chain.lookahead`):
    on cells within one period's travel of a blocked cell or of a parking cell (a cell of a
    closed class of the policy's chain: a stationary cell, or the few cells a drift keeps the
    chain cycling in)."""
    if hold <= 0:
        return None
    grid = chain.grid
    reach = hold * speed_bounds(fields, grid, chain.rates.u_max)
    zone = lookahead_zone(grid, parking | ~chain.live, reach)
    F = np.zeros((grid.n_cells, chain.n_inputs + 1, grid.n_dims))
    cells = np.flatnonzero(zone)
    for part in np.array_split(cells, max(1, cells.size // 65536)):
        if part.size:
            F[part] = np.asarray(fields(grid.centres(part)), dtype=float)
    best = np.flatnonzero(parking)
    best = best[np.argsort(-V[best], kind="stable")[:MAX_LANDING]]
    return Lookahead(grid, filled_values(chain, V), ~chain.live, zone, F, grid.centres(best),
                     hold)


def _meet_held_bounds(problem: Any, operators: Any, fields: Callable, solution: ChainSolution,
                      controller: ChainController, hold: float, interpolation: str | None,
                      progress: Callable[[str], None] | None
                      ) -> tuple[ChainSolution, ChainController, list[dict[str, Any]]]:
    """Tighten the chain's occupation bounds until the held feedback meets gamma on the model
    (:mod:`synthesis.chain.verify`); returns the last feasible round (or the last round)."""
    chain = solution.chain
    names = [c.name for c in chain.constraints]
    regions = [r for r in problem.unsafe if str(r.name) in names and float(r.gamma) > 0]
    gamma = np.array([c.gamma for c in chain.constraints])
    bounds = gamma.copy()
    checks: list[dict[str, Any]] = []
    history = []
    for _ in range(MAX_ROUNDS):
        check = simulate_occupations(problem, fields, controller, hold, chain.discount, regions,
                                     horizon=float((problem.evaluation or {}).get(
                                         "horizon", 500.0)))
        ok = satisfied(check, gamma)
        checks.append({"chain_bounds": bounds.tolist(), "simulated": check.occupation.tolist(),
                       "stderr": check.stderr.tolist(), "satisfied": ok,
                       "objective_predicted": solution.evaluation.value})
        if ok:
            break
        history.append((bounds.copy(), check))
        bounds = next_bounds(history, gamma)
        for con, b in zip(chain.constraints, bounds, strict=True):
            con.gamma = float(b)
        if progress is not None:
            progress(f"tightening the chain's occupation bounds to {bounds.tolist()}")
        solution = solve_occupation_constrained(chain, solution.policy, solution.multipliers)
        controller = _controller(problem, operators, fields, solution, hold, interpolation)
    return solution, controller, checks
