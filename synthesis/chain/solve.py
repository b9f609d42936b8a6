"""Solving the chain program: coarse-to-fine policy iteration, and the occupancy LP on top.

The grid is halved per axis (:meth:`CellGrid.halved`: odd counts to the largest odd count at most
half) down to :data:`COARSEST_CELLS` cells per axis (:data:`COARSEST_CELLS_HIGH_DIM` in 3 and
more dimensions, where a coarse level is cheap and saves fine policy-iteration steps).
Each level starts from the greedy policy of the previous level's value function, interpolated
multilinearly to the new cell centres, and runs policy iteration to the exact optimum of its
own chain. Problems with probabilistic sets then solve the occupancy LP on the finest chain,
warm-started (HiGHS simplex) from the basis of the finest policy-iteration policy. Which path
runs depends only on the problem's structure (probabilistic sets or not), never on time.

After the LP, the policy is fixed on the cells the optimal occupancy visits and completed
elsewhere by policy iteration on the Lagrangian reward ``b - sum_r mu_r frac_r`` (``mu_r`` the
occupation rows' multipliers): the best continuation from states the chain never reaches.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from densnav_data.errors import DensnavError
from synthesis.chain.chain import ControlledChain, Evaluation, Policy
from synthesis.chain.constrained import solve_constrained
from synthesis.chain.grid import CellGrid
from synthesis.chain.iteration import filled_values, greedy, policy_iteration
from synthesis.chain.lp import solve_occupancy_lp

#: the coarsest level of the coarse-to-fine hierarchy has at least this many cells per axis
COARSEST_CELLS = 16
#: the same in 3 and more dimensions
COARSEST_CELLS_HIGH_DIM = 6
SOLVERS = ("exact", "lp")

ChainBuilder = Callable[[CellGrid], ControlledChain]


@dataclass
class LevelReport:
    """One level of the hierarchy: cells per axis, method, steps, value, seconds."""

    shape: tuple[int, ...]
    method: str
    iterations: int
    value: float
    seconds: float

    def to_dict(self) -> dict:
        return {"shape": list(self.shape), "method": self.method, "iterations": self.iterations,
                "value": self.value, "seconds": round(self.seconds, 4)}


@dataclass
class ChainSolution:
    """The optimal policy on the finest chain and how it was found."""

    chain: ControlledChain
    policy: Policy
    evaluation: Evaluation
    method: str
    levels: list[LevelReport] = field(default_factory=list)
    lp_objective: float | None = None
    multipliers: list[float] = field(default_factory=list)


def hierarchy(grid: CellGrid, coarsest: int | None = None) -> list[CellGrid]:
    """Grids from the coarsest to ``grid``, each the :meth:`CellGrid.halved` of the next;
    ``coarsest`` cells per axis at least (default by dimension, :data:`COARSEST_CELLS`)."""
    if coarsest is None:
        coarsest = COARSEST_CELLS if grid.n_dims <= 2 else COARSEST_CELLS_HIGH_DIM
    out = [grid]
    while True:
        c = out[-1].halved()
        if c is None or min(c.shape) < coarsest:
            return out[::-1]
        out.append(c)


def prolong(chain: ControlledChain, V: np.ndarray, fine: ControlledChain,
            current: Policy | None = None) -> Policy:
    """The greedy policy on ``fine`` for ``chain``'s value function V interpolated
    multilinearly at ``fine``'s cell centres (blocked coarse cells count as low values)."""
    Vg = filled_values(chain, V).reshape(chain.grid.shape)
    interp = RegularGridInterpolator(chain.grid.axes(), Vg, method="linear", bounds_error=False,
                                     fill_value=None)
    return greedy(fine, interp(fine.grid.centres()), current)


def _lagrangian_completion(chain: ControlledChain, policy: Policy, rho: np.ndarray,
                           multipliers: list[float]) -> Policy:
    """Keep ``policy`` where rho > 0; elsewhere the optimal policy for the Lagrangian reward."""
    visited = chain.live & (np.nan_to_num(rho) > 0)
    if visited.all() or not chain.live.any():
        return policy
    return policy_iteration(chain, policy, frozen=visited,
                            reward=chain.lagrangian(multipliers)).policy


def solve_occupation_constrained(chain: ControlledChain, start: Policy,
                                 multipliers: list[float] | None = None) -> ChainSolution:
    """Column generation from ``start`` (and a coarser level's ``multipliers``), then the
    Lagrangian completion off the support."""
    t0 = time.perf_counter()
    cs = solve_constrained(chain, start, multipliers)
    policy = _lagrangian_completion(chain, cs.policy, cs.rho, cs.multipliers)
    evaluation = chain.evaluate(policy)
    level = LevelReport(chain.grid.shape, f"column-generation ({cs.columns} columns)",
                        cs.pricing_iterations, cs.value, time.perf_counter() - t0)
    return ChainSolution(chain, policy, evaluation, "column-generation", [level],
                         lp_objective=cs.value, multipliers=cs.multipliers)


def solve_chain(build: ChainBuilder, grid: CellGrid, *, solver: str = "exact",
                coarse_to_fine: bool = True,
                progress: Callable[[str], None] | None = None) -> ChainSolution:
    """The optimal policy of the chain ``build(grid)`` (see the module docstring).

    ``solver``: ``"exact"`` (policy iteration; column generation over it for occupation rows)
    or ``"lp"`` (the occupancy LP in HiGHS on the finest level, warm-started from the finest
    policy-iteration policy)."""
    if solver not in SOLVERS:
        raise DensnavError(f"chain: solver must be one of {SOLVERS}, got {solver!r}")
    grids = hierarchy(grid) if coarse_to_fine else [grid]
    levels: list[LevelReport] = []
    prev: tuple[ControlledChain, np.ndarray] | None = None
    multipliers: list[float] | None = None
    solution = None
    for k, g in enumerate(grids):
        last = k == len(grids) - 1
        try:
            chain = build(g)
        except DensnavError:
            if last:
                raise
            continue  # a coarse level may strand delta_0's mass on blocked cells: skip it
        if progress is not None:
            progress(f"chain {'x'.join(map(str, g.shape))}")
        solution = _solve_level(chain, prev, multipliers, levels,
                                "lp" if last and solver == "lp" else "exact")
        prev = (chain, solution.evaluation.V)
        multipliers = solution.multipliers or None
    assert solution is not None
    solution.levels = levels
    return solution


def _solve_level(chain: ControlledChain, prev: tuple[ControlledChain, np.ndarray] | None,
                 multipliers: list[float] | None, levels: list[LevelReport],
                 solver: str) -> ChainSolution:
    """One level: policy iteration from the coarser level's values (on the Lagrangian reward
    of its multipliers when the chain has occupation rows), then, with occupation rows, column
    generation or the warm-started LP."""
    t0 = time.perf_counter()
    shape = chain.grid.shape
    reward = chain.lagrangian(multipliers) if chain.constraints and multipliers else None
    start = None if prev is None else prolong(prev[0], prev[1], chain)
    if solver == "exact" and chain.constraints:
        out = solve_occupation_constrained(
            chain, start or greedy(chain, chain.reward / chain.discount), multipliers)
        levels.extend(out.levels)
        levels[-1].seconds = time.perf_counter() - t0
        return out
    result = policy_iteration(chain, start, reward=reward, ignore_constraints=True)
    levels.append(LevelReport(shape, "policy-iteration", result.iterations,
                              result.evaluation.value, time.perf_counter() - t0))
    if solver != "lp":
        return ChainSolution(chain, result.policy, result.evaluation, "policy-iteration")
    t0 = time.perf_counter()
    lp = solve_occupancy_lp(chain, warm=result.policy)
    policy = _lagrangian_completion(chain, lp.policy, lp.rho, lp.multipliers)
    evaluation = chain.evaluate(policy)
    levels.append(LevelReport(shape, "lp", lp.iterations, lp.objective,
                              time.perf_counter() - t0))
    return ChainSolution(chain, policy, evaluation, "lp", lp_objective=lp.objective,
                         multipliers=lp.multipliers)
