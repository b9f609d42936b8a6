"""Policy iteration on the controlled chain: the exact method for problems with hard sets only.

Each step evaluates the current deterministic policy exactly (one sparse solve of
``(lambda I - Q) V = b``) and makes it greedy: per viable cell, the admissible action
maximising ``sum_faces rate(action) (V_target - V_cell)``; the rates are separable in the
inputs, so the score of a joint action is the sum of its atoms' scores. The current action is
kept unless another is better by more than a relative tolerance, so the iteration stops at a
policy greedy for its own value function, i.e. optimal (Howard's policy iteration terminates
on finite chains). Among equally good actions a first greedy step takes the one of least
effort (``sum_j |u_j| / u_max_j``), so flat stretches of V do not set the robot moving. The
number of steps is capped by a count, never by time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_edt

from densnav_data.errors import DensnavError
from synthesis.chain.chain import ControlledChain, Evaluation, Policy, joint
from synthesis.chain.linalg import ChainSolver

#: improvement (relative to max |V| x the largest rate) an action needs to replace another
IMPROVEMENT_TOL = 1e-10
MAX_ITERATIONS = 1_000


@dataclass
class IterationResult:
    """The optimal deterministic policy, its exact evaluation and the number of steps."""

    policy: Policy
    evaluation: Evaluation
    iterations: int
    solver: ChainSolver | None = None  # the final policy's factorised operator


def filled_values(chain: ControlledChain, V: np.ndarray) -> np.ndarray:
    """V with blocked cells set below every viable value, the lower the farther they lie from
    the viable cells, so that greedy steps lead out of blocked regions."""
    live = chain.live
    vals = V[live]
    lo, hi = (float(vals.min()), float(vals.max())) if vals.size else (0.0, 0.0)
    if live.all():
        return V.copy()
    depth = distance_transform_edt(~live.reshape(chain.grid.shape)).ravel()
    span = max(hi - lo, abs(hi), 1e-300)
    return np.where(live, V, lo - span * (1.0 + depth))


def action_scores(chain: ControlledChain, V: np.ndarray) -> np.ndarray:
    """(N, A) ``sum_faces rate (V_target - V_cell)`` of every action; -inf where it is not
    admissible (on blocked cells only the box faces count, so they can be left). On viable
    cells the faces into non-viable cells count for nothing, as in the operator (which drops
    those rates), so that the greedy step improves the value the evaluation computes."""
    Vf = filled_values(chain, V)
    live = chain.live
    total = None
    inward = []
    for inp in chain.rates.inputs:
        nb = chain.neighbours[:, inp.slots]
        # a viable cell's rates into non-viable cells are dropped by the operator (an allowed
        # action has them below the rate tolerance): they gain nothing, as in its evaluation
        into = np.where(live[:, None], (nb >= 0) & live[np.maximum(nb, 0)], nb >= 0)
        gain = np.where(into, Vf[np.maximum(nb, 0)] - Vf[:, None], 0.0)  # (N, S)
        s = np.einsum("nks,ns->nk", inp.rates, gain)
        total = s if total is None else (total[:, :, None] + s[:, None, :]).reshape(
            s.shape[0], -1)
        ok = inp.valid & ~np.any((inp.rates > 0) & (nb < 0)[:, None, :], axis=2)
        inward.append(ok | (inp.valid & ~ok.any(axis=1, keepdims=True)))
    assert total is not None
    mask = np.where(chain.live[:, None], chain.allowed, joint(inward))
    return np.where(mask, total, -np.inf)


def action_effort(chain: ControlledChain) -> np.ndarray:
    """(N, A) ``sum_j |u_j| / u_max_j`` of every action."""
    total = None
    for inp, um in zip(chain.rates.inputs, chain.rates.u_max, strict=True):
        e = np.abs(inp.atoms) / um
        total = e if total is None else (total[:, :, None] + e[:, None, :]).reshape(
            e.shape[0], -1)
    assert total is not None
    return total


def greedy(chain: ControlledChain, V: np.ndarray, current: Policy | None = None, *,
           frozen: np.ndarray | None = None, reward: np.ndarray | None = None) -> Policy:
    """The deterministic policy greedy for V: ties keep ``current``'s actions (and so do the
    ``frozen`` cells); without ``current``, ties go to the action of least effort. A reward
    per cell and action (N, A) adds to the actions' scores."""
    finite = V[np.isfinite(V)]
    scale = (float(np.abs(finite).max()) if finite.size else 1.0) * chain.rates.max_rate()
    tol = IMPROVEMENT_TOL * max(scale, 1e-300)
    S = action_scores(chain, V)
    if reward is not None and np.ndim(reward) == 2:
        S = S + reward
    rows = np.arange(S.shape[0])
    top = S.max(axis=1, keepdims=True)
    near = S >= top - tol
    effort = np.where(near, action_effort(chain), np.inf)
    best = np.argmin(effort, axis=1)
    if current is not None:
        cur = current.indices()
        stay = near[rows, cur]
        if frozen is not None:
            stay |= frozen
        best = np.where(stay, cur, best)
    return Policy.from_indices(best, chain.n_actions)


def policy_iteration(chain: ControlledChain, initial: Policy | None = None, *,
                     reward: np.ndarray | None = None, frozen: np.ndarray | None = None,
                     ignore_constraints: bool = False,
                     max_iterations: int = MAX_ITERATIONS) -> IterationResult:
    """Howard's policy iteration from ``initial`` (default: greedy for ``b / lambda``).

    Parameters
    ----------
    chain
        The controlled chain (hard sets only, unless ``ignore_constraints`` or ``reward``).
    initial
        Starting policy; mixtures are kept on ``frozen`` cells and replaced elsewhere.
    reward
        A reward other than the chain's, per cell (N,) or per cell and action (N, A) (e.g. a
        Lagrangian one); the evaluation returned is for this reward.
    frozen
        (N,) cells whose policy is not changed (requires ``initial``).
    ignore_constraints
        Optimise as if the chain had no occupation constraints.
    """
    if chain.constraints and not ignore_constraints and reward is None:
        raise DensnavError("chain: policy iteration handles hard sets only; problems with "
                           "probabilistic sets are solved by column generation or the LP")
    if frozen is not None and initial is None:
        raise DensnavError("chain: frozen cells need an initial policy")
    b = chain.reward if reward is None else np.asarray(reward, dtype=float)
    if initial is None:
        cell_b = b if b.ndim == 1 else b.max(axis=1)
        policy = greedy(chain, cell_b / chain.discount, reward=b)
    else:
        policy = initial
    V = None
    for it in range(1, max_iterations + 1):
        solver = chain.solver(policy, hint=V)
        V = chain.value_only(policy, V0=V, reward=b, solver=solver)
        new = greedy(chain, V, policy, frozen=frozen, reward=b)
        if np.array_equal(new.indices(), policy.indices()):
            return IterationResult(policy, chain.evaluate(policy, V0=V, reward=b, solver=solver),
                                   it, solver)
        policy = new if frozen is None else Policy(
            np.where(frozen[:, None], policy.weights, new.weights))
    raise DensnavError(f"chain: policy iteration did not settle in {max_iterations} steps")
