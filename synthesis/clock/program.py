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
        self.n, self.shape = n, chain.action_shape
        m, K = len(self.shape), max(self.shape)
        self.m, self.K = m, K
        nb = chain.neighbours
        fixed = np.where(chain.live[:, None], chain.fixed, 0.0)
        self.has_fixed = bool(np.any(fixed > 0))
        blocks = [_difference_rows(fixed[:, None, :], nb)] if self.has_fixed else []
        A = chain.allowed & chain.live[:, None]
        W = A.reshape(n, *self.shape)
        self.offset = np.full((m, n, K), -np.inf)
        for j, inp in enumerate(chain.rates.inputs):
            rates = np.zeros((n, K, inp.rates.shape[2]))  # atoms padded to K across inputs
            rates[:, :inp.n_atoms] = inp.rates
            blocks.append(_difference_rows(rates, nb[:, inp.slots]))
            axes = tuple(a + 1 for a in range(m) if a != j)
            ok = W.any(axis=axes) if axes else W
            self.offset[j, :, :inp.n_atoms] = np.where(ok | ~chain.live[:, None], 0.0, -np.inf)
        self.M = sp.vstack(blocks).tocsr()
        self.rows = np.arange(n)
        self.flat = (np.arange(m)[:, None] * n + self.rows[None, :]) * K  # (m, N)
        joint_ok = _joint_offsets([self.offset[j, :, :k] for j, k in enumerate(self.shape)])
        coupled = chain.live & np.any((joint_ok == 0.0) & ~A, axis=1)
        self.coupled = np.flatnonzero(coupled)
        self.coupled_offset = np.where(A[self.coupled], 0.0, -np.inf)

    def products(self, Z: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
        """For the columns of Z (N, c): the fixed part (N, c) (None without one) and the
        inputs' parts (m, N, K, c)."""
        Y = self.M @ Z
        n0 = self.n if self.has_fixed else 0
        return (Y[:n0] if self.has_fixed else None,
                Y[n0:].reshape(self.m, self.n, self.K, Z.shape[1]))

    def choose(self, parts: np.ndarray, current: np.ndarray, tol: float
               ) -> tuple[np.ndarray, np.ndarray]:
        """(m, N) per input the atom of the best admissible action for the first column (ties
        keep ``current``), and (N,) that action's ``Q_a Z[:, 0]`` (a loop over the few atoms:
        cheaper than an argmax along a short axis)."""
        S = parts[..., 0] + self.offset  # (m, N, K)
        top = S[:, :, 0].copy()
        best = np.zeros(current.shape, dtype=np.int64)
        at_cur = S[:, :, 0].copy()
        for k in range(1, self.K):
            better = S[:, :, k] > top
            top = np.where(better, S[:, :, k], top)
            best[better] = k
            mine = current == k
            at_cur[mine] = S[:, :, k][mine]
        keep = at_cur >= top - tol
        out = np.where(keep, current, best)
        value = np.where(keep, at_cur, top)
        if self.coupled.size:
            c = self.coupled
            J = _joint_offsets([parts[j, c, :k, 0] for j, k in enumerate(self.shape)])
            J = J + self.coupled_offset
            cur = np.ravel_multi_index(tuple(current[:, c]), self.shape)
            best_c = np.argmax(J, axis=1)
            r = np.arange(c.size)
            act = np.where(J[r, cur] >= J[r, best_c] - tol, cur, best_c)
            out[:, c] = np.stack(np.unravel_index(act, self.shape))
            value[:, c] = 0.0
            value[0, c] = J[r, np.ravel_multi_index(tuple(out[:, c]), self.shape)]
        return out, value.sum(axis=0)

    def gather(self, parts: np.ndarray, atoms: np.ndarray, column: int) -> np.ndarray:
        """(N,) the inputs' parts of ``column`` summed under ``atoms`` (m, N)."""
        return parts[..., column].reshape(-1)[self.flat + atoms].sum(axis=0)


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
                   terminal_penalty: np.ndarray | None = None,
                   value_scale: float = 1.0) -> ClockSolution:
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
    value_scale
        The size of the objective's values (not the penalties'): ties are decided relative
        to it (a tolerance relative to the penalised values would be the penalty's size and
        leave the robot parked a few cells from the objective's peak).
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
    current = np.stack(np.unravel_index(np.asarray(terminal_action, dtype=np.int64),
                                        op.shape))
    max_rate = chain.rates.max_rate()
    steps, cells, actions = [], [], []
    all_live = bool(live.all())
    for k in range(n_steps - 1, -1, -1):
        fixed, parts = op.products(Z)
        tol = IMPROVEMENT_TOL * max(value_scale, 1e-300) * max_rate
        atoms, value = op.choose(parts, current, tol)
        step = np.empty_like(Z)
        step[:, 0] = value
        for c in range(1, Z.shape[1]):
            step[:, c] = op.gather(parts, atoms, c)
        if fixed is not None:
            step += fixed
        step[:, 0] += reward(k)
        if io is not None:
            pen = penalty(k)
            step[:, 0] -= pen
            step[:, io] += pen
        if not all_live:
            step *= livef
        Z += delta * step
        changed = np.flatnonzero((atoms != current).any(axis=0) & live)
        if k < n_steps - 1 and changed.size:
            # the action ``current`` starts at step k + 1 on these cells
            steps.append(np.full(changed.size, k + 1, dtype=np.int64))
            cells.append(changed)
            actions.append(np.ravel_multi_index(tuple(current[:, changed]), op.shape))
        current = atoms

    def column(i: int | None) -> np.ndarray:
        return np.where(live, 0.0 if i is None else Z[:, i], np.nan)

    def cat(xs: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(xs) if xs else np.zeros(0, dtype=np.int64)

    return ClockSolution(column(0), column(io), column(ip),
                         np.ravel_multi_index(tuple(current), op.shape),
                         cat(steps), cat(cells), cat(actions), delta, n_steps)
