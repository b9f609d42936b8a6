"""Occupation constraints by column generation: the exact method for probabilistic sets.

The occupancy LP with occupation rows ``sum_ia a_r,ia y_ia <= gamma_r`` is a constrained Markov
decision problem. Its feasible occupancies are the convex hull of those of the deterministic
policies, so it is solved exactly by Dantzig-Wolfe column generation over them:

* the **master** LP chooses weights ``p_k >= 0``, ``sum p_k = 1``, on the policies found so far,
  maximising ``sum p_k J_k`` subject to ``sum p_k occ_rk <= gamma_r`` (a few columns, solved by
  HiGHS in microseconds); its duals are multipliers ``mu_r >= 0`` and ``sigma``;
* the **pricing** problem is the unconstrained chain with the Lagrangian reward
  ``b_i - sum_r mu_r a_r,ia`` (per cell and action), solved exactly by policy iteration
  (warm-started from the best column);
* it stops when the priced policy's Lagrangian value ``d . V`` does not exceed ``sigma``
  (relative :data:`OPTIMALITY_TOL`), or the priced policy is already a column: then no policy
  improves the master, whose value is the LP's optimum.

The optimal occupancy is ``rho = sum p_k rho_k``; the stationary policy ``y / rho`` with
``y_j = sum_k p_k rho_k W_kj`` realises it exactly (every point of the occupancy polytope is the
occupancy of its own ratio policy), mixing atoms in at most as many cells as there are rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from densnav_data.errors import DensnavError
from synthesis.chain.chain import ControlledChain, Evaluation, Policy
from synthesis.chain.iteration import policy_iteration
from synthesis.chain.lp import FEASIBILITY_TOL, pass_columnwise, quiet_highs

#: relative reduced cost under which column generation stops (ten times the master LP's
#: feasibility tolerance, since the master's duals are only that accurate)
OPTIMALITY_TOL = 1e-9
MAX_COLUMNS = 200
#: penalty multipliers tried (times max b / min positive fraction) to find a feasible column
PENALTY_STEPS = (1.0, 1e2, 1e4, 1e6)


@dataclass
class Column:
    """One deterministic policy: its exact evaluation and occupations."""

    policy: Policy
    evaluation: Evaluation
    occupation: np.ndarray  # (R,)


@dataclass
class ConstrainedSolution:
    """Outcome of :func:`solve_constrained`."""

    policy: Policy
    rho: np.ndarray
    value: float
    multipliers: list[float]
    columns: int
    pricing_iterations: int


def _column(chain: ControlledChain, policy: Policy, evaluation: Evaluation) -> Column:
    return Column(policy, evaluation, np.asarray(chain.occupation(policy, evaluation.rho)))


def _price(chain: ControlledChain, mu: np.ndarray, start: Policy) -> tuple[Column, float, int]:
    """Optimal policy for the Lagrangian reward; its column, Lagrangian value, PI steps."""
    res = policy_iteration(chain, start, reward=chain.lagrangian(mu), ignore_constraints=True)
    ev = chain.evaluate(res.policy, solver=res.solver)  # the true reward, same factorisation
    return _column(chain, res.policy, ev), res.evaluation.value, res.iterations


def _master(columns: list[Column], gamma: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Weights p, multipliers mu >= 0 and sigma of the master LP (see the module docstring);
    objective and occupation rows scaled to O(1) for HiGHS's tolerances."""
    K, R = len(columns), gamma.size
    J = np.array([c.evaluation.value for c in columns])
    scale = max(float(np.abs(J).max()), 1e-300)
    occ = np.stack([c.occupation for c in columns], axis=1) / gamma[:, None]  # (R, K)
    h = quiet_highs()
    for name in ("primal_feasibility_tolerance", "dual_feasibility_tolerance"):
        h.setOptionValue(name, FEASIBILITY_TOL)
    A = np.vstack([occ, np.ones((1, K))])
    pass_columnwise(h, sp.csc_matrix(A), -J / scale, np.concatenate([np.full(R, -np.inf), [1.0]]),
                    np.concatenate([np.ones(R), [1.0]]))
    h.run()
    status = h.modelStatusToString(h.getModelStatus()).lower()
    if status != "optimal":
        raise DensnavError(f"chain: the occupation master problem ended {status!r}")
    sol = h.getSolution()
    p = np.maximum(np.asarray(sol.col_value), 0.0)
    duals = np.asarray(sol.row_dual)
    mu = np.maximum(-duals[:R], 0.0) * scale / gamma
    sigma = -float(duals[R]) * scale
    return p / p.sum(), mu, sigma


def _feasible_column(chain: ControlledChain, start: Policy, gamma: np.ndarray,
                     mu0: np.ndarray | None = None) -> tuple[Column, int]:
    """A column meeting every occupation bound, by policy iteration on growing penalties
    (from ``mu0``, a coarser level's multipliers, when given); also the PI steps spent."""
    top = max(float(np.abs(chain.reward).max()), 1e-300)
    col, steps = None, 0
    trials = ([mu0 * f for f in (1.0, 2.0, 8.0)] if mu0 is not None and np.any(mu0 > 0) else [])
    trials += [np.full(gamma.size, f * top / chain.discount) for f in PENALTY_STEPS]
    for mu in trials:
        col, _, k = _price(chain, np.asarray(mu, dtype=float), start)
        steps += k
        if np.all(col.occupation <= gamma * (1 + 1e-12)):
            return col, steps
        start = col.policy
    worst = [f"{c.name}: {o:.3g} > gamma {c.gamma:g}" for c, o in
             zip(chain.constraints, col.occupation, strict=True) if o > c.gamma]
    raise DensnavError("chain: the occupation bounds cannot be met (the most cautious policy "
                       f"found still gives {'; '.join(worst)})")


def _mixture(chain: ControlledChain, columns: list[Column], p: np.ndarray
             ) -> tuple[Policy, np.ndarray]:
    """The stationary policy realising ``sum_k p_k rho_k`` (see the module docstring)."""
    rhos = [np.nan_to_num(c.evaluation.rho) for c in columns]
    rho = sum(pk * r for pk, r in zip(p, rhos, strict=True))
    Y = sum(pk * r[:, None] * c.policy.weights for pk, r, c in zip(p, rhos, columns,
                                                                   strict=True))
    best = columns[int(np.argmax(p))].policy.weights
    W = np.where(rho[:, None] > 0, Y / np.where(rho > 0, rho, 1.0)[:, None], best)
    return Policy(W), np.where(chain.live, rho, np.nan)


def solve_constrained(chain: ControlledChain, start: Policy,
                      multipliers: list[float] | None = None) -> ConstrainedSolution:
    """Exact optimum of the chain with occupation rows (see the module docstring); a coarser
    level's ``multipliers`` shorten the search for the first feasible column."""
    gamma = np.array([c.gamma for c in chain.constraints])
    first, _, steps = _price(chain, np.zeros(gamma.size), start)
    if np.all(first.occupation <= gamma):
        return ConstrainedSolution(first.policy, first.evaluation.rho, first.evaluation.value,
                                   [0.0] * gamma.size, 1, steps)
    mu0 = None if multipliers is None else np.asarray(multipliers, dtype=float)
    feasible, k = _feasible_column(chain, first.policy, gamma, mu0)
    steps += k
    columns = [first, feasible]
    for _ in range(MAX_COLUMNS):
        p, mu, sigma = _master(columns, gamma)
        best = columns[int(np.argmax(p))]
        col, lagrangian, k = _price(chain, mu, best.policy)
        steps += k
        known = any(np.array_equal(col.policy.indices(), c.policy.indices()) for c in columns)
        if known or lagrangian <= sigma + OPTIMALITY_TOL * max(abs(sigma), 1.0):
            policy, rho = _mixture(chain, columns, p)
            value = float(sum(pk * c.evaluation.value for pk, c in zip(p, columns,
                                                                       strict=True)))
            return ConstrainedSolution(policy, rho, value, mu.tolist(), len(columns), steps)
        columns.append(col)
    raise DensnavError(f"chain: column generation did not settle in {MAX_COLUMNS} columns")
