"""The occupancy LP of the controlled chain, assembled as flat sparse matrices for HiGHS.

Variables: ``y_ia >= 0``, the discounted occupancy of viable cell i spent with admissible
action a (``rho_i = sum_a y_ia``). Rows (``docs/markov-chain.md``):

* balance, per viable cell i (the chain's discounted Kolmogorov equation, Theorem 1 with
  K = 1): ``sum_a y_ia (lambda + out_a(i)) - sum_neighbours in(i) = d_i``, with
  ``out_a = fixed + sum_j rate(atom a_j)``;
* occupation, per probabilistic unsafe set: ``sum_ia frac_i y_ia <= gamma`` (eq. 9).

The objective maximises ``sum_ia b_i y_ia``. The LP goes to HiGHS through ``highspy`` as
column-wise arrays, with no modelling layer, scaled to unit initial mass and unit largest
reward. A deterministic policy gives a basis (its actions basic, the occupation slacks basic):
primal feasible, and dual feasible for the optimal policy when no occupation row binds.
"""

from __future__ import annotations

from dataclasses import dataclass

import highspy
import numpy as np
import scipy.sparse as sp

from densnav_data.errors import DensnavError
from synthesis.chain.chain import ControlledChain, Policy
from synthesis.chain.iteration import greedy
from synthesis.lp_solvers import quiet_highs

#: HiGHS simplex strategies used (HiGHS option ``simplex_strategy``)
DUAL_SIMPLEX, PRIMAL_SIMPLEX = 1, 4
#: HiGHS primal and dual feasibility tolerance (the LP is scaled to unit initial mass and
#: unit largest reward, so this is relative)
FEASIBILITY_TOL = 1e-10
#: occupancy below this fraction of the largest counts as zero when recovering the policy
RHO_ZERO = 1e-14


@dataclass
class OccupancyLP:
    """The assembled LP: ``min c.z`` s.t. ``row_lo <= A z <= row_hi``, ``z >= 0``."""

    A: sp.csc_matrix
    c: np.ndarray
    row_lo: np.ndarray
    row_hi: np.ndarray
    n_live: int
    cell: np.ndarray  # (C,) live position of each column
    action: np.ndarray  # (C,) flat action of each column
    mass_scale: float  # rows and columns are in units of the initial mass ...
    reward_scale: float  # ... and the objective in units of the largest reward

    @property
    def n_columns(self) -> int:
        return self.A.shape[1]

    @property
    def n_rows(self) -> int:
        return self.A.shape[0]


@dataclass
class LPSolution:
    """Outcome of :func:`solve_occupancy_lp`."""

    status: str
    objective: float
    policy: Policy
    rho: np.ndarray
    V: np.ndarray
    iterations: int
    warm_started: bool
    multipliers: list[float]


def build_occupancy_lp(chain: ControlledChain) -> OccupancyLP:
    """Assemble the LP of ``chain`` (see the module docstring)."""
    L = chain.live_cells.size
    live = chain.live_cells
    ci, ca = np.nonzero(chain.allowed[live])  # columns: (live position, action)
    C = ci.size
    cells = live[ci]
    R = chain.fixed[cells].copy()  # (C, 2n) out-rates of each column's action
    for inp, k in zip(chain.rates.inputs, chain.action_atoms(ca), strict=True):
        if inp.slots.size:
            R[:, inp.slots] += inp.rates[cells, k]
    nb = chain.neighbours[cells]
    col = np.arange(C)
    r_c, r_s = np.nonzero(R > 0)
    rows = [ci, chain.position[nb[r_c, r_s]]]
    cols = [col, col[r_c]]
    vals = [chain.discount + R.sum(axis=1), -R[r_c, r_s]]
    n_occ = len(chain.constraints)
    for r, con in enumerate(chain.constraints):
        w = con.weights[cells, ca]
        k = np.flatnonzero(w > 0)
        rows.append(np.full(k.size, L + r))
        cols.append(k)
        vals.append(w[k])
    A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(L + n_occ, C))
    mass = max(float(chain.initial[live].sum()), 1e-300)
    top = max(float(np.abs(chain.reward[live]).max(initial=0.0)), 1e-300)
    c = -chain.reward[cells] / top
    d = chain.initial[live] / mass
    gamma = np.array([con.gamma for con in chain.constraints]) / mass
    row_lo = np.concatenate([d, np.full(n_occ, -np.inf)])
    row_hi = np.concatenate([d, gamma])
    return OccupancyLP(A, c, row_lo, row_hi, L, ci, ca, mass, top)


def pass_columnwise(h: highspy.Highs, A: sp.csc_matrix, c: np.ndarray, row_lo: np.ndarray,
                    row_hi: np.ndarray) -> None:
    """Hand ``min c.z`` s.t. ``row_lo <= A z <= row_hi``, ``z >= 0`` to HiGHS (no copy
    through a modelling layer; infinite bounds as HiGHS's infinity)."""
    A = sp.csc_matrix(A)
    inf = highspy.kHighsInf
    model = highspy.HighsLp()
    model.num_col_, model.num_row_ = A.shape[1], A.shape[0]
    model.col_cost_ = np.asarray(c, dtype=float)
    model.col_lower_ = np.zeros(A.shape[1])
    model.col_upper_ = np.full(A.shape[1], inf)
    model.row_lower_ = np.where(np.isfinite(row_lo), row_lo, -inf)
    model.row_upper_ = np.where(np.isfinite(row_hi), row_hi, inf)
    model.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    model.a_matrix_.start_ = A.indptr.astype(np.int32)
    model.a_matrix_.index_ = A.indices.astype(np.int32)
    model.a_matrix_.value_ = A.data.astype(float)
    model.a_matrix_.num_col_, model.a_matrix_.num_row_ = A.shape[1], A.shape[0]
    h.passModel(model)


def basis_of(lp: OccupancyLP, chain: ControlledChain, policy: Policy) -> highspy.HighsBasis:
    """The simplex basis of a deterministic policy (see the module docstring)."""
    B, N = highspy.HighsBasisStatus.kBasic, highspy.HighsBasisStatus.kLower
    chosen = policy.indices()[chain.live_cells[lp.cell]] == lp.action
    col = np.where(chosen, int(B), int(N))
    row = np.full(lp.n_rows, int(N))
    row[lp.n_live:] = int(B)
    basis = highspy.HighsBasis()
    basis.col_status = [highspy.HighsBasisStatus(v) for v in col]
    basis.row_status = [highspy.HighsBasisStatus(v) for v in row]
    return basis


def solve_occupancy_lp(chain: ControlledChain, *, warm: Policy | None = None,
                       solver: str = "simplex", lp: OccupancyLP | None = None) -> LPSolution:
    """Solve the occupancy LP with HiGHS and recover the policy on every cell.

    Parameters
    ----------
    chain
        The controlled chain.
    warm
        A deterministic policy whose basis starts the simplex method.
    solver
        ``"simplex"`` (HiGHS dual simplex, or primal from a feasible warm basis) or ``"ipm"``
        (interior point with crossover to a vertex).
    lp
        The assembled LP (built if not given).
    """
    lp = build_occupancy_lp(chain) if lp is None else lp
    h = quiet_highs()
    for name in ("primal_feasibility_tolerance", "dual_feasibility_tolerance"):
        h.setOptionValue(name, FEASIBILITY_TOL)
    h.setOptionValue("solver", "ipm" if solver == "ipm" else "simplex")
    if solver == "ipm":
        h.setOptionValue("run_crossover", "on")
    pass_columnwise(h, lp.A, lp.c, lp.row_lo, lp.row_hi)
    warm_started = False
    if warm is not None and solver == "simplex":
        h.setOptionValue("presolve", "off")
        strategy = DUAL_SIMPLEX if chain.constraints else PRIMAL_SIMPLEX
        h.setOptionValue("simplex_strategy", strategy)
        h.setBasis(basis_of(lp, chain, warm))
        warm_started = True
    h.run()
    status = h.modelStatusToString(h.getModelStatus()).lower()
    if status != "optimal":
        raise DensnavError(f"chain: the occupancy LP ended {status!r}"
                           + (" (the occupation bounds cannot be met)"
                              if "infeasible" in status else ""))
    sol = h.getSolution()
    z = np.asarray(sol.col_value)
    duals = np.asarray(sol.row_dual)
    info = h.getInfo()
    iters = int(info.simplex_iteration_count) + int(info.ipm_iteration_count)
    N, L = chain.grid.n_cells, lp.n_live
    y = np.maximum(z, 0.0)
    rho = np.full(N, np.nan)
    rho[chain.live_cells] = np.bincount(lp.cell, weights=y, minlength=L) * lp.mass_scale
    V = np.full(N, np.nan)
    V[chain.live_cells] = -duals[:L] * lp.reward_scale
    objective = float(-lp.c @ z) * lp.mass_scale * lp.reward_scale
    mu = [max(0.0, -float(v)) * lp.reward_scale for v in duals[L:]]
    return LPSolution("optimal", objective, _recover_policy(chain, lp, z, V), rho, V, iters,
                      warm_started, mu)


def _recover_policy(chain: ControlledChain, lp: OccupancyLP, z: np.ndarray, V: np.ndarray
                    ) -> Policy:
    """Action weights y / rho where rho > 0; the greedy policy of V elsewhere."""
    y = np.maximum(z, 0.0)
    Y = np.zeros((lp.n_live, chain.n_actions))
    np.add.at(Y, (lp.cell, lp.action), y)
    rho = Y.sum(axis=1)
    has = rho > RHO_ZERO * max(float(rho.max(initial=0.0)), 1e-300)
    W = greedy(chain, V).weights.copy()
    W[chain.live_cells[has]] = Y[has] / rho[has, None]
    return Policy(W)
