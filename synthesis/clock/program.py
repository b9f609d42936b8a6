"""Backward dynamic programming over the time-expanded chain: the exact clock program.

The chain of :mod:`synthesis.chain` is a continuous-time Markov chain on the cells with rates
``Q_a``. With a clock in the state, the objective ``int_0^inf sum_i w_i(t) b_i(x_t) dt`` is
no longer a stationary discounted one, and its optimal feedback depends on t. The program is
solved on the *time-discretised* chain with deterministic steps ``delta``: from cell i under
action a the chain jumps to neighbour j with probability ``delta r_ij(a)`` and stays with the
rest (uniformisation; ``delta <= 1 / max_ia sum_j r_ij(a)`` keeps the rows stochastic). Its
value function obeys the Bellman recursion, backwards from the tail value ``V_K``,

    V_k = V_{k+1} + delta max_a (r_k + Q_a V_{k+1})       r_k = sum_i w_i(t_k + delta/2) b_i,

which is exact for that chain (no policy iteration, one sweep), monotone, and converges to the
continuous-time chain's value as ``delta -> 0`` (Kushner and Dupuis, ch. 12). The deterministic
steps matter: the deadline is a constraint at one exact time (an exponential clock, i.e. an
implicit step, would spread the time at level k by ``sqrt(k) delta``).

Penalties (the Lagrangian of linear occupancy constraints): ``penalty_k`` (N,) is subtracted
from the reward at step k (moving sets: ``mu`` per unit time on their cells) and ``terminal``
from ``V_K`` (the deadline: ``mu`` on the cells outside the ball). Alongside V the recursion
evaluates, under the same policy, the expected penalised time ``O`` and the terminal penalty's
expectation ``P``, so the objective alone is ``V + O + P`` and the constraints' chain values
are reported exactly. The policy is recorded as change events (step, cell, action): cells keep
their action between events, so the record is small (ties keep the later action, as policy
iteration does).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from synthesis.chain.chain import ControlledChain

#: improvement an action needs to replace the current one (relative to max |V| x max rate)
IMPROVEMENT_TOL = 1e-10


@dataclass
class ClockSolution:
    """What the backward sweep returns.

    Attributes
    ----------
    V0, O0, P0
        (N,) penalised value, expected penalised time (moving sets) and expected terminal
        penalty at t = 0.
    base
        (N,) action of every cell in the first step.
    event_steps, event_cells, event_actions
        (E,) the policy's changes: from step ``event_steps[e]`` on, cell ``event_cells[e]``
        takes ``event_actions[e]``.
    delta
        The step.
    n_steps
        K.
    """

    V0: np.ndarray
    O0: np.ndarray
    P0: np.ndarray
    base: np.ndarray
    event_steps: np.ndarray
    event_cells: np.ndarray
    event_actions: np.ndarray
    delta: float
    n_steps: int


class StepOperator:
    """``Q_a V`` for every atom of every input as one sparse product.

    The rates are separable in the inputs, so ``Q_a V = fixed V + sum_j Q_j(a_j) V``; the
    matrix stacks the fixed part (N rows) and, per input j, one row per cell and atom
    (N K_j rows), each ``sum_s r (e_target - e_cell)``. The best joint action is the best atom
    per input where the admissible actions are a product of per-input sets; on the cells where
    a held-control mask couples the inputs (``chain.action_mask``) it is found jointly."""

    def __init__(self, chain: ControlledChain) -> None:
        n = chain.grid.n_cells
        self.n = n
        self.shape = chain.action_shape
        nb = chain.neighbours
        blocks = [_difference_rows(np.where(chain.live[:, None], chain.fixed, 0.0)[:, None, :],
                                   nb)]
        self.offsets, self.slices = [], []
        A = chain.allowed & chain.live[:, None]
        W = A.reshape(n, *self.shape)
        start = n
        for j, inp in enumerate(chain.rates.inputs):
            blocks.append(_difference_rows(inp.rates, nb[:, inp.slots]))
            axes = tuple(a + 1 for a in range(len(self.shape)) if a != j)
            ok = W.any(axis=axes) if axes else W
            self.offsets.append(np.where(ok | ~chain.live[:, None], 0.0, -np.inf))
            self.slices.append(slice(start, start + n * inp.n_atoms))
            start += n * inp.n_atoms
        self.M = sp.vstack(blocks).tocsr()
        joint_ok = _joint_offsets(self.offsets)
        coupled = chain.live & np.any((joint_ok == 0.0) & ~A, axis=1)
        self.coupled = np.flatnonzero(coupled)
        self.coupled_offset = np.where(A[self.coupled], 0.0, -np.inf)

    def products(self, Z: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """For the columns of Z (N, c): the fixed part (N, c) and per input (N, K_j, c)."""
        Y = self.M @ Z
        return Y[:self.n], [Y[s].reshape(self.n, -1, Z.shape[1]) for s in self.slices]

    def choose(self, parts: list[np.ndarray], current: list[np.ndarray], tol: float
               ) -> list[np.ndarray]:
        """Per input the atom of the best admissible action for the first column (ties keep
        ``current``)."""
        rows = np.arange(self.n)
        out = []
        for s, off, cur in zip(parts, self.offsets, current, strict=True):
            S = s[:, :, 0] + off
            best = np.argmax(S, axis=1)
            keep = S[rows, cur] >= S[rows, best] - tol
            out.append(np.where(keep, cur, best))
        if self.coupled.size:
            c = self.coupled
            J = _joint_offsets([p[c, :, 0] for p in parts]) + self.coupled_offset
            cur = np.ravel_multi_index(tuple(x[c] for x in current), self.shape)
            best = np.argmax(J, axis=1)
            r = np.arange(c.size)
            act = np.where(J[r, cur] >= J[r, best] - tol, cur, best)
            for j, k in enumerate(np.unravel_index(act, self.shape)):
                out[j][c] = k
        return out


def _difference_rows(rates: np.ndarray, nb: np.ndarray) -> sp.csr_matrix:
    """(N K, N) rows ``sum_s rates[n, k, s] (e_nb[n, s] - e_n)`` (faces of the box: none)."""
    N, K, S = rates.shape
    rows = np.arange(N * K)
    cell = np.repeat(np.arange(N), K)
    R = rates.reshape(N * K, S)
    tgt = np.repeat(nb, K, axis=0)
    ok = (tgt >= 0) & (R > 0)
    r_i = np.concatenate([np.broadcast_to(rows[:, None], R.shape)[ok], rows])
    c_i = np.concatenate([tgt[ok], cell])
    v = np.concatenate([R[ok], -np.where(ok, R, 0.0).sum(axis=1)])
    return sp.csr_matrix((v, (r_i, c_i)), shape=(N * K, N))


def _joint_offsets(parts: list[np.ndarray]) -> np.ndarray:
    """(N, prod K_j) sums of per-input (N, K_j) values over joint actions (C order)."""
    total = parts[0]
    for p in parts[1:]:
        total = (total[:, :, None] + p[:, None, :]).reshape(p.shape[0], -1)
    return total


def backward_sweep(chain: ControlledChain, *, n_steps: int, delta: float,
                   reward: Callable[[int], np.ndarray], terminal_value: np.ndarray,
                   terminal_action: np.ndarray,
                   penalty: Callable[[int], np.ndarray | None] | None = None,
                   terminal_penalty: np.ndarray | None = None) -> ClockSolution:
    """The Bellman recursion of the module docstring, from step ``n_steps - 1`` down to 0.

    Parameters
    ----------
    chain
        The (static) controlled chain: rates, admissible actions, viable cells.
    n_steps, delta
        K steps of length delta (``delta <= 1 / chain.rates.max_rate()``).
    reward
        ``reward(k) -> (N,)`` the reward rate on step k (objective only).
    terminal_value, terminal_action
        (N,) V_K (objective only) and the action the tail policy takes.
    penalty
        ``penalty(k) -> (N,)`` or None: the penalty rate on step k.
    terminal_penalty
        (N,) penalty at the last step's end (None: none).
    """
    op = StepOperator(chain)
    live = chain.live
    N = live.size
    # columns: penalised value V, then the expected terminal penalty P and the expected
    # penalised time O when there are such penalties
    P0 = None if terminal_penalty is None else np.asarray(terminal_penalty, dtype=float)
    cols = [np.asarray(terminal_value, dtype=float) - (0.0 if P0 is None else P0)]
    ip = io = None
    if P0 is not None:
        ip = len(cols)
        cols.append(P0)
    if penalty is not None:
        io = len(cols)
        cols.append(np.zeros(N))
    Z = np.where(live[:, None], np.stack(cols, axis=1), 0.0)
    livef = live[:, None].astype(float)
    current = list(np.unravel_index(np.asarray(terminal_action, dtype=np.int64), op.shape))
    max_rate = chain.rates.max_rate()
    steps, cells, actions = [], [], []
    base = [np.arange(N) * inp.n_atoms for inp in chain.rates.inputs]
    for k in range(n_steps - 1, -1, -1):
        fixed, parts = op.products(Z)
        tol = IMPROVEMENT_TOL * max(float(np.max(np.abs(Z[:, 0]))), 1.0) * max_rate
        atoms = op.choose(parts, current, tol)
        step = fixed
        for p, a, b in zip(parts, atoms, base, strict=True):
            step += p.reshape(-1, Z.shape[1])[b + a]
        step[:, 0] += reward(k)
        if io is not None:
            pen = penalty(k)
            step[:, 0] -= pen
            step[:, io] += pen
        step *= livef
        Z += delta * step
        diff = atoms[0] != current[0]
        for a, c in zip(atoms[1:], current[1:], strict=True):
            diff |= a != c
        changed = np.flatnonzero(diff & live)
        if k < n_steps - 1 and changed.size:
            # the action ``current`` starts at step k + 1 on these cells
            steps.append(np.full(changed.size, k + 1, dtype=np.int64))
            cells.append(changed)
            actions.append(np.ravel_multi_index(tuple(c[changed] for c in current), op.shape))
        current = atoms

    def column(i: int | None) -> np.ndarray:
        return np.where(live, 0.0 if i is None else Z[:, i], np.nan)

    def cat(xs: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(xs) if xs else np.zeros(0, dtype=np.int64)

    return ClockSolution(column(0), column(io), column(ip),
                         np.ravel_multi_index(tuple(current), op.shape),
                         cat(steps), cat(cells), cat(actions), delta, n_steps)
