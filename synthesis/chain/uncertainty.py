"""Confidence interval on the chain's predicted objective from bootstrap replicates of the fit.

The objective a user will see in closed loop is that of the controller synthesised from the
nominal fit, ``J_true(pi)``, with ``pi`` fixed. So the interval is the percentile interval of
``J_b(pi)``: the nominal policy's per-cell controls evaluated exactly on the chain built from
replicate b's vector fields (one chain build and one sparse solve per replicate; no policy
iteration). Re-optimising per replicate would measure the spread of the replicates' optima
instead, which is not what the fixed controller achieves (and costs a full synthesis each).

A control u in cell i is represented on replicate b's chain by the two atoms of each input
bracketing u, weighted so their mean is u: the rates are linear in u between consecutive atoms
(:mod:`synthesis.chain.rates`), so the mixture has exactly the rates of u.

The bootstrap covers the fit's sampling error only; the grid's discretisation error is the
same for every replicate. When the coarse-to-fine solve has a level with at least twice the
spacing on every axis (H >= 2 h), the interval is widened on both sides by the change of the
value over that last refinement, ``|J_h - J_H|``: if the error falls like ``C h^p`` with
``p >= 1`` (the scheme is first order at worst), ``|J_h - J_H| = C h^p ((H/h)^p - 1) >=
|J_h - J|``. Without such a level the interval
is the bootstrap's alone and says so (``grid_error`` None). ``docs/markov-chain.md`` measures
both parts.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from synthesis.chain.chain import ControlledChain
from synthesis.chain.linalg import ChainSolver
from synthesis.chain.rates import InputRates

#: two-sided coverage of the interval
COVERAGE = 0.95


@dataclass
class ObjectiveInterval:
    """Percentile interval of the predicted objective over the bootstrap replicates."""

    lo: float
    hi: float
    values: np.ndarray  # (B,) the nominal policy's value on each replicate's chain
    coverage: float = COVERAGE
    grid_error: float | None = None  # |J_h - J_2h| added on both sides (None: not known)

    def with_grid_error(self, error: float) -> ObjectiveInterval:
        """The interval widened by ``error`` on both sides (see the module docstring)."""
        e = abs(float(error))
        return ObjectiveInterval(self.lo - e, self.hi + e, self.values, self.coverage, e)

    def to_dict(self) -> dict[str, Any]:
        return {"lo": self.lo, "hi": self.hi, "coverage": self.coverage,
                "replicates": int(self.values.size),
                "std": float(self.values.std(ddof=1)) if self.values.size > 1 else 0.0,
                "grid_error": self.grid_error}

    def text(self) -> str:
        """``[lo, hi] (95 %, B replicates[, grid +- e])``."""
        grid = ("no grid term" if self.grid_error is None
                else f"grid +- {self.grid_error:.2g}")
        return (f"[{self.lo:.6g}, {self.hi:.6g}] ({100 * self.coverage:.0f} %, "
                f"{self.values.size} replicates, {grid})")


def atom_weights(inp: InputRates, u: np.ndarray) -> np.ndarray:
    """(N, K) weights of the atoms bracketing ``u`` (N,) per cell, with mean ``u`` (clipped to
    the cell's atom range)."""
    atoms = np.where(inp.valid, inp.atoms, np.inf)
    N, K = atoms.shape
    top = inp.valid.sum(axis=1) - 1
    hi_atom = inp.atoms[np.arange(N), top]
    u = np.clip(u, inp.atoms[:, 0], hi_atom)
    k = np.clip((atoms <= u[:, None]).sum(axis=1) - 1, 0, np.maximum(top - 1, 0))
    rows = np.arange(N)
    a0 = inp.atoms[rows, k]
    a1 = inp.atoms[rows, np.minimum(k + 1, top)]
    gap = a1 - a0
    t = np.where(gap > 0, (u - a0) / np.where(gap > 0, gap, 1.0), 0.0)
    W = np.zeros((N, K))
    W[rows, k] += 1.0 - t
    W[rows, np.minimum(k + 1, top)] += t
    return W


def controls_operator(chain: ControlledChain, U: np.ndarray) -> sp.csr_matrix:
    """``lambda I - Q`` on the viable cells of ``chain`` under the per-cell controls U (N, m)."""
    R = chain.fixed.copy()
    for j, inp in enumerate(chain.rates.inputs):
        if inp.slots.size:
            R[:, inp.slots] += np.einsum("nk,nks->ns", atom_weights(inp, U[:, j]), inp.rates)
    return chain.operator_of_rates(R)


def controls_value(chain: ControlledChain, U: np.ndarray,
                   hint: np.ndarray | None = None) -> float:
    """The exact chain value ``d . V`` of the per-cell controls U (N, m) (one solve)."""
    A = controls_operator(chain, U)
    h = None if hint is None else np.asarray(hint, dtype=float)[chain.live_cells]
    V = ChainSolver(A, chain.grid.n_dims, h).solve(chain.reward[chain.live_cells], h)
    return float(chain.initial[chain.live_cells] @ V)


def objective_interval(build: Callable[[Any], ControlledChain], replicates: Sequence[Any],
                       U: np.ndarray, hint: np.ndarray | None = None,
                       coverage: float = COVERAGE,
                       progress: Callable[[str], None] | None = None) -> ObjectiveInterval:
    """The percentile interval of the nominal controls' value over ``replicates`` (each a
    fields callable given to ``build``)."""
    values = []
    for b, fields in enumerate(replicates):
        if progress is not None:
            progress(f"bootstrap replicate {b + 1}/{len(replicates)}")
        values.append(controls_value(build(fields), U, hint))
    v = np.asarray(values)
    a = 0.5 * (1.0 - coverage)
    lo, hi = np.quantile(v, [a, 1.0 - a])
    return ObjectiveInterval(float(lo), float(hi), v, coverage)
