"""Dictionaries of observables with analytic gradients, vectorised over samples.

Every dictionary has the same small interface (rows of samples everywhere):

* ``eval(X)``: (N, n) -> (N, D) values ``Psi(X)``;
* ``grad(X)``: (N, n) -> (N, D, n) gradients, ``grad(X)[k, i, :] = d psi_i / dx (x_k)``;
* ``n_features`` (D), ``n_dims`` (n), ``box``;
* ``spec``: a short string that :func:`make_dictionary` parses back, and ``to_dict()`` for
  artifacts (exact, also for RBFs with given centres).

Dictionaries whose functions are products of 1-D polynomials also implement
:class:`ProductDictionary` (``indices`` and ``univariate_tables``); the exact moment engine of
:mod:`estimation.statistics` uses only that interface.

Kinds: total-degree Legendre polynomials scaled to the box and normalised (``legendre:8``,
the default; Gram matrix = identity), raw monomials (``monomial:8``), Gaussian RBFs with a
constant function (``rbf:grid=10,width=0.25``), and an orthonormalised wrapper of any of them
(``ortho:rbf:grid=10,width=0.25``), and multi-resolution RBFs refined on the objective's peaks
(``mrrbf:...``, see :mod:`estimation.rbf`).
"""

from __future__ import annotations

import itertools
import math
import re
from typing import Any, Protocol, runtime_checkable

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box, as_rows
from densnav_data.limits import MAX_DEGREE, MAX_DICTIONARY, check_count
from estimation.quadrature import box_quadrature, gram_matrix
from estimation.rbf import RBFDictionary, parse_mrrbf_spec

#: rows evaluated at a time by the polynomial dictionaries (measured: 4,096 rows of a 35-term
#: 4-D dictionary take 0.6 s per 1.7 M rows, the whole array at once 5.3 s)
EVAL_BLOCK_ROWS = 4096


@runtime_checkable
class Dictionary(Protocol):
    """The dictionary interface (see the module docstring)."""

    box: Box

    @property
    def n_features(self) -> int: ...

    @property
    def n_dims(self) -> int: ...

    @property
    def spec(self) -> str: ...

    def eval(self, X: np.ndarray) -> np.ndarray: ...

    def grad(self, X: np.ndarray) -> np.ndarray: ...

    def to_dict(self) -> dict[str, Any]: ...


@runtime_checkable
class ProductDictionary(Protocol):
    """Optional interface: ``psi_i(x) = prod_k f_{k, a_ik}(x_k)`` with 1-D polynomials.

    ``indices`` (D, n) holds the multi-indices ``a_i``; ``f_{k, a}`` is a polynomial of degree
    at most ``a`` in ``x_k``. ``univariate_tables(X)`` returns the values and x-derivatives of
    the 1-D factors, each (N, n, K) with ``K > indices.max()``. Products of such dictionaries
    are polynomials of total degree <= twice the largest ``indices.sum(axis=1)``, which is
    what the moment engine of :mod:`estimation.statistics` exploits.
    """

    box: Box
    indices: np.ndarray

    def univariate_tables(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def total_degree_indices(n: int, degree: int) -> np.ndarray:
    """Multi-indices (D, n) with total degree <= ``degree``, graded then lexicographic."""
    out = []
    for d in range(degree + 1):
        for combo in itertools.product(range(d + 1), repeat=n):
            if sum(combo) == d:
                out.append(combo[::-1])
    rows = sorted(set(out), key=lambda a: (sum(a), tuple(-v for v in a)))
    return np.asarray(rows, dtype=np.int64).reshape(-1, n)


class _PolynomialDictionary:
    """Shared machinery: products of 1-D polynomial families over multi-indices."""

    kind = ""

    def __init__(self, box: Box, degree: int) -> None:
        if not isinstance(degree, int | np.integer) or isinstance(degree, bool) or degree < 0:
            raise DensnavError(f"{self.kind}: degree must be an integer >= 0, got {degree!r}")
        check_count(f"{self.kind}:{degree} degree", int(degree), MAX_DEGREE)
        check_count(f"{self.kind}:{degree} in {box.n} dimensions: the number of functions",
                    math.comb(int(degree) + box.n, box.n), MAX_DICTIONARY)
        self.box = box
        self.degree = int(degree)
        self.indices = total_degree_indices(box.n, self.degree)

    @property
    def n_features(self) -> int:
        return self.indices.shape[0]

    @property
    def n_dims(self) -> int:
        return self.box.n

    @property
    def spec(self) -> str:
        return f"{self.kind}:{self.degree}"

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "degree": self.degree, "box": self.box.to_dict()}

    def univariate_tables(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """1-D factor values and x-derivatives, each (N, n, degree + 1).

        ``psi_a(x) = prod_k V[:, k, a_k]`` (the :class:`ProductDictionary` interface).
        """
        raise NotImplementedError

    def univariate_values(self, X: np.ndarray) -> np.ndarray:
        """The 1-D factor values of :meth:`univariate_tables` alone (what ``eval`` needs)."""
        return self.univariate_tables(X)[0]

    def eval(self, X: np.ndarray) -> np.ndarray:
        X = as_rows(X, self.n_dims, self.spec)
        out = np.empty((X.shape[0], self.n_features))
        for rows in _blocks(X.shape[0]):
            # (features, rows) products of contiguous gathered rows: 8x faster than gathering
            # along the last axis of the whole (N, n, degree + 1) table (memory-bound)
            VT = self.univariate_values(X[rows]).transpose(1, 2, 0)
            block = np.ones((self.n_features, VT.shape[2]))
            for k in range(self.n_dims):
                block *= VT[k][self.indices[:, k]]
            out[rows] = block.T
        return out

    def grad(self, X: np.ndarray) -> np.ndarray:
        X = as_rows(X, self.n_dims, self.spec)
        n = self.n_dims
        out = np.empty((X.shape[0], self.n_features, n))
        for rows in _blocks(X.shape[0]):
            V, dV = (t.transpose(1, 2, 0) for t in self.univariate_tables(X[rows]))
            factors = [V[k][self.indices[:, k]] for k in range(n)]
            dfactors = [dV[k][self.indices[:, k]] for k in range(n)]
            for j in range(n):
                g = dfactors[j].copy()
                for k in range(n):
                    if k != j:
                        g *= factors[k]
                out[rows, :, j] = g.T
        return out


def _blocks(n_rows: int) -> list[slice]:
    """Row blocks of :data:`EVAL_BLOCK_ROWS` (the products stay in cache)."""
    return [slice(s, min(s + EVAL_BLOCK_ROWS, n_rows)) for s in range(0, n_rows, EVAL_BLOCK_ROWS)]


class LegendreDictionary(_PolynomialDictionary):
    """Total-degree Legendre polynomials on the box, orthonormal in L2(box).

    ``psi_a(x) = prod_k sqrt((2 a_k + 1) / w_k) P_{a_k}(s_k)``, ``s_k = 2 (x_k - lo_k) / w_k - 1``.
    """

    kind = "legendre"

    def univariate_values(self, X: np.ndarray) -> np.ndarray:
        lo, w = self.box.lo_array, self.box.widths
        S = 2.0 * (X - lo) / w - 1.0
        N, n = X.shape
        d = self.degree
        P = np.empty((N, n, d + 1))
        P[..., 0] = 1.0
        if d >= 1:
            P[..., 1] = S
        for a in range(1, d):
            P[..., a + 1] = ((2 * a + 1) * S * P[..., a] - a * P[..., a - 1]) / (a + 1)
        return P * np.sqrt((2 * np.arange(d + 1) + 1)[None, :] / w[:, None])

    def univariate_tables(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo, w = self.box.lo_array, self.box.widths
        S = 2.0 * (X - lo) / w - 1.0
        N, n = X.shape
        d = self.degree
        P = np.empty((N, n, d + 1))
        dP = np.empty((N, n, d + 1))
        P[..., 0] = 1.0
        dP[..., 0] = 0.0
        if d >= 1:
            P[..., 1] = S
            dP[..., 1] = 1.0
        for a in range(1, d):
            P[..., a + 1] = ((2 * a + 1) * S * P[..., a] - a * P[..., a - 1]) / (a + 1)
            dP[..., a + 1] = dP[..., a - 1] + (2 * a + 1) * P[..., a]
        norm = np.sqrt((2 * np.arange(d + 1) + 1)[None, :] / w[:, None])  # (n, d+1)
        return P * norm, dP * norm * (2.0 / w)[:, None]


class MonomialDictionary(_PolynomialDictionary):
    """Raw monomials ``x^a`` of total degree <= ``degree`` (the paper's coefficient matching)."""

    kind = "monomial"

    def univariate_tables(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = self.degree
        powers = np.arange(d + 1)
        V = X[..., None] ** powers
        dV = np.zeros_like(V)
        if d >= 1:
            dV[..., 1:] = powers[1:] * X[..., None] ** powers[:-1]
        return V, dV


class OrthonormalDictionary:
    """``Psi~ = T Psi`` with ``T = chol(M)^{-1}``, so that ``int Psi~ Psi~^T = I`` on the box.

    Conditioning decides whether the LP solvers work at all (``docs/estimation.md``); this
    wrapper makes any dictionary well conditioned without changing its span.
    """

    kind = "ortho"

    def __init__(self, base: Dictionary, quadrature_nodes: int = 40) -> None:
        self.base = base
        self.box = base.box
        self.quadrature_nodes = int(quadrature_nodes)
        M = gram_matrix(base.eval, box_quadrature(base.box, self.quadrature_nodes))
        try:
            R = np.linalg.cholesky(M)
        except np.linalg.LinAlgError as exc:
            raise DensnavError(
                f"ortho:{base.spec}: Gram matrix is not positive definite (functions are "
                "linearly dependent on the box)"
            ) from exc
        self.transform = np.linalg.inv(R)  # (D, D): Psi~ = T Psi

    @property
    def n_features(self) -> int:
        return self.base.n_features

    @property
    def n_dims(self) -> int:
        return self.base.n_dims

    @property
    def spec(self) -> str:
        return f"ortho:{self.base.spec}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "ortho",
            "base": self.base.to_dict(),
            "quadrature_nodes": self.quadrature_nodes,
        }

    def eval(self, X: np.ndarray) -> np.ndarray:
        return self.base.eval(X) @ self.transform.T

    def grad(self, X: np.ndarray) -> np.ndarray:
        return np.einsum("ij,njk->nik", self.transform, self.base.grad(X))


_SPEC_RE = re.compile(r"^(legendre|monomial):(\d+)$")


def _parse_kv(text: str, spec: str) -> dict[str, str]:
    out = {}
    for part in filter(None, text.split(",")):
        if "=" not in part:
            raise DensnavError(f"dictionary spec {spec!r}: expected key=value, got {part!r}")
        k, v = part.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def make_dictionary(spec: str | dict[str, Any], box: Box) -> Dictionary:
    """Build a dictionary from a spec string (``legendre:8``, ``monomial:8``,
    ``rbf:grid=10,width=0.25``, ``ortho:<spec>``) or from a ``to_dict()`` mapping.

    Raises
    ------
    DensnavError
        If the spec does not parse; the message names the spec and the accepted forms.
    """
    if isinstance(spec, dict):
        return dictionary_from_dict(spec, box)
    if not isinstance(spec, str):
        raise DensnavError(f"dictionary spec must be a string like 'legendre:8', got {spec!r}")
    spec = spec.strip()
    if spec.startswith("ortho:"):
        return OrthonormalDictionary(make_dictionary(spec[len("ortho:") :], box))
    m = _SPEC_RE.match(spec)
    if m:
        cls = LegendreDictionary if m.group(1) == "legendre" else MonomialDictionary
        return cls(box, int(m.group(2)))
    if spec.startswith("rbf:"):
        kv = _parse_kv(spec[4:], spec)
        unknown = set(kv) - {"grid", "width"}
        if unknown or "grid" not in kv or "width" not in kv:
            raise DensnavError(
                f"dictionary spec {spec!r}: rbf takes grid=INT,width=FLOAT "
                "(e.g. rbf:grid=10,width=0.25)"
            )
        try:
            return RBFDictionary.on_grid(box, int(kv["grid"]), float(kv["width"]))
        except ValueError as exc:
            raise DensnavError(f"dictionary spec {spec!r}: {exc}") from exc
    if spec.startswith("mrrbf:"):
        return parse_mrrbf_spec(spec, box)
    raise DensnavError(
        f"dictionary spec {spec!r} does not parse; use legendre:DEG, monomial:DEG, "
        "rbf:grid=K,width=W, mrrbf:grid=K,width=W,levels=W1/W2,half=H,peaks=X/Y or ortho:<spec>"
    )


def dictionary_from_dict(d: dict[str, Any], box: Box | None = None) -> Dictionary:
    """Inverse of ``Dictionary.to_dict()`` (exact, including given RBF centres)."""
    try:
        kind = d["kind"]
        box = Box.from_dict(d["box"]) if "box" in d else box
        if kind == "ortho":
            return OrthonormalDictionary(
                dictionary_from_dict(d["base"], box), d["quadrature_nodes"]
            )
        if box is None:
            raise DensnavError(f"dictionary {d!r}: no box given")
        if kind == "legendre":
            return LegendreDictionary(box, d["degree"])
        if kind == "monomial":
            return MonomialDictionary(box, d["degree"])
        if kind == "rbf":
            return RBFDictionary(
                box,
                np.asarray(d["centers"]),
                np.asarray(d["widths"]),
                d.get("constant", True),
                d.get("label"),
            )
    except KeyError as exc:
        raise DensnavError(f"dictionary description is missing field {exc}") from exc
    except (TypeError, ValueError, AttributeError) as exc:
        raise DensnavError(f"dictionary description has a field of the wrong type ({exc})"
                           ) from exc
    raise DensnavError(f"dictionary kind {kind!r} is unknown (legendre, monomial, rbf, ortho)")
