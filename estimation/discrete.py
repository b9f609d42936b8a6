"""Discrete bilinear EDMD ``Psi(x_k) ~ K(u_k) Psi(x_{k-1})``, ``K(u) = K_0 + sum_j u_j K_j``,
and the generators derived from it, for logs without derivative data.

Row semantics (CONTRACT.md): row k is sampled at the end of hold period k and holds the input
u_k applied during it, so the transition x_{k-1} -> x_k happened under u_k.

From K to the generators. With the input held over dt, ``K(u) = expm(dt L(u))`` on a closed
dictionary, ``L(u) = L_0 + sum_j u_j L_j``. The affine fit cannot represent the u^2 terms of the
exponential; for an excitation independent of x they are projected on the constant block:

    K_0 = I + dt L_0 + dt^2/2 (L_0^2 + sum_ij S_ij L_i L_j) + O(dt^3),   S = E[u u^T]
    K_j = dt L_j + dt^2/2 (L_0 L_j + L_j L_0) + O(dt^3)

``generator="first_order"`` takes ``(K_0 - I)/dt, K_j/dt``: its drift carries the O(dt) term
``dt/2 sum S_ij L_i L_j`` even when the true drift is zero. That is a *spurious drift*, which
``docs/estimation.md`` shows is the dangerous error (the program exploits it). The matrix logarithm
of K_0 does not remove it either (log K_0 / dt = L_0 + dt/2 sum S_ij L_i L_j + O(dt^2)), and
logm is ill-defined when a noisy K_0 has eigenvalues on the negative axis. The default
``"second_order"`` inverts the expansion above by a fixed-point iteration (error O(dt^2)),
using the empirical input moments kept in the statistics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.diagnostics import coordinate_coefficients
from estimation.edmd import EDMDEstimator, check_samples, solve_generators
from estimation.episodes import dataset_chunks, episode_ends_from_ids, episode_mask
from estimation.statistics import StatisticsAccumulator, SufficientStatistics

__all__ = ["GENERATOR_METHODS", "DiscreteEDMD", "generators_from_koopman", "transition_pairs"]

GENERATOR_METHODS = ("second_order", "first_order")


def transition_pairs(
    X: np.ndarray, U: np.ndarray, episode_ends: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x_{k-1}, u_k, x_k) inside episodes; DensnavError if no episode has 2 rows."""
    ends = np.asarray(episode_ends, dtype=np.int64)
    starts = np.concatenate([[0], ends[:-1]])
    if ends.size == 0 or (ends - starts).max() < 2:
        raise DensnavError("discrete EDMD: episodes too short (need >= 2 rows for one transition)")
    valid = np.ones(X.shape[0], dtype=bool)
    valid[starts] = False
    k = np.flatnonzero(valid)
    return X[k - 1], U[k], X[k]


def generators_from_koopman(
    K: np.ndarray, dt: float, input_moment: np.ndarray, method: str = "second_order",
    iterations: int = 8,
) -> np.ndarray:
    """Generators (m+1, D, D) from the bilinear blocks K (m+1, D, D) (see module docstring).

    Parameters
    ----------
    K
        K_0, K_1..K_m of ``Psi(x_k) ~ K(u_k) Psi(x_{k-1})``.
    dt
        Hold period (s).
    input_moment
        (m, m) empirical ``E[u u^T]`` of the inputs.
    method
        ``"second_order"`` (fixed-point inversion of the O(dt^2) expansion) or ``"first_order"``.
    iterations
        Fixed-point iterations (each contracts the error by ~ dt ||L||).
    """
    if method not in GENERATOR_METHODS:
        raise DensnavError(
            f"discrete EDMD: generator must be one of {GENERATOR_METHODS}, got {method!r}"
        )
    eye = np.eye(K.shape[1])
    first = np.concatenate([((K[0] - eye) / dt)[None], K[1:] / dt])
    if method == "first_order":
        return first
    S = np.asarray(input_moment, dtype=float)
    L = first.copy()
    for _ in range(iterations):
        quad = L[0] @ L[0] + np.einsum("ij,iab,jbc->ac", S, L[1:], L[1:])
        new = np.empty_like(L)
        new[0] = first[0] - 0.5 * dt * quad
        new[1:] = first[1:] - 0.5 * dt * (L[0] @ L[1:] + L[1:] @ L[0])
        L = new
    return L


@dataclass(eq=False)
class DiscreteEDMD(EDMDEstimator):
    """Bilinear discrete EDMD with control held over a period (scikit-learn shaped).

    Parameters
    ----------
    dictionary
        Dictionary or spec string (resolved on the dataset box or ``box``).
    ridge
        Ridge relative to G / N.
    fit_drift
        False forces L_0 = 0 in the derived generators (K_0 is always fitted).
    generator
        ``"second_order"`` (default) or ``"first_order"``; see the module docstring.
    box, chunk_rows, progress
        As in :class:`~estimation.edmd.GeneratorEDMD`.

    Attributes
    ----------
    koopman_ : (m+1, D, D)  K_0, K_1..K_m with Psi(x_k) ~ K(u_k) Psi(x_{k-1})
    generators_ : (m+1, D, D)
    fields_ : (m+1, n, D) vector fields from the coordinate rows of the generators
    statistics_, n_samples_, rank_, condition_number_, dt_, dictionary_
    """

    generator: str = "second_order"
    box: Box | None = None
    chunk_rows: int = 65536
    cond_warn: float = 1e12
    progress: bool = False

    def partial_fit(
        self, X: np.ndarray, U: np.ndarray, *, dt: float, episode_ends: np.ndarray | None = None
    ) -> DiscreteEDMD:
        """Add the transitions of (X, U) and re-solve (returns self); ``episode_ends``
        (exclusive) default one episode. ``fit`` (same arguments) starts from no samples."""
        if not (np.isfinite(dt) and dt > 0):
            raise DensnavError(f"DiscreteEDMD: dt must be a finite number > 0, got {dt!r}")
        first = getattr(self, "_acc", None) is None
        if first:
            self.dictionary_ = self.resolve_dictionary()
        X, U, _ = check_samples(self.dictionary_, X, U, None, "DiscreteEDMD")
        if first:
            self._acc = StatisticsAccumulator(self.dictionary_, U.shape[1], "direct")
        if U.shape[1] != self._acc.n_inputs:
            raise DensnavError(
                f"DiscreteEDMD: u has {U.shape[1]} columns, earlier data had {self._acc.n_inputs}"
            )
        ends = [X.shape[0]] if episode_ends is None else episode_ends
        self.dt_ = float(dt)
        self._acc.update_discrete(*transition_pairs(X, U, ends))
        return self._solve()

    def fit_dataset(
        self, dataset: TrajectoryDataset, episodes: np.ndarray | None = None
    ) -> DiscreteEDMD:
        """Fit on a TrajectoryDataset chunk by chunk (x and u only; returns self)."""
        self.dictionary_ = self.resolve_dictionary(dataset.box)
        self._acc = StatisticsAccumulator(self.dictionary_, dataset.n_inputs, "direct")
        self.dt_ = float(dataset.dt)
        keep = episode_mask(episodes, dataset.n_episodes)
        for x, u, _, ids in dataset_chunks(dataset, self.chunk_rows, keep, self.progress):
            x, u, _ = check_samples(self.dictionary_, x, u, None, str(dataset.path))
            self._acc.update_discrete(*transition_pairs(x, u, episode_ends_from_ids(ids)))
        return self._solve()

    def _solve(self, stats: SufficientStatistics | None = None) -> DiscreteEDMD:
        stats = self._acc.statistics if stats is None else stats
        K, _, info = solve_generators(
            stats, self.ridge, True, self.cond_warn, who=f"discrete EDMD {self.dictionary_.spec}"
        )
        S = stats.sum_uu / max(stats.n_samples, 1)
        L = generators_from_koopman(K, self.dt_, S, self.generator)
        if not self.fit_drift:
            L[0] = 0.0
        A = coordinate_coefficients(self.dictionary_)  # (n, D): x_k ~ A[k] @ Psi
        self._record(stats, info)
        self.koopman_ = K
        self.generators_ = L
        self.fields_ = np.einsum("kd,jde->jke", A, L)
        self.derivatives_ = f"discrete:{self.generator}"
        return self
