"""Sufficient statistics of generator EDMD with control, accumulated chunk by chunk.

The regression of ``docs/estimation.md`` is ``dPsi_k ~ L z_k`` with the regressor
``z_k = w_k (x) Psi(x_k)``, ``w_k = (1, u_k1, ..., u_km)``, so that everything the fit needs is

    G  = sum_k z_k z_k^T        (P, P),   P = D (m + 1)
    H  = sum_k dPsi_k z_k^T     (D, P)    (dPsi = grad Psi(x) xdot; Psi(x_next) for discrete)
    Hx = sum_k xdot_k z_k^T     (n, P)    (regression of the vector fields themselves)

plus ``n_samples`` and the input moments ``sum u``, ``sum u u^T``. The block ``(a, b)`` of G is
``Psi^T diag(w_a w_b) Psi``. All of these are sums over samples: memory is independent of N, and
statistics of separate chunks (or dask blocks, or machines) merge by addition.

Two accumulation engines compute the same numbers:

* ``"direct"``: evaluate Psi and grad Psi on the chunk and form the products with BLAS
  (any dictionary). Cost ~ 7.5 N D^2 multiply-adds for m = 2.
* ``"moments"``: for product-polynomial dictionaries (the
  :class:`~estimation.dictionaries.ProductDictionary` interface: ``legendre:d``, ``monomial:d``)
  every product ``psi_i psi_k`` and ``(d_l psi_i) psi_k`` is a polynomial of total degree
  <= 2d, so all the sums above are linear maps of the weighted moments ``sum_k c_k phi(x_k)``
  of ONE basis phi of the degree-2d polynomials: products of Chebyshev polynomials of the
  second kind U_l in the box coordinates over the total-degree triangle, R = C(2d + n, n)
  functions (153 for d = 8 in 2-D). The weights are ``c in {w_a w_b (a <= b), xdot_l w_a}``
  (12 for n = m = 2). The 1-D linearisation coefficients come from the dictionary's own
  ``univariate_tables`` by interpolation at 2d + 1 nodes (exact for degree <= 2d). Cost per
  sample: nw R multiply-adds in small GEMMs (1836 for ``legendre:8``), R - 4d - 1 broadcast
  products and 2 n (2d - 1) recurrence operations, instead of ~1.5e4 multiply-adds of the
  direct engine; memory is a few MB of preallocated buffers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from densnav_data.errors import DensnavError, check_finite
from estimation.dictionaries import Dictionary
from estimation.moments import MomentEngine


@dataclass
class SufficientStatistics:
    """Sums over samples of the EDMD regression (see the module docstring).

    Attributes
    ----------
    n_features, n_dims, n_inputs
        D, n, m.
    G, H, Hx
        (P, P), (D, P), (n, P) with P = D (m + 1); Hx is all zeros for discrete statistics.
    n_samples
        Number of samples summed.
    sum_u, sum_uu
        (m,), (m, m) input moments (used by the discrete-to-generator correction).
    """

    n_features: int
    n_dims: int
    n_inputs: int
    G: np.ndarray = field(repr=False)
    H: np.ndarray = field(repr=False)
    Hx: np.ndarray = field(repr=False)
    n_samples: int = 0
    sum_u: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    sum_uu: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]

    @classmethod
    def zeros(cls, n_features: int, n_dims: int, n_inputs: int) -> SufficientStatistics:
        """Empty statistics (the neutral element of :meth:`merge`)."""
        P = n_features * (n_inputs + 1)
        return cls(
            n_features, n_dims, n_inputs,
            G=np.zeros((P, P)), H=np.zeros((n_features, P)), Hx=np.zeros((n_dims, P)),
            n_samples=0, sum_u=np.zeros(n_inputs), sum_uu=np.zeros((n_inputs, n_inputs)),
        )

    @property
    def n_regressors(self) -> int:
        """P = D (m + 1)."""
        return self.n_features * (self.n_inputs + 1)

    def merge(self, other: SufficientStatistics) -> SufficientStatistics:
        """Sum of two statistics (new object); shapes must agree."""
        if (self.n_features, self.n_dims, self.n_inputs) != (
            other.n_features, other.n_dims, other.n_inputs
        ):
            raise DensnavError(
                "statistics: cannot merge (D, n, m) = "
                f"{(self.n_features, self.n_dims, self.n_inputs)} with "
                f"{(other.n_features, other.n_dims, other.n_inputs)}"
            )
        return SufficientStatistics(
            self.n_features, self.n_dims, self.n_inputs,
            G=self.G + other.G, H=self.H + other.H, Hx=self.Hx + other.Hx,
            n_samples=self.n_samples + other.n_samples,
            sum_u=self.sum_u + other.sum_u, sum_uu=self.sum_uu + other.sum_uu,
        )

    __add__ = merge

    def to_arrays(self, prefix: str = "stats_") -> dict[str, np.ndarray]:
        """Arrays for an artifact (inverse: :meth:`from_arrays`)."""
        return {
            f"{prefix}G": self.G, f"{prefix}H": self.H, f"{prefix}Hx": self.Hx,
            f"{prefix}sum_u": self.sum_u, f"{prefix}sum_uu": self.sum_uu,
            f"{prefix}shape": np.array(
                [self.n_features, self.n_dims, self.n_inputs, self.n_samples], dtype=np.int64
            ),
        }

    @classmethod
    def from_arrays(
        cls, arrays: dict[str, np.ndarray], prefix: str = "stats_"
    ) -> SufficientStatistics:
        """Inverse of :meth:`to_arrays`."""
        D, n, m, N = (int(v) for v in arrays[f"{prefix}shape"])
        return cls(D, n, m, G=arrays[f"{prefix}G"], H=arrays[f"{prefix}H"],
                   Hx=arrays[f"{prefix}Hx"], n_samples=N, sum_u=arrays[f"{prefix}sum_u"],
                   sum_uu=arrays[f"{prefix}sum_uu"])


def input_weights(U: np.ndarray) -> np.ndarray:
    """``w = (1, u_1, ..., u_m)`` per row: (N, m + 1)."""
    return np.hstack([np.ones((U.shape[0], 1)), U])


class StatisticsAccumulator:
    """Accumulate :class:`SufficientStatistics` chunk by chunk.

    Parameters
    ----------
    dictionary
        The dictionary Psi.
    n_inputs
        m.
    method
        ``"auto"`` (moments for :class:`~estimation.dictionaries.ProductDictionary` dictionaries
        when cheaper, else direct), ``"moments"`` or ``"direct"``.
    block_rows
        Rows processed at once inside :meth:`update` (bounds the working memory).
    """

    def __init__(
        self, dictionary: Dictionary, n_inputs: int, method: str = "auto", block_rows: int = 8192
    ) -> None:
        if method not in ("auto", "moments", "direct"):
            raise DensnavError(f"statistics: method must be auto|moments|direct, got {method!r}")
        self.dictionary = dictionary
        self.n_inputs = int(n_inputs)
        self.block_rows = int(block_rows)
        usable = MomentEngine.applies(dictionary, n_inputs)
        if method == "moments" and not usable:
            raise DensnavError(
                f"statistics: method 'moments' needs a product-polynomial dictionary "
                f"(legendre/monomial) of moderate size, got {dictionary.spec}"
            )
        use_moments = method == "moments" or (
            method == "auto" and usable and MomentEngine.pays_off(dictionary, n_inputs)
        )
        self.method = "moments" if use_moments else "direct"
        self._engine = (
            MomentEngine(dictionary, n_inputs, self.block_rows)  # type: ignore[arg-type]
            if self.method == "moments" else None
        )
        D, n, m = dictionary.n_features, dictionary.n_dims, self.n_inputs
        self._stats = SufficientStatistics.zeros(D, n, m)
        if self._engine is not None:
            e = self._engine
            self._mom = np.zeros((e.n_moments, e.n_weights))
        self._pending = False

    @property
    def engine(self) -> MomentEngine | None:
        """The moment engine (None for the direct engine)."""
        return self._engine

    def update(
        self, X: np.ndarray, U: np.ndarray, Xdot: np.ndarray, *, check: str | None = None
    ) -> None:
        """Add the samples (x_k, u_k, xdot_k) (rows, float arrays of validated shapes) to the sums.

        Parameters
        ----------
        X, U, Xdot
            (N, n), (N, m), (N, n).
        check
            None: the rows are known to be finite. Else they are not checked yet and ``check``
            names the caller in the error message. The moment engine then checks its sums
            after the fact instead of the rows (a NaN or Inf anywhere in x, u or xdot makes
            some moment non-finite: x through the row U_1(s), u and xdot through the weights
            against phi_0 = 1); only if they are not finite does it restore the previous sums
            and run the exact :func:`~densnav_data.errors.check_finite` on the rows, which
            names the array and the first bad row. A rejected update leaves the statistics
            as they were. The direct engine checks the rows first.

        Raises
        ------
        DensnavError
            With ``check``: x, u or xdot holds NaN or Inf.
        """
        if self._engine is not None:  # blocks its own rows; input moments: phi_0 = 1
            if check is None:
                self._engine.add_moments(self._mom, X, U, Xdot)
            else:
                saved = self._mom.copy()
                try:
                    with np.errstate(invalid="ignore"):  # Inf rows: inf - inf, quietly
                        self._engine.add_moments(self._mom, X, U, Xdot)
                    if not np.isfinite(self._mom).all():
                        _check_rows(X, U, Xdot, check)
                except BaseException:
                    self._mom[...] = saved
                    raise
            self._stats.n_samples += X.shape[0]
            self._pending = self._pending or X.shape[0] > 0
            return
        if check is not None:
            _check_rows(X, U, Xdot, check)
        for s in range(0, X.shape[0], self.block_rows):
            sl = slice(s, s + self.block_rows)
            x, u, xd = X[sl], U[sl], Xdot[sl]
            self._stats.n_samples += x.shape[0]
            Z = self._regressors(x, u)
            dpsi = np.einsum("ndk,nk->nd", self.dictionary.grad(x), xd)
            st = self._stats
            st.G += Z.T @ Z
            st.H += dpsi.T @ Z
            st.Hx += xd.T @ Z
            st.sum_u += u.sum(axis=0)
            st.sum_uu += u.T @ u

    def update_discrete(self, X: np.ndarray, U: np.ndarray, Xnext: np.ndarray) -> None:
        """Discrete EDMD sums: target Psi(x_next) regressed on z(x, u) (direct engine)."""
        for s in range(0, X.shape[0], self.block_rows):
            sl = slice(s, s + self.block_rows)
            x, u = X[sl], U[sl]
            Z = self._regressors(x, u)
            st = self._stats
            st.G += Z.T @ Z
            st.H += self.dictionary.eval(Xnext[sl]).T @ Z
            st.n_samples += x.shape[0]
            st.sum_u += u.sum(axis=0)
            st.sum_uu += u.T @ u

    def _regressors(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        psi = self.dictionary.eval(x)
        W = input_weights(u)
        return (W[:, :, None] * psi[:, None, :]).reshape(x.shape[0], -1)

    @property
    def statistics(self) -> SufficientStatistics:
        """The statistics accumulated so far (a copy)."""
        st = self._stats
        G, H, Hx = st.G, st.H, st.Hx
        sum_u, sum_uu = st.sum_u.copy(), st.sum_uu.copy()
        if self._engine is not None and self._pending:
            G, H, Hx = self._engine.statistics(self._mom)
            su, suu = self._engine.input_moments(self._mom)
            sum_u += su
            sum_uu += suu
        return SufficientStatistics(
            st.n_features, st.n_dims, st.n_inputs, G=G.copy(), H=H.copy(), Hx=Hx.copy(),
            n_samples=st.n_samples, sum_u=sum_u, sum_uu=sum_uu,
        )


def _check_rows(X: np.ndarray, U: np.ndarray, Xdot: np.ndarray, who: str) -> None:
    check_finite("x", X, who)
    check_finite("u", U, who)
    check_finite("xdot", Xdot, who)


def accumulate(
    dictionary: Dictionary, X: np.ndarray, U: np.ndarray, Xdot: np.ndarray, method: str = "auto"
) -> SufficientStatistics:
    """Statistics of one chunk of (validated) samples."""
    acc = StatisticsAccumulator(dictionary, U.shape[1], method=method)
    acc.update(X, U, Xdot)
    return acc.statistics
