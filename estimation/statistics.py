"""Sufficient statistics of generator EDMD with control, accumulated chunk by chunk.

The regression of DESIGN section 3 is ``dPsi_k ~ L z_k`` with the regressor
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
* ``"moments"``: for the polynomial dictionaries (``legendre:d``, ``monomial:d``) every product
  ``psi_i psi_k`` and ``(d_l psi_i) psi_k`` is a polynomial of degree <= 2d, so all the sums above
  are linear maps of the weighted moments ``sum_k c_k phi(x_k)`` of ONE degree-2d basis phi
  (the same family), with the 12 weight vectors ``c in {w_a w_b, xdot_l w_a}``. The linearisation
  coefficients are exact (1-D tensors, by Gauss quadrature for Legendre, integer shifts for
  monomials). Cost ~ N D_2d (m+1)(m+2)/2 + n (m+1), i.e. ~N 1.8e3 instead of ~N 1.5e4 for
  ``legendre:8`` in 2-D. This is what makes the fit as cheap as evaluating the dictionary and one
  GEMM ``Psi^T Psi`` (tests/benchmarks/bench_fit.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from densnav_data.errors import DensnavError
from estimation.dictionaries import (
    Dictionary,
    LegendreDictionary,
    MonomialDictionary,
)

_MOMENT_TENSOR_LIMIT = 5e7  # max entries of the moment contraction; above it use "direct"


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


class _MomentEngine:
    """Exact moment-based accumulation for Legendre / monomial total-degree dictionaries."""

    def __init__(self, dictionary: LegendreDictionary | MonomialDictionary, n_inputs: int) -> None:
        self.dictionary = dictionary
        self.n = dictionary.n_dims
        self.m = n_inputs
        d = dictionary.degree
        self.L = 2 * d + 1
        self.big = type(dictionary)(dictionary.box, 2 * d)
        self.T, self.Td = self._tensors()
        self._vander: str | None = None
        self._norms: list[np.ndarray] = []
        self._check_vander()
        m1 = n_inputs + 1
        self.pairs = [(a, b) for a in range(m1) for b in range(a, m1)]

    def _tensors(self) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Per-dimension (d+1, d+1, 2d+1) coefficients of phi_a phi_b and phi_a' phi_b."""
        d, L = self.dictionary.degree, self.L
        T, Td = [], []
        if isinstance(self.dictionary, MonomialDictionary):
            t = np.zeros((d + 1, d + 1, L))
            td = np.zeros((d + 1, d + 1, L))
            for a in range(d + 1):
                for b in range(d + 1):
                    t[a, b, a + b] = 1.0
                    if a >= 1:
                        td[a, b, a + b - 1] = float(a)
            return [t] * self.n, [td] * self.n
        # Legendre: orthonormal on each interval, coefficients are integrals (exact Gauss rule:
        # integrand degree <= 4d, so 2d + 1 nodes suffice).
        q = 2 * d + 2
        s, w = np.polynomial.legendre.leggauss(q)
        box = self.dictionary.box
        Xn = np.empty((q, self.n))
        W = np.empty((q, self.n))
        for k in range(self.n):
            half = 0.5 * (box.hi[k] - box.lo[k])
            Xn[:, k] = half * s + 0.5 * (box.hi[k] + box.lo[k])
            W[:, k] = half * w
        V, dV = self.big.univariate_tables(Xn)  # (q, n, L): orthonormal 1-D families
        for k in range(self.n):
            v, dv, wk = V[:, k, :], dV[:, k, :], W[:, k]
            T.append(np.einsum("q,qa,qb,ql->abl", wk, v[:, : d + 1], v[:, : d + 1], v))
            Td.append(np.einsum("q,qa,qb,ql->abl", wk, dv[:, : d + 1], v[:, : d + 1], v))
        return T, Td

    @staticmethod
    def fits(dictionary: Dictionary, n_inputs: int) -> bool:
        if type(dictionary) not in (LegendreDictionary, MonomialDictionary):
            return False
        d, n = dictionary.degree, dictionary.n_dims
        nw = (n_inputs + 1) * (n_inputs + 2) // 2 + n * (n_inputs + 1)
        if nw * float(d + 1) ** (2 * n) * (2 * d + 1) > _MOMENT_TENSOR_LIMIT:
            return False
        # multiply-adds per sample: moments nw (2d+1)^n against ~ (m+1)^2 D^2 / 2 + (m+1) D^2
        D = dictionary.n_features
        m1 = n_inputs + 1
        return nw * float(2 * d + 1) ** n < (m1 * m1 / 2 + m1) * D * D

    def _contract(self, full: np.ndarray, tensors: list[np.ndarray]) -> np.ndarray:
        """(nw, L, .., L) moments -> (nw, D, D) sums of products, with per-dimension tensors."""
        R = full
        for t in tensors:
            R = np.tensordot(R, t, axes=([1], [2]))  # consumes the next l axis, appends (a, b)
        idx = self.dictionary.indices
        sel = []
        for k in range(self.n):
            sel += [idx[:, k][:, None], idx[:, k][None, :]]
        return R[(slice(None),) + tuple(sel)]

    @property
    def n_weights(self) -> int:
        return len(self.pairs) + self.n * (self.m + 1)

    def moments(self, X: np.ndarray, C: np.ndarray) -> np.ndarray:
        """Weighted tensor moments ``sum_k C[k, w] prod_i phi_{l_i}(x_k,i)``: (nw, L, .., L).

        Built from the 1-D tables only (never the D_2d products): a Khatri-Rao product of the
        weights with the first n - 1 tables, then one GEMM with the last table.
        """
        tables = [np.ascontiguousarray(self._table(X, k)) for k in range(self.n)]
        width = C.shape[1] * self.L ** (self.n - 1)
        sub = max(128, int(2**18 // width))  # Khatri-Rao block stays in cache for its GEMM
        mom = np.zeros((width, self.L))
        for s in range(0, X.shape[0], sub):
            A = C[s:s + sub]
            rows = A.shape[0]
            for k in range(self.n - 1):
                A = (A[:, :, None] * tables[k][s:s + sub, None, :]).reshape(rows, -1)
            mom += A.T @ tables[self.n - 1][s:s + sub]
        return mom.reshape((C.shape[1],) + (self.L,) * self.n)

    def _table(self, X: np.ndarray, k: int) -> np.ndarray:
        """1-D table (N, L) of the degree-2d family in coordinate k.

        numpy's Vandermonde builders (contiguous recurrence, values only) with the dictionary's
        own scaling; checked against the dictionary's ``univariate_tables`` at construction.
        """
        if self._vander is None:
            return self.big.univariate_tables(X)[0][:, k, :]
        lo, w = self.dictionary.box.lo[k], self.dictionary.box.widths[k]
        if self._vander == "legendre":
            return np.polynomial.legendre.legvander(2.0 * (X[:, k] - lo) / w - 1.0, self.L - 1) * (
                self._norms[k]
            )
        return np.polynomial.polynomial.polyvander(X[:, k], self.L - 1)

    def _check_vander(self) -> None:
        """Use the fast tables only if they reproduce the dictionary's tables exactly."""
        box = self.dictionary.box
        kind = "legendre" if isinstance(self.dictionary, LegendreDictionary) else "monomial"
        self._vander = kind
        self._norms = [np.sqrt((2 * np.arange(self.L) + 1) / box.widths[k]) for k in range(self.n)]
        probe = box.lo_array + np.linspace(0.05, 0.95, 7)[:, None] * box.widths
        ref = self.big.univariate_tables(probe)[0]
        fast = np.stack([self._table(probe, k) for k in range(self.n)], axis=1)
        if not np.allclose(fast, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max()):
            self._vander = None

    def statistics(self, mom: np.ndarray) -> tuple[np.ndarray, ...]:
        """Assemble G, H, Hx from summed moments (weights ordered as in :meth:`weights`)."""
        D, n, m1 = self.dictionary.n_features, self.n, self.m + 1
        P = D * m1
        nG = len(self.pairs)
        blocks = self._contract(mom[:nG], self.T)
        G = np.empty((P, P))
        for p, (a, b) in enumerate(self.pairs):
            G[a * D:(a + 1) * D, b * D:(b + 1) * D] = blocks[p]
            G[b * D:(b + 1) * D, a * D:(a + 1) * D] = blocks[p].T
        H = np.zeros((D, P))
        mom_H = mom[nG:]
        for l in range(n):
            tens = [self.Td[k] if k == l else self.T[k] for k in range(n)]
            hb = self._contract(mom_H[l * m1:(l + 1) * m1], tens)  # (m1, D, D)
            for a in range(m1):
                H[:, a * D:(a + 1) * D] += hb[a]
        idx = self.dictionary.indices
        Hx = mom_H[(slice(None),) + tuple(idx.T)].reshape(n, P)
        return G, H, Hx

    def weights(self, U: np.ndarray, Xdot: np.ndarray) -> np.ndarray:
        """Weight columns (N, nw): pairs w_a w_b (for G), then xdot_l w_a, l-major (H, Hx)."""
        W = input_weights(U)
        CG = np.stack([W[:, a] * W[:, b] for a, b in self.pairs], axis=1)
        CH = (Xdot[:, :, None] * W[:, None, :]).reshape(U.shape[0], -1)
        return np.hstack([CG, CH])


class StatisticsAccumulator:
    """Accumulate :class:`SufficientStatistics` chunk by chunk.

    Parameters
    ----------
    dictionary
        The dictionary Psi.
    n_inputs
        m.
    method
        ``"auto"`` (moments for polynomial dictionaries when small enough, else direct),
        ``"moments"`` or ``"direct"``.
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
        usable = _MomentEngine.fits(dictionary, n_inputs)
        if method == "moments" and not usable:
            raise DensnavError(
                f"statistics: method 'moments' needs a legendre/monomial dictionary of moderate "
                f"size, got {dictionary.spec}"
            )
        use_moments = method == "moments" or (method == "auto" and usable)
        self.method = "moments" if use_moments else "direct"
        self._engine = _MomentEngine(dictionary, n_inputs) if self.method == "moments" else None
        D, n, m = dictionary.n_features, dictionary.n_dims, self.n_inputs
        self._stats = SufficientStatistics.zeros(D, n, m)
        if self._engine is not None:
            e = self._engine
            self._mom = np.zeros((e.n_weights,) + (e.L,) * n)
        self._pending = False

    def update(self, X: np.ndarray, U: np.ndarray, Xdot: np.ndarray) -> None:
        """Add the samples (x_k, u_k, xdot_k) (rows; already validated) to the sums."""
        for s in range(0, X.shape[0], self.block_rows):
            sl = slice(s, s + self.block_rows)
            x, u, xd = X[sl], U[sl], Xdot[sl]
            if self._engine is not None:
                self._mom += self._engine.moments(x, self._engine.weights(u, xd))
                self._pending = True
            else:
                Z = self._regressors(x, u)
                dpsi = np.einsum("ndk,nk->nd", self.dictionary.grad(x), xd)
                st = self._stats
                st.G += Z.T @ Z
                st.H += dpsi.T @ Z
                st.Hx += xd.T @ Z
            self._stats.n_samples += x.shape[0]
            self._stats.sum_u += u.sum(axis=0)
            self._stats.sum_uu += u.T @ u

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
        if self._engine is not None and self._pending:
            G, H, Hx = self._engine.statistics(self._mom)
        return SufficientStatistics(
            st.n_features, st.n_dims, st.n_inputs, G=G.copy(), H=H.copy(), Hx=Hx.copy(),
            n_samples=st.n_samples, sum_u=st.sum_u.copy(), sum_uu=st.sum_uu.copy(),
        )


def accumulate(
    dictionary: Dictionary, X: np.ndarray, U: np.ndarray, Xdot: np.ndarray, method: str = "auto"
) -> SufficientStatistics:
    """Statistics of one chunk of (validated) samples."""
    acc = StatisticsAccumulator(dictionary, U.shape[1], method=method)
    acc.update(X, U, Xdot)
    return acc.statistics
