"""Episode bootstrap of generator EDMD: replicate fits and confidence intervals on the fields.

Episodes are the independent units of a dataset (samples inside an episode are correlated), so
a replicate resamples E episodes with replacement: multinomial counts ``c (E,)`` with
``sum c = E``. The fit is a function of sums over samples (:mod:`estimation.statistics`), so a
replicate's statistics are ``sum_e c_e S_e`` over per-episode statistics ``S_e``, collected in
ONE pass over the data (:class:`EpisodeStatistics`): no refit from raw rows. With the moment
engine an episode's statistics are its moment matrix (R x nw numbers, e.g. 1,836 for
``legendre:8`` in 2-D, 3,780 for ``legendre:3`` in 4-D), assembled into G, H, Hx per
replicate; otherwise the per-episode G, H, Hx themselves.

A :class:`Bootstrap` holds the B replicates' regressed vector-field coefficients
``(B, m+1, n, D)`` (what synthesis needs to solve per replicate, ``operators(b)``) and their
multinomial counts ``(B, E)`` (so any replicate can be refitted from the data), with the seed.
Intervals are percentile intervals over the replicates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError, check_finite
from estimation.diagnostics import FIELD_ERROR_NODES
from estimation.dictionaries import Dictionary
from estimation.edmd import GeneratorEDMD
from estimation.episodes import dataset_chunks, episode_mask
from estimation.operators import VectorFieldOperators
from estimation.quadrature import box_quadrature
from estimation.regression import solve_generators
from estimation.statistics import StatisticsAccumulator, SufficientStatistics

__all__ = ["MAX_BYTES", "Bootstrap", "EpisodeStatistics", "bootstrap_dataset"]

MAX_BYTES = 2 * 2**30  # per-episode statistics refused above this (the estimate is in the error)


class EpisodeStatistics:
    """Sufficient statistics per episode, combinable with any episode weights.

    Parameters
    ----------
    dictionary
        The dictionary Psi.
    n_inputs
        m.
    n_episodes
        E (episode indices 0..E-1 in :meth:`update`).
    method
        Accumulation engine, as :class:`~estimation.statistics.StatisticsAccumulator`.
    max_bytes
        Memory limit of the per-episode statistics.

    Raises
    ------
    DensnavError
        The per-episode statistics would need more than ``max_bytes``.
    """

    def __init__(self, dictionary: Dictionary, n_inputs: int, n_episodes: int,
                 method: str = "auto", max_bytes: float = MAX_BYTES) -> None:
        self._acc = StatisticsAccumulator(dictionary, n_inputs, method=method)
        self.dictionary = dictionary
        self.n_inputs = int(n_inputs)
        self.n_episodes = int(n_episodes)
        D, n, m = dictionary.n_features, dictionary.n_dims, self.n_inputs
        P = D * (m + 1)
        engine = self._acc.engine
        per = (engine.n_moments * engine.n_weights if engine is not None
               else P * P + (D + n) * P + m + m * m)
        need = 8.0 * per * self.n_episodes
        if need > max_bytes:
            raise DensnavError(
                f"bootstrap: per-episode statistics of {self.n_episodes} episodes on "
                f"{dictionary.spec} need {need / 2**20:.0f} MB (> {max_bytes / 2**20:.0f} MB); "
                "use fewer episodes or a smaller dictionary"
            )
        E = self.n_episodes
        if engine is not None:
            self._mom = np.zeros((E, engine.n_moments, engine.n_weights))
        else:
            self._G, self._H, self._Hx = np.zeros((E, P, P)), np.zeros((E, D, P)), np.zeros(
                (E, n, P))
            self._su, self._suu = np.zeros((E, m)), np.zeros((E, m, m))
        self.rows = np.zeros(E, dtype=np.int64)

    @property
    def method(self) -> str:
        return self._acc.method

    def update(self, X: np.ndarray, U: np.ndarray, Xdot: np.ndarray, episode: np.ndarray) -> None:
        """Add samples (rows, finite-checked here) of the episodes ``episode (N,)`` (indices
        0..E-1; rows of one episode contiguous)."""
        for name, a in (("x", X), ("u", U), ("xdot", Xdot)):
            check_finite(name, a, "bootstrap")
        episode = np.asarray(episode, dtype=np.int64)
        if episode.size == 0:
            return
        change = np.flatnonzero(np.diff(episode)) + 1
        ends = np.append(change, episode.size)
        target = episode[ends - 1]
        np.add.at(self.rows, target, np.diff(np.concatenate([[0], ends])))
        engine = self._acc.engine
        if engine is not None:
            engine.add_segment_moments(self._mom, X, U, Xdot, ends, target)
            return
        start = 0
        for stop, e in zip(ends, target, strict=True):
            acc = StatisticsAccumulator(self.dictionary, self.n_inputs, method="direct")
            acc.update(X[start:stop], U[start:stop], Xdot[start:stop])
            st = acc.statistics
            self._G[e] += st.G
            self._H[e] += st.H
            self._Hx[e] += st.Hx
            self._su[e] += st.sum_u
            self._suu[e] += st.sum_uu
            start = int(stop)

    def statistics(self, weights: np.ndarray) -> SufficientStatistics:
        """``sum_e weights[e] S_e`` (weights (E,), e.g. multinomial counts or all ones)."""
        w = np.asarray(weights, dtype=float)
        if w.shape != (self.n_episodes,):
            raise DensnavError(
                f"bootstrap: weights must have shape ({self.n_episodes},), got {w.shape}"
            )
        D, n, m = self.dictionary.n_features, self.dictionary.n_dims, self.n_inputs
        N = int(round(float(w @ self.rows)))
        engine = self._acc.engine
        if engine is not None:
            mom = np.tensordot(w, self._mom, axes=1)
            G, H, Hx = engine.statistics(mom)
            su, suu = engine.input_moments(mom)
        else:
            G, H, Hx = (np.tensordot(w, a, axes=1) for a in (self._G, self._H, self._Hx))
            su, suu = np.tensordot(w, self._su, axes=1), np.tensordot(w, self._suu, axes=1)
        return SufficientStatistics(D, n, m, G=G, H=H, Hx=Hx, n_samples=N, sum_u=su,
                                    sum_uu=suu)


@dataclass
class Bootstrap:
    """B bootstrap replicates of the regressed vector fields.

    Attributes
    ----------
    dictionary
        The estimation dictionary.
    fields
        (B, m+1, n, D): replicate b's field k of f_j is ``fields[b, j, k] @ Psi(x)``.
    counts
        (B, E) multinomial episode counts of each replicate (over the fit's episodes, in
        dataset order).
    seed
        Seed of the counts (``numpy.random.default_rng(seed)``).
    episodes
        (E,) dataset indices of the episodes resampled.
    """

    dictionary: Dictionary
    fields: np.ndarray
    counts: np.ndarray
    seed: int
    episodes: np.ndarray

    @property
    def n_replicates(self) -> int:
        return int(self.fields.shape[0])

    def replicate_fields(self, X: np.ndarray) -> np.ndarray:
        """Fields of every replicate at the rows of X: (B, N, m+1, n)."""
        return np.einsum("bjkd,nd->bnjk", self.fields, self.dictionary.eval(X), optimize=True)

    def band(self, X: np.ndarray, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
        """Pointwise percentile interval ``(lo, hi)`` of the fields at X, each (N, m+1, n)."""
        if not 0 < level < 1:
            raise DensnavError(f"bootstrap: level must be in (0, 1), got {level!r}")
        F = self.replicate_fields(X)
        a = 50.0 * (1.0 - level)
        lo, hi = np.percentile(F, [a, 100.0 - a], axis=0)
        return lo, hi

    def operators(self, b: int) -> VectorFieldOperators:
        """Replicate ``b`` as synthesis operators (fields mode)."""
        if not 0 <= b < self.n_replicates:
            raise DensnavError(
                f"bootstrap: replicate {b} out of range (0..{self.n_replicates - 1})"
            )
        coef = self.fields[b]
        d = self.dictionary

        def fields(X: np.ndarray) -> np.ndarray:
            return np.einsum("jkd,nd->njk", coef, d.eval(X), optimize=True)

        return VectorFieldOperators(fields, d.n_dims, coef.shape[0] - 1,
                                    name=f"bootstrap:{b}:{d.spec}")

    def summary(self, fields: np.ndarray | None = None, level: float = 0.95) -> dict[str, Any]:
        """Interval widths over the box: per field j, the RMS over the box (Gauss quadrature)
        of the pointwise ``level`` interval's half-width |hi - lo| / 2 (Euclidean over the
        components), also relative to the RMS of the point estimate ``fields`` (m+1, n, D)
        (default: the replicates' mean), and the RMS bootstrap standard deviation."""
        d = self.dictionary
        quad = box_quadrature(d.box, FIELD_ERROR_NODES.get(d.n_dims, 6))
        vol = float(quad.weights.sum())
        lo, hi = self.band(quad.points, level)
        F = self.replicate_fields(quad.points)
        est = (np.einsum("jkd,nd->njk", fields, d.eval(quad.points)) if fields is not None
               else F.mean(axis=0))

        def rms(v: np.ndarray) -> np.ndarray:  # (Q, m+1, n) -> (m+1,)
            return np.sqrt(quad.integrate(np.sum(v**2, axis=2)) / vol)

        half = rms(0.5 * (hi - lo))
        size = rms(est)
        return {
            "replicates": self.n_replicates, "episodes": int(self.counts.shape[1]),
            "seed": int(self.seed), "level": float(level),
            "halfwidth_rms": half.tolist(),
            "halfwidth_relative": (half / np.where(size > 0, size, 1.0)).tolist(),
            "std_rms": rms(F.std(axis=0, ddof=1)).tolist(),
            "interval": "pointwise percentile interval over the replicates; RMS over the box",
        }

    # -- artifact arrays ---------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"bootstrap_fields": self.fields,
                "bootstrap_counts": self.counts.astype(np.int32),
                "bootstrap_episodes": self.episodes.astype(np.int64),
                "bootstrap_seed": np.array([self.seed], dtype=np.int64)}

    @classmethod
    def from_arrays(cls, dictionary: Dictionary, arrays: dict[str, np.ndarray]) -> Bootstrap:
        return cls(dictionary, np.asarray(arrays["bootstrap_fields"], dtype=float),
                   np.asarray(arrays["bootstrap_counts"]), int(arrays["bootstrap_seed"][0]),
                   np.asarray(arrays["bootstrap_episodes"]))


def replicate_counts(n_episodes: int, n_replicates: int, seed: int) -> np.ndarray:
    """(B, E) multinomial counts (E draws with replacement per replicate), seeded."""
    if not isinstance(n_replicates, int | np.integer) or n_replicates < 2:
        raise DensnavError(f"bootstrap: need B >= 2 replicates, got {n_replicates!r}")
    if n_episodes < 2:
        raise DensnavError(f"bootstrap: needs >= 2 episodes to resample, got {n_episodes}")
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)))
    return rng.multinomial(n_episodes, np.full(n_episodes, 1.0 / n_episodes), size=n_replicates)


def bootstrap_statistics(
    stats: EpisodeStatistics,
    n_replicates: int,
    seed: int = 0,
    ridge: float = 0.0,
    fit_drift: bool = True,
    episodes: np.ndarray | None = None,
) -> Bootstrap:
    """B replicate fits from per-episode statistics (ill-conditioning warnings silenced: a
    replicate that lacks rank raises, naming the replicate)."""
    counts = replicate_counts(stats.n_episodes, n_replicates, seed)
    out = []
    for b, c in enumerate(counts):
        try:
            _, F, _ = solve_generators(stats.statistics(c), ridge, fit_drift, cond_warn=np.inf,
                                       who=f"bootstrap replicate {b}")
        except DensnavError as exc:
            raise DensnavError(f"{exc} (try more episodes or a ridge)") from exc
        out.append(F)
    ep = np.arange(stats.n_episodes) if episodes is None else np.asarray(episodes)
    return Bootstrap(stats.dictionary, np.stack(out), counts, int(seed), ep)


def bootstrap_dataset(
    estimator: GeneratorEDMD,
    dataset: TrajectoryDataset,
    n_replicates: int,
    seed: int = 0,
    episodes: np.ndarray | None = None,
) -> Bootstrap:
    """Episode bootstrap of a fitted estimator on ``dataset``: one pass collecting per-episode
    statistics with the estimator's own samples (derivatives, differences, positions), then
    B replicate solves with its ridge and drift setting.

    Parameters
    ----------
    estimator
        A :class:`~estimation.edmd.GeneratorEDMD` fitted on ``dataset`` (its dictionary).
    dataset
        The dataset.
    n_replicates
        B >= 2.
    seed
        Seed of the multinomial counts.
    episodes
        Episodes the fit used (indices or mask; default all): the ones resampled.
    """
    dictionary = getattr(estimator, "dictionary_", None)
    if dictionary is None:
        raise DensnavError("bootstrap: fit the estimator first (fit_dataset)")
    keep = episode_mask(episodes, dataset.n_episodes)
    kept = np.arange(dataset.n_episodes) if keep is None else np.flatnonzero(keep)
    index = np.full(dataset.n_episodes, -1, dtype=np.int64)
    index[kept] = np.arange(kept.size)
    stats = EpisodeStatistics(dictionary, dataset.n_inputs, kept.size, method=estimator.method)
    for x, u, xd, ids in dataset_chunks(dataset, estimator.chunk_rows, keep):
        Xs, Us, Xd, _, rows = estimator.dataset_samples(dataset, x, u, xd, ids)
        stats.update(Xs, Us, Xd, index[ids[rows]])
    return bootstrap_statistics(stats, n_replicates, seed, estimator.ridge, estimator.fit_drift,
                                kept)
