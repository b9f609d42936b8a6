"""The controlled Markov chain on the cells, its admissible actions, and exact policy evaluation.

A :class:`ControlledChain` holds what the occupancy program and policy iteration share: the
rates (:mod:`synthesis.chain.rates`), the discount ``lambda``, the reward ``b_i`` (cell averages
of the objective's basis), the initial mass ``d_i`` of each cell (delta_0 integrated over it),
the occupation constraints (probabilistic unsafe sets) and which cells and actions are
admissible. An **action** is a joint atom: one atom per input (flat index in C order over the
inputs' atom counts); its rates are the fixed rates plus each input's atom rates.

* cells touching a hard unsafe set are blocked;
* an atom is forbidden in a cell if it moves mass through a box face or into a blocked cell;
  an optional per-cell action mask (``action_mask``) forbids more (held controls whose sweep
  over one control period reaches a hard set, see :mod:`synthesis.chain.build`);
* a cell is not viable if it has no admissible action or a control-independent (drift) rate
  moves its mass into a blocked cell; non-viable cells are blocked in turn, to a fixed point.
  Control-independent rates through a box face are dropped (the face reflects) and counted,
  and an input's *minor* rates through a box face are dropped too (its flux along an axis
  another input is principal for: a fitted model's small cross terms, 1e-4 m/s on the flow
  robot, would otherwise forbid every control that cancels an outward drift at a corner and,
  cell by cell, make half the box non-viable). The box is the model's domain, not an obstacle.
* for a robot with inertia (``braking``, :mod:`synthesis.chain.braking`) hard-set viability is
  deterministic instead: the cells the brakes cannot stop before a hard set are not viable,
  and drift into a non-viable cell is reflected rather than spreading non-viability (its
  occupancy-weighted rate ``braked_rate`` is reported).

A policy gives each cell weights over the actions (a row summing to 1). Its value function
and occupancy are one sparse solve each: ``(lambda I - Q) V = b`` and
``(lambda I - Q)^T rho = d`` on the viable cells.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from densnav_data.errors import DensnavError
from synthesis.chain.braking import Brakes
from synthesis.chain.grid import CellGrid
from synthesis.chain.linalg import ChainSolver
from synthesis.chain.rates import RATE_TOL, UpwindRates


@dataclass
class OccupationConstraint:
    """``sum_ia weights_ia y_ia <= gamma``: eq. (9) for one unsafe set. ``weights_ia`` is the
    fraction of cell i inside the set, or, for a sampled controller near the set, the fraction
    of the sweep of action a over one held period that lies inside (``y_ia`` is the occupancy
    of cell i spent with action a)."""

    name: str
    weights: np.ndarray  # (N, A)
    gamma: float


@dataclass
class Policy:
    """Action weights per cell: (N, A), rows summing to 1 on viable cells."""

    weights: np.ndarray

    @classmethod
    def from_indices(cls, index: np.ndarray, n_actions: int) -> Policy:
        """The deterministic policy taking action ``index[i]`` in cell i."""
        W = np.zeros((index.shape[0], n_actions))
        W[np.arange(index.shape[0]), index] = 1.0
        return cls(W)

    def indices(self) -> np.ndarray:
        """The most weighted action per cell."""
        return np.argmax(self.weights, axis=1)

    def is_deterministic(self, tol: float = 1e-9) -> bool:
        return bool(np.all(self.weights.max(axis=1) >= 1.0 - tol))


@dataclass
class Evaluation:
    """Exact value function V, occupancy rho (both (N,), NaN on blocked cells) and value."""

    V: np.ndarray
    rho: np.ndarray
    value: float


@dataclass
class ControlledChain:
    """See the module docstring."""

    rates: UpwindRates
    discount: float
    reward: np.ndarray
    initial: np.ndarray
    blocked: np.ndarray
    constraints: list[OccupationConstraint] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    action_mask: np.ndarray | None = None
    hold_zone: np.ndarray | None = None  # cells whose actions the hold restricts
    blocked_by: list[tuple[str, np.ndarray]] = field(default_factory=list)  # (set, its cells)
    braking: np.ndarray | None = None  # (N,) cells the brakes cannot keep off a hard set
    brakes: Brakes | None = None  # a robot with inertia's braking law (decided ``braking``)

    def __post_init__(self) -> None:
        if not self.discount > 0:
            raise DensnavError(f"chain: the discount rate must be > 0, got {self.discount}")
        self.neighbours = self.grid.neighbours()
        self.action_shape = tuple(inp.n_atoms for inp in self.rates.inputs)
        self.live, self.allowed, self.fixed, self.reflected_faces = _admissible(
            self.rates, self.neighbours, np.asarray(self.blocked, dtype=bool), self.action_mask,
            self.braking)
        self.braked_rate = _braked_rates(self.fixed, self.neighbours, self.live,
                                         RATE_TOL * max(self.rates.max_rate(), 1e-300))
        self.live_cells = np.flatnonzero(self.live)
        self.position = np.full(self.grid.n_cells, -1, dtype=np.int64)
        self.position[self.live_cells] = np.arange(self.live_cells.size)
        stranded = float(self.initial[~self.live].sum())
        if stranded > 1e-12 * max(float(self.initial.sum()), 1e-300):
            cell = int(np.flatnonzero(~self.live & (self.initial > 0))[0])
            where = np.round(self.grid.centres(np.array([cell]))[0], 4).tolist()
            names = [name for name, cells in self.blocked_by if cells[cell]]
            braked = self.braking is not None and bool(self.braking[cell])
            why = (f"touch the hard set {names[0]!r}" if names else
                   "cannot brake before a hard set" if braked else
                   "cannot avoid a hard set or the box's faces")
            raise DensnavError(
                f"chain: delta_0 puts mass {stranded:.3g} of {float(self.initial.sum()):.3g} on "
                f"cells that {why} (first at {where}); refine the grid or move the set")

    @property
    def grid(self) -> CellGrid:
        return self.rates.grid

    @property
    def n_inputs(self) -> int:
        return self.rates.n_inputs

    @property
    def n_actions(self) -> int:
        return int(np.prod(self.action_shape))

    def marginals(self, policy: Policy) -> list[np.ndarray]:
        """Per input, the (N, K_j) weights of its atoms under ``policy``."""
        W = policy.weights.reshape(-1, *self.action_shape)
        axes = tuple(range(1, self.n_inputs + 1))
        return [W.sum(axis=tuple(a for a in axes if a != j + 1)) for j in range(self.n_inputs)]

    def action_atoms(self, action: np.ndarray) -> list[np.ndarray]:
        """Per input, the atom index of each flat action."""
        return list(np.unravel_index(action, self.action_shape))

    # ------------------------------------------------------------------ policies
    def out_rates(self, policy: Policy) -> np.ndarray:
        """(N, 2n) out-rates through every face under ``policy`` (the rates are separable in
        the inputs, so the atoms' marginal weights suffice)."""
        R = self.fixed.copy()
        for inp, W in zip(self.rates.inputs, self.marginals(policy), strict=True):
            if inp.slots.size:
                R[:, inp.slots] += np.einsum("nk,nks->ns", W, inp.rates)
        return R

    def controls(self, policy: Policy) -> np.ndarray:
        """(N, m) mean control per cell: the atoms averaged with the policy's weights."""
        return np.stack([np.einsum("nk,nk->n", W, inp.atoms)
                         for inp, W in zip(self.rates.inputs, self.marginals(policy),
                                           strict=True)], axis=1)

    def operator(self, policy: Policy) -> sp.csr_matrix:
        """``lambda I - Q`` on the viable cells (rows: from, columns: to)."""
        return self.operator_of_rates(self.out_rates(policy))

    def operator_of_rates(self, out_rates: np.ndarray) -> sp.csr_matrix:
        """``lambda I - Q`` on the viable cells for (N, 2n) out-rates per face slot."""
        R = out_rates[self.live_cells]
        nb = self.neighbours[self.live_cells]
        tgt = np.where(nb >= 0, self.position[np.maximum(nb, 0)], -1)
        keep = (R > 0) & (tgt >= 0)
        rows = np.broadcast_to(np.arange(self.live_cells.size)[:, None], R.shape)[keep]
        n = self.live_cells.size
        Q = sp.csr_matrix((R[keep], (rows, tgt[keep])), shape=(n, n))
        diag = self.discount + np.where(keep, R, 0.0).sum(axis=1)
        return (sp.diags(diag) - Q).tocsr()

    def lagrangian(self, multipliers: np.ndarray | list[float]) -> np.ndarray:
        """(N, A) reward ``b_i - sum_r mu_r weights_r,ia``."""
        R = np.broadcast_to(self.reward[:, None], (self.grid.n_cells, self.n_actions)).copy()
        for mu, con in zip(multipliers, self.constraints, strict=True):
            R -= mu * con.weights
        return R

    def policy_reward(self, policy: Policy, reward: np.ndarray | None = None) -> np.ndarray:
        """(N,) reward per cell under ``policy``: the chain's, or ``reward`` given per cell
        (N,) or per cell and action (N, A)."""
        if reward is None:
            return self.reward
        reward = np.asarray(reward, dtype=float)
        return reward if reward.ndim == 1 else np.einsum("na,na->n", policy.weights, reward)

    def solver(self, policy: Policy, hint: np.ndarray | None = None) -> ChainSolver:
        """The (factorised) operator ``lambda I - Q`` of ``policy`` on the viable cells;
        ``hint`` (N,) a previous value function, ordering the iterative solver's cells."""
        h = None if hint is None else np.asarray(hint, dtype=float)[self.live_cells]
        return ChainSolver(self.operator(policy), self.grid.n_dims, h)

    def evaluate(self, policy: Policy, *, V0: np.ndarray | None = None,
                 reward: np.ndarray | None = None, solver: ChainSolver | None = None
                 ) -> Evaluation:
        """Exact value function and occupancy of ``policy`` (one factorisation, two solves),
        for the chain's reward or ``reward`` (see :meth:`policy_reward`); ``solver`` reuses a
        factorisation of the same policy's operator."""
        S = solver if solver is not None else self.solver(policy)
        v = S.solve(self.policy_reward(policy, reward)[self.live_cells],
                    None if V0 is None else V0[self.live_cells])
        r = S.solve_transposed(self.initial[self.live_cells])
        V = np.full(self.grid.n_cells, np.nan)
        rho = np.full(self.grid.n_cells, np.nan)
        V[self.live_cells], rho[self.live_cells] = v, r
        return Evaluation(V, rho, float(self.initial[self.live_cells] @ v))

    def value_only(self, policy: Policy, *, V0: np.ndarray | None = None,
                   reward: np.ndarray | None = None, solver: ChainSolver | None = None
                   ) -> np.ndarray:
        """The value function of ``policy`` (one solve), NaN on blocked cells."""
        S = solver if solver is not None else self.solver(policy)
        v = S.solve(self.policy_reward(policy, reward)[self.live_cells],
                    None if V0 is None else V0[self.live_cells])
        V = np.full(self.grid.n_cells, np.nan)
        V[self.live_cells] = v
        return V

    def occupation(self, policy: Policy, rho: np.ndarray) -> list[float]:
        """``sum_ia weights_ia y_ia`` for every occupation constraint (``y = rho W``)."""
        r = np.nan_to_num(rho)
        return [float(r @ np.einsum("na,na->n", policy.weights, c.weights))
                for c in self.constraints]

    def recurrent_cells(self, policy: Policy) -> np.ndarray:
        """(N,) cells of the closed classes of ``policy``'s chain (strongly connected sets no
        transition leaves): where the chain stays once it arrives, i.e. where it parks."""
        A = self.operator(policy)
        G = (A - sp.diags(A.diagonal())).tocsr()
        n, labels = connected_components(G, directed=True, connection="strong")
        rows, cols = G.nonzero()
        leaves = np.zeros(n, dtype=bool)
        leaves[labels[rows][labels[rows] != labels[cols]]] = True
        out = np.zeros(self.grid.n_cells, dtype=bool)
        out[self.live_cells] = ~leaves[labels]
        return out

    def upper_bound(self) -> float:
        """The trivial bound ``(sum_i d_i) max_i b_i / lambda``."""
        return float(self.initial.sum() * self.reward[self.live].max() / self.discount)


def joint(per_input: list[np.ndarray]) -> np.ndarray:
    """(N, K_1 * ... * K_m) logical AND of per-input (N, K_j) masks."""
    out = per_input[0]
    for a in per_input[1:]:
        out = (out[:, :, None] & a[:, None, :]).reshape(out.shape[0], -1)
    return out


def _braked_rates(fixed: np.ndarray, neighbours: np.ndarray, live: np.ndarray, tol: float
                  ) -> np.ndarray:
    """(N,) the drift rate of each viable cell into non-viable cells: what the operator drops
    (reflects) at the edge of the braking-admissible set (zero without brakes)."""
    into = (neighbours >= 0) & ~live[np.maximum(neighbours, 0)] & (fixed > tol)
    return np.where(live, np.where(into, fixed, 0.0).sum(axis=1), 0.0)


def _admissible(rates: UpwindRates, neighbours: np.ndarray, blocked: np.ndarray,
                action_mask: np.ndarray | None, braking: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Viable cells, admissible actions (N, A) and the fixed rates with reflecting box faces
    (see the module docstring); also the number of reflected face rates.

    With ``braking`` (N,) (cells the brakes cannot keep off a hard set,
    :mod:`synthesis.chain.braking`) those cells are not viable, and drift into a non-viable
    cell is reflected instead of making the cell non-viable: the braking test has shown that
    the continuum robot can stop before the set from anywhere in the cell."""
    scale = max(rates.max_rate(), 1e-300)
    tol = RATE_TOL * scale
    outside = neighbours < 0
    fixed = np.where(outside, 0.0, rates.fixed)
    reflected = int(np.count_nonzero(outside & (rates.fixed > tol)))
    live = ~blocked if braking is None else ~blocked & ~np.asarray(braking, dtype=bool)
    while True:
        bad_target = outside | ~live[np.maximum(neighbours, 0)]
        ok = live.copy() if braking is not None else live & ~np.any(
            (fixed > tol) & bad_target & ~outside, axis=1)
        per_input = []
        for j, inp in enumerate(rates.inputs):
            bad = bad_target[:, inp.slots].copy()  # (N, S)
            minor = np.array([rates.principal[s // 2] != j for s in inp.slots], dtype=bool)
            if minor.any():
                bad[:, minor] &= ~outside[:, inp.slots[minor]]
            per_input.append(inp.valid & ~np.any((inp.rates > tol) & bad[:, None, :], axis=2))
        allowed = joint(per_input)
        if action_mask is not None:
            allowed &= action_mask
        ok &= allowed.any(axis=1)
        if np.array_equal(ok, live):
            return live, allowed, fixed, reflected
        live = ok
