"""Generator EDMD with control: ``[L_0 L_1 ... L_m] = H G^+`` from chunked sufficient statistics.

Convention (CONTRACT.md): ``L_j`` (D, D) with ``(grad psi_i . f_j)(x) ~ sum_k L_j[i, k] psi_k(x)``,
i.e. in rows ``dPsi ~ Psi(X) @ L_j.T`` for the field f_j. ``generators_`` stacks (L_0, ..., L_m).
Derivative data comes from the dataset's ``xdot`` (MuJoCo qvel) or from finite differences of x
inside episodes (see :func:`estimation.episodes.finite_differences` for the ZOH-aware
schemes), or, for a mechanical system logged by its positions only, from central differences of
the positions (:mod:`estimation.positions`, ``derivatives="positions"``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError, check_finite
from densnav_data.geometry import Box
from estimation.diagnostics import predict_dpsi
from estimation.dictionaries import Dictionary, make_dictionary
from estimation.episodes import (
    dataset_chunks,
    episode_ends_from_ids,
    episode_mask,
    finite_difference_rows,
    finite_differences,
    pick_difference,
    uses_finite_differences,
)
from estimation.positions import position_differences, position_split, positions_sampling
from estimation.regression import IllConditionedWarning, solve_generators
from estimation.statistics import StatisticsAccumulator, SufficientStatistics

__all__ = [
    "DERIVATIVES",
    "DIFFERENCES",
    "EDMDEstimator",
    "GeneratorEDMD",
    "IllConditionedWarning",
    "check_samples",
    "resolve_dictionary",
    "solve_generators",
]


DERIVATIVES = ("xdot", "finite_difference", "auto", "positions")
DIFFERENCES = ("auto", "backward", "forward", "central")


def check_samples(
    dictionary: Dictionary,
    X: np.ndarray,
    U: np.ndarray,
    Xdot: np.ndarray | None,
    who: str,
    finite: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Validate shapes and, if ``finite``, that the rows hold no NaN/Inf (else the caller checks
    them later); return float arrays."""
    X = np.asarray(X, dtype=float)
    U = np.asarray(U, dtype=float)
    if X.ndim != 2:
        raise DensnavError(f"{who}: x must be (N, n), got shape {X.shape}")
    if X.shape[1] != dictionary.n_dims:
        raise DensnavError(
            f"{who}: x has {X.shape[1]} columns but dictionary {dictionary.spec} is "
            f"{dictionary.n_dims}-dimensional"
        )
    if U.ndim != 2 or U.shape[0] != X.shape[0]:
        raise DensnavError(f"{who}: u must be (N, m) with N = {X.shape[0]}, got shape {U.shape}")
    if finite:
        check_finite("x", X, who)
        check_finite("u", U, who)
    if Xdot is not None:
        Xdot = np.asarray(Xdot, dtype=float)
        if Xdot.shape != X.shape:
            raise DensnavError(f"{who}: xdot must have the shape of x {X.shape}, got {Xdot.shape}")
        if finite:
            check_finite("xdot", Xdot, who)
    return X, U, Xdot


def resolve_dictionary(
    dictionary: Dictionary | str, box: Box | None, fallback_box: Box | None = None
) -> Dictionary:
    """The dictionary object of an estimator setting.

    Parameters
    ----------
    dictionary
        A :class:`~estimation.dictionaries.Dictionary` (returned as is) or a spec string.
    box, fallback_box
        Box a spec string is built on (``box`` first, e.g. the dataset's; else ``fallback_box``,
        the estimator's own ``box`` setting).

    Raises
    ------
    DensnavError
        A spec string without any box, or a spec that does not parse.
    """
    if not isinstance(dictionary, str):
        return dictionary
    box = box if box is not None else fallback_box
    if box is None:
        raise DensnavError(f"dictionary {dictionary!r}: a box is needed to build it")
    return make_dictionary(dictionary, box)


@dataclass(eq=False)
class EDMDEstimator:
    """What the EDMD estimators share (:class:`GeneratorEDMD`,
    :class:`~estimation.discrete.DiscreteEDMD`): their leading settings, the dictionary they
    resolve, ``fit`` as a ``partial_fit`` from no samples, and the fields they predict.

    The settings are dataclass fields (scikit-learn shaped: the constructor only stores them);
    an estimator adds its own after these three, among them ``box``, ``chunk_rows``,
    ``cond_warn`` and ``progress``. It defines ``partial_fit`` and sets ``fields_`` (m+1, n, D)
    and ``dictionary_`` when it solves.
    """

    dictionary: Dictionary | str = "legendre:8"
    ridge: float = 0.0
    fit_drift: bool = True

    def resolve_dictionary(self, box: Box | None = None) -> Dictionary:
        """The dictionary (a spec string is built on ``box``, else on the ``box`` setting)."""
        return resolve_dictionary(self.dictionary, box, self.box)

    def fit(self, *args: Any, **kwargs: Any) -> EDMDEstimator:
        """Fit on arrays of rows: :meth:`partial_fit` (same arguments) after forgetting every
        sample seen before.

        Returns
        -------
        EDMDEstimator
            self.
        """
        self._acc = None
        return self.partial_fit(*args, **kwargs)

    def _record(self, stats: SufficientStatistics, info: dict[str, Any]) -> None:
        """The fitted attributes every estimator has, from its statistics and its solve."""
        self.statistics_ = stats
        self.n_samples_ = stats.n_samples
        self.rank_ = info["rank"]
        self.condition_number_ = info["condition_number"]

    def predict_fields(self, X: np.ndarray) -> np.ndarray:
        """Vector fields (N, m+1, n) at the rows of X (the coordinate rows of the fields)."""
        return np.einsum("jkd,nd->njk", self.fields_, self.dictionary_.eval(X))


@dataclass(eq=False)
class GeneratorEDMD(EDMDEstimator):
    """Generator EDMD with control (scikit-learn shaped).

    Parameters
    ----------
    dictionary
        A :class:`~estimation.dictionaries.Dictionary`, or a spec string (resolved on the box of
        the dataset in :meth:`fit_dataset`, or on ``box``).
    ridge
        Ridge added to G / N (relative per-sample scale); 0 = plain least squares.
    fit_drift
        Fit L_0; False states the known structure "no drift" (L_0 = 0).
    derivatives
        ``"xdot"`` (use the given / logged derivatives), ``"finite_difference"`` (from x inside
        episodes), ``"auto"`` (xdot when present, else finite differences) or ``"positions"``
        (a dictionary on (q, v): v and (v, q'') from central differences of the positions q,
        the rows holding q or (q, v) of which only q is used; :mod:`estimation.positions`).
    difference
        Finite-difference scheme: ``"auto"`` (backward for ZOH end-of-hold logs, else central),
        ``"backward"`` or ``"central"`` (see :func:`estimation.episodes.finite_differences`).
    method
        Accumulation engine (``"auto"``, ``"moments"``, ``"direct"``; see estimation.statistics).
    chunk_rows
        Rows per dataset chunk in :meth:`fit_dataset`.
    cond_warn
        Warn (:class:`IllConditionedWarning`) above this condition number of G.
    box
        Box for a spec-string dictionary when fitting arrays.
    progress
        tqdm progress bar in :meth:`fit_dataset`.

    Attributes
    ----------
    generators_ : (m+1, D, D)
    fields_ : (m+1, n, D) coefficients of the regressed vector fields, f_j,k ~ fields_[j, k] @ Psi
    statistics_ : SufficientStatistics
    n_samples_, rank_, condition_number_, n_regressors_, dictionary_, derivatives_
    method_ : str
        Accumulation engine actually used (``"moments"`` or ``"direct"``).
    """

    derivatives: str = "xdot"
    difference: str = "auto"
    method: str = "auto"
    chunk_rows: int = 65536
    cond_warn: float = 1e12
    box: Box | None = None
    progress: bool = False

    # -- setup -------------------------------------------------------------------------------
    def resolve_dictionary(self, box: Box | None = None) -> Dictionary:
        """Validate the settings and return the dictionary (a spec string is built on ``box``,
        else on the ``box`` setting)."""
        if self.derivatives not in DERIVATIVES:
            raise DensnavError(
                f"derivatives must be one of {DERIVATIVES}, got {self.derivatives!r}"
            )
        if self.difference not in DIFFERENCES:
            raise DensnavError(f"difference must be one of {DIFFERENCES}, got {self.difference!r}")
        return super().resolve_dictionary(box)

    def _start(self, dictionary: Dictionary, n_inputs: int) -> None:
        self.dictionary_ = dictionary
        self._acc = StatisticsAccumulator(dictionary, n_inputs, method=self.method)
        self.method_ = self._acc.method

    def samples(
        self,
        X: np.ndarray,
        U: np.ndarray,
        Xdot: np.ndarray | None,
        episode_ends: np.ndarray | None,
        dt: float | None,
        attrs: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str | None, np.ndarray]:
        """The regression samples of rows of whole episodes, the ``check`` argument of the
        accumulator's ``update``, and the rows (K,) the samples sit at.

        Given xdot, the moment engine checks its sums for NaN/Inf after the fact instead of the
        rows (``check`` names the caller; the error is as informative, and a rejected update
        leaves the statistics intact). Otherwise the rows are checked here (``check`` None):
        finite differences drop rows, and a bad dropped row must still fail. Needs
        ``dictionary_`` (set by the fit methods)."""
        who = "GeneratorEDMD"
        if self.derivatives == "positions":
            return self._position_samples(X, U, episode_ends, dt, attrs, who)
        use_fd = uses_finite_differences(self.derivatives, Xdot is not None)
        defer = not use_fd and self._acc is not None and self._acc.method == "moments"
        X, U, Xdot = check_samples(self.dictionary_, X, U, Xdot, who, finite=not defer)
        if not use_fd:
            if Xdot is None:
                raise DensnavError(
                    "GeneratorEDMD: derivatives='xdot' but no xdot given (use "
                    "derivatives='finite_difference' with dt and episode_ends)"
                )
            self.derivatives_ = "xdot"
            return X, U, Xdot, who if defer else None, np.arange(X.shape[0])
        if dt is None:
            raise DensnavError("GeneratorEDMD: finite differences need dt")
        ends = np.asarray([X.shape[0]] if episode_ends is None else episode_ends, dtype=np.int64)
        scheme = pick_difference(attrs, self.difference)
        self.derivatives_ = scheme
        rows = finite_difference_rows(X.shape[0], ends, scheme)
        return (*finite_differences(X, U, ends, float(dt), scheme), None, rows)

    def _position_samples(
        self,
        X: np.ndarray,
        U: np.ndarray,
        episode_ends: np.ndarray | None,
        dt: float | None,
        attrs: dict[str, Any] | None,
        who: str,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, None, np.ndarray]:
        Q = position_split(X, self.dictionary_.n_dims, who)
        U = np.asarray(U, dtype=float)
        if U.ndim != 2 or U.shape[0] != Q.shape[0]:
            raise DensnavError(f"{who}: u must be (N, m) with N = {Q.shape[0]}, got {U.shape}")
        check_finite("x", Q, who)
        check_finite("u", U, who)
        if dt is None:
            raise DensnavError(f"{who}: positions-only derivatives need dt")
        ends = np.asarray([Q.shape[0]] if episode_ends is None else episode_ends, dtype=np.int64)
        sampling = positions_sampling(attrs)
        self.derivatives_ = f"positions:{sampling}"
        Xs, Us, Xd, rows = position_differences(Q, U, ends, float(dt), sampling)
        return Xs, Us, Xd, None, rows

    # -- fitting (``fit``: :meth:`EDMDEstimator.fit`) -----------------------------------------
    def partial_fit(
        self,
        X: np.ndarray,
        U: np.ndarray,
        Xdot: np.ndarray | None = None,
        *,
        episode_ends: np.ndarray | None = None,
        dt: float | None = None,
        attrs: dict[str, Any] | None = None,
    ) -> GeneratorEDMD:
        """Add samples to the statistics and re-solve.

        Parameters
        ----------
        X, U, Xdot
            (N, n), (N, m), (N, n) or None (finite differences; then ``dt`` and ``episode_ends``
            (exclusive row ends, default one episode) describe the rows).
        attrs
            Dataset attributes used to pick the difference scheme.

        Returns
        -------
        GeneratorEDMD
            self, with the attributes re-solved from all samples seen since :meth:`fit`.
        """
        if getattr(self, "_acc", None) is None:
            U_arr = np.asarray(U)
            self._start(self.resolve_dictionary(), U_arr.shape[1] if U_arr.ndim == 2 else 0)
        Xs, Us, Xd, check, _ = self.samples(X, U, Xdot, episode_ends, dt, attrs)
        if Us.shape[1] != self._acc.n_inputs:
            raise DensnavError(
                f"GeneratorEDMD: u has {Us.shape[1]} columns, earlier data had {self._acc.n_inputs}"
            )
        self._acc.update(Xs, Us, Xd, check=check)
        return self._solve()

    def fit_dataset(
        self, dataset: TrajectoryDataset, episodes: np.ndarray | None = None
    ) -> GeneratorEDMD:
        """Fit on a :class:`densnav_data.dataset.TrajectoryDataset`, chunk by chunk.

        Parameters
        ----------
        dataset
            An open dataset (``iter_chunks`` of whole episodes).
        episodes
            Optional episode indices (or boolean mask over episodes) to use (e.g. the training
            split); default all.

        Returns
        -------
        GeneratorEDMD
            self.
        """
        dictionary = self.resolve_dictionary(dataset.box)
        self._start(dictionary, dataset.n_inputs)
        keep = episode_mask(episodes, dataset.n_episodes)
        for x, u, xd, ids in dataset_chunks(dataset, self.chunk_rows, keep, self.progress):
            Xs, Us, Xd, check, _ = self.dataset_samples(dataset, x, u, xd, ids)
            self._acc.update(Xs, Us, Xd, check=check)
        return self._solve()

    def dataset_samples(
        self,
        dataset: TrajectoryDataset,
        x: np.ndarray,
        u: np.ndarray,
        xdot: np.ndarray | None,
        ids: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str | None, np.ndarray]:
        """:meth:`samples` of a block of whole episodes of ``dataset`` (rows with their episode
        ids), with the logged xdot used or not as the ``derivatives`` setting says."""
        use_xdot = self.derivatives != "positions" and not uses_finite_differences(
            self.derivatives, dataset.has_xdot
        )
        if use_xdot and not dataset.has_xdot:
            raise DensnavError(
                f"{getattr(dataset, 'path', 'dataset')}: has no xdot; use derivatives="
                "'finite_difference' (or 'auto')"
            )
        return self.samples(x, u, xdot if use_xdot else None, episode_ends_from_ids(ids),
                            dataset.dt, dataset.attrs)

    def fit_statistics(self, stats: SufficientStatistics, dictionary: Dictionary) -> GeneratorEDMD:
        """Solve from precomputed (e.g. distributed) statistics."""
        self.dictionary_ = dictionary
        self._acc = None
        self._solve(stats)
        self.derivatives_ = getattr(self, "derivatives_", self.derivatives)
        return self

    def _solve(self, stats: SufficientStatistics | None = None) -> GeneratorEDMD:
        stats = self._acc.statistics if stats is None else stats
        L, F, info = solve_generators(
            stats, self.ridge, self.fit_drift, self.cond_warn, who=f"EDMD {self.dictionary_.spec}"
        )
        self._record(stats, info)
        self.generators_ = L
        self.fields_ = F
        self.n_regressors_ = info["n_regressors"]
        return self

    # -- use -----------------------------------------------------------------------------------
    def predict_dpsi(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Predicted ``d/dt Psi(x)`` (N, D) for inputs U: ``Psi(X) @ L(u)^T`` row-wise."""
        return predict_dpsi(self.generators_, self.dictionary_, X, U)
