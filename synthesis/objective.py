"""The objective m(x, t) = sum_i w_i(t) b_i(x) (Assumptions 1 and 2 of the paper).

Spatial bases ``b_i``: ``gaussian`` (amplitude exp(-scale ||x - c||^2)), ``polynomial``
(sum of coefficient * x^power), ``disk`` and ``box`` indicators (of the shapes of
:mod:`densnav_data.geometry`).

Temporal weights ``w_i`` solve a linear ODE (Assumption 2). Every weight is held as a linear
state-space system ``s' = F s``, ``s(0) = s0``, ``w = e . s``, which gives its order K (the ODE
``w^(K) = sum_k a_k w^(k)`` from the characteristic polynomial of F, Cayley-Hamilton), its
derivatives at 0 (``e F^k s0``) and its values. Kinds: ``exp`` (rate), ``cos`` / ``sin``
(omega), ``exp_cos`` / ``exp_sin`` (rate, omega), ``sum`` and ``product`` of weights, and ``ode``
(companion ``coefficients`` a_0..a_{K-1} with ``initial`` = w(0), .., w^(K-1)(0), or a general
state ``matrix`` with ``initial`` state; w is the first state).

Two kinds are not linear ODEs and only the clock program (``docs/clock.md``) takes them:
``table`` (``times``, ``values``: linear interpolation, the first value before the first time;
after the last time ``values[-1] exp(-rate (t - t_last))`` with ``rate`` >= 0, default 0, which
needs a last value of 0) and ``piecewise`` (``times`` t_1 < ... < t_{P-1} and ``pieces``, P
weights of any kind evaluated at the absolute time: piece p on [t_p, t_{p+1})).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from densnav_data.errors import DensnavError
from densnav_data.geometry import Ball, Box, as_rows
from synthesis.spec import check_keys, kind_of, number, vector
from synthesis.timeweights import ClockWeight, PiecewiseWeight, TableWeight

BASIS_KINDS = ("gaussian", "polynomial", "disk", "box")
WEIGHT_KINDS = ("exp", "cos", "sin", "exp_cos", "exp_sin", "sum", "product", "ode", "table",
                "piecewise")



# ----------------------------------------------------------------------------- bases
class Basis:
    """A spatial basis function ``b(X) -> (N,)``."""

    kind = ""
    n: int

    def __call__(self, X: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        raise NotImplementedError

    @property
    def max_abs(self) -> float:
        """An upper bound on |b| over the whole space (used for Monte-Carlo tail bounds)."""
        raise NotImplementedError

    @property
    def smooth(self) -> bool:
        return True


@dataclass
class GaussianBasis(Basis):
    """``amplitude * exp(-scale ||x - center||^2)``."""

    center: np.ndarray
    scale: float
    amplitude: float = 1.0
    kind = "gaussian"

    @property
    def n(self) -> int:  # type: ignore[override]
        return self.center.shape[0]

    def __call__(self, X: np.ndarray) -> np.ndarray:
        X = as_rows(X, self.n, "gaussian basis")
        return self.amplitude * np.exp(-self.scale * np.sum((X - self.center) ** 2, axis=1))

    @property
    def max_abs(self) -> float:
        return abs(self.amplitude)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "gaussian", "center": self.center.tolist(), "scale": self.scale,
                "amplitude": self.amplitude}


@dataclass
class PolynomialBasis(Basis):
    """``sum_k coefficients[k] * prod_j x_j^powers[k, j]``."""

    powers: np.ndarray
    coefficients: np.ndarray
    kind = "polynomial"
    _bound: float = np.inf

    @property
    def n(self) -> int:  # type: ignore[override]
        return self.powers.shape[1]

    def __call__(self, X: np.ndarray) -> np.ndarray:
        X = as_rows(X, self.n, "polynomial basis")
        out = np.zeros(X.shape[0])
        for c, p in zip(self.coefficients, self.powers, strict=True):
            out += c * np.prod(X ** p, axis=1)
        return out

    @property
    def max_abs(self) -> float:
        return self._bound

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "polynomial", "powers": self.powers.tolist(),
                "coefficients": self.coefficients.tolist()}


@dataclass
class IndicatorBasis(Basis):
    """Indicator of a shape (a ``disk`` / ball or a ``box``) times ``amplitude``."""

    shape: Ball | Box
    amplitude: float = 1.0

    @property
    def kind(self) -> str:  # type: ignore[override]
        return self.shape.kind

    @property
    def n(self) -> int:  # type: ignore[override]
        return self.shape.n

    @property
    def center(self) -> np.ndarray | None:
        """The centre the indicator is radially symmetric about (a disk's), else None."""
        return self.shape.radial_center

    def __call__(self, X: np.ndarray) -> np.ndarray:
        X = as_rows(X, self.n, f"{self.kind} basis")
        return self.amplitude * self.shape.contains(X).astype(float)

    @property
    def max_abs(self) -> float:
        return abs(self.amplitude)

    @property
    def smooth(self) -> bool:
        return False

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, **self.shape.to_dict(), "amplitude": self.amplitude}


def parse_basis(d: dict[str, Any], box: Box, where: str) -> Basis:
    """Build a basis from its table; centres must lie in the domain."""
    kind = kind_of(d, BASIS_KINDS, where)
    n = box.n
    if kind == "gaussian":
        check_keys(d, ("kind", "center", "scale", "amplitude"), where, ("center", "scale"))
        c = vector(d["center"], n, f"{where}.center")
        if not box.contains(c[None, :])[0]:
            raise DensnavError(
                f"{where}.center: {c.tolist()} lies outside the domain {box.to_dict()}")
        return GaussianBasis(c, number(d["scale"], f"{where}.scale", positive=True),
                             number(d.get("amplitude", 1.0), f"{where}.amplitude"))
    if kind == "polynomial":
        check_keys(d, ("kind", "powers", "coefficients"), where, ("powers", "coefficients"))
        try:
            P = np.asarray(d["powers"], dtype=int).reshape(-1, n)
        except (TypeError, ValueError) as exc:
            raise DensnavError(f"{where}.powers: expected a list of {n}-integer lists") from exc
        if np.any(P < 0):
            raise DensnavError(f"{where}.powers: powers must be >= 0, got {P.tolist()}")
        C = vector(d["coefficients"], P.shape[0], f"{where}.coefficients")
        corner = np.maximum(np.abs(box.lo_array), np.abs(box.hi_array))
        bound = float(np.sum(np.abs(C) * np.prod(corner ** P, axis=1)))
        return PolynomialBasis(P, C, _bound=bound)
    if kind == "disk":
        check_keys(d, ("kind", "center", "radius", "amplitude"), where, ("center", "radius"))
        c = vector(d["center"], n, f"{where}.center")
        if not box.contains(c[None, :])[0]:
            raise DensnavError(
                f"{where}.center: {c.tolist()} lies outside the domain {box.to_dict()}")
        return IndicatorBasis(Ball(tuple(c), number(d["radius"], f"{where}.radius", positive=True)),
                              number(d.get("amplitude", 1.0), f"{where}.amplitude"))
    check_keys(d, ("kind", "lo", "hi", "amplitude"), where, ("lo", "hi"))
    lo, hi = vector(d["lo"], n, f"{where}.lo"), vector(d["hi"], n, f"{where}.hi")
    if np.any(lo >= hi):
        raise DensnavError(f"{where}: need lo < hi, got lo={lo.tolist()}, hi={hi.tolist()}")
    return IndicatorBasis(Box(tuple(lo), tuple(hi)),
                          number(d.get("amplitude", 1.0), f"{where}.amplitude"))


# ----------------------------------------------------------------------------- weights
class Weight:
    """A temporal weight ``w(t)`` solving a linear ODE; state-space ``(F, s0, e)``.

    Attributes
    ----------
    F, s0, e
        ``s' = F s``, ``s(0) = s0``, ``w = e . s``.
    """

    def __init__(self, F: np.ndarray, s0: np.ndarray, e: np.ndarray, spec: dict[str, Any]) -> None:
        self.F = np.atleast_2d(np.asarray(F, dtype=float))
        self.s0 = np.asarray(s0, dtype=float).reshape(-1)
        self.e = np.asarray(e, dtype=float).reshape(-1)
        self.spec = spec
        eig, V = np.linalg.eig(self.F)
        self.eigenvalues = eig
        # modal form w(t) = Re sum_k a_k exp(mu_k t), computed once (value() is called per
        # control step by the baselines); None when F is not safely diagonalisable
        self._modes = ((eig, (self.e @ V) * np.linalg.solve(V, self.s0))
                       if np.linalg.cond(V) < 1e8 else None)
        if np.max(eig.real) > 1e-12:
            raise DensnavError(
                f"weight {spec}: grows in time (eigenvalue {eig[np.argmax(eig.real)]:.3g}); "
                "Assumption 1 needs bounded derivatives"
            )

    # --- ODE view (Assumption 2)
    @property
    def order(self) -> int:
        """K: the order of the linear ODE w^(K) = sum_k a_k w^(k)."""
        return self.F.shape[0]

    @property
    def coefficients(self) -> np.ndarray:
        """a_0..a_{K-1} with ``w^(K) = sum_k a_k w^(k)`` (Cayley-Hamilton)."""
        p = np.real(np.poly(self.F))  # s^K + p1 s^(K-1) + ... + pK
        K = self.order
        return np.array([-p[K - k] for k in range(K)])

    def derivatives_at_zero(self, k_max: int | None = None) -> np.ndarray:
        """``w(0), w'(0), ..., w^(k_max)(0)`` (default k_max = K - 1)."""
        k_max = self.order - 1 if k_max is None else k_max
        out, s = [], self.s0.copy()
        for _ in range(k_max + 1):
            out.append(float(self.e @ s))
            s = self.F @ s
        return np.asarray(out)

    @property
    def decay_rate(self) -> float:
        """sigma = -max Re(eigenvalue of F) >= 0: |w^(k)(t)| <= C_k exp(-sigma t)."""
        return float(max(0.0, -np.max(self.eigenvalues.real)))

    def envelope_constants(self, k_max: int | None = None) -> np.ndarray:
        """C_k >= sup_t |w^(k)(t)| exp(sigma t), k = 0..k_max (modal bound, else sampled)."""
        k_max = self.order - 1 if k_max is None else k_max
        mu, V = np.linalg.eig(self.F)
        sigma = self.decay_rate
        if np.linalg.cond(V) < 1e8:
            amp = np.abs(self.e @ V) * np.abs(np.linalg.solve(V, self.s0))
            return np.array([float(np.sum(amp * np.abs(mu) ** k)) for k in range(k_max + 1)])
        scale = 1.0 / max(1e-3, np.min(np.abs(mu[np.abs(mu) > 1e-12]), initial=1.0))
        t = np.linspace(0.0, 60.0 * scale, 20001)
        out = []
        for k in range(k_max + 1):
            Fk = np.linalg.matrix_power(self.F, k)
            vals = np.array([self.e @ Fk @ scipy.linalg.expm(self.F * ti) @ self.s0 for ti in t])
            out.append(1.05 * float(np.max(np.abs(vals) * np.exp(sigma * t))))
        return np.asarray(out)

    def integral(self) -> float:
        """int_0^inf w(t) dt (Abel sense when not decaying): -e F^{-1} s0."""
        return float(-self.e @ np.linalg.lstsq(self.F, self.s0, rcond=None)[0])

    def tail_integral(self, T: float) -> float:
        """``int_T^inf w(t) dt``: ``-e F^{-1} expm(F T) s0`` (nan when w does not decay)."""
        if np.max(self.eigenvalues.real) >= 0:
            return float("nan")
        return float(-self.e @ np.linalg.solve(self.F, scipy.linalg.expm(self.F * T) @ self.s0))

    def tail_abs_bound(self, T: float) -> float:
        """An upper bound on int_T^inf |w(t)| dt (inf if w does not decay)."""
        sigma = self.decay_rate
        if sigma <= 0:
            return float("inf")
        return float(self.envelope_constants(0)[0] * np.exp(-sigma * T) / sigma)

    # --- values
    def value(self, t: np.ndarray | float) -> np.ndarray:
        """w(t), vectorised over t."""
        t = np.asarray(t, dtype=float)
        flat = t.reshape(-1)
        if self._modes is not None:
            mu, a = self._modes
            vals = np.real(np.exp(np.outer(flat, mu)) @ a)
        else:
            vals = np.array([self.e @ scipy.linalg.expm(self.F * ti) @ self.s0 for ti in flat])
        return vals.reshape(t.shape)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.spec)


def _exp_cos(rate: float, omega: float, amp: float, phase_sin: bool) -> tuple:
    F = np.array([[-rate, -omega], [omega, -rate]])
    # s = amp e^{-rate t} (cos wt, sin wt)
    s0 = np.array([amp, 0.0])
    e = np.array([0.0, 1.0]) if phase_sin else np.array([1.0, 0.0])
    return F, s0, e


def _parse_clock_weight(kind: str, d: dict[str, Any], where: str) -> ClockWeight:
    spec = dict(d)
    if kind == "table":
        check_keys(d, ("kind", "times", "values", "rate"), where, ("times", "values"))
        times = vector(d["times"], None, f"{where}.times")
        if times.size < 1 or np.any(np.diff(times) <= 0) or times[0] < 0:
            raise DensnavError(f"{where}.times: need ascending times >= 0, got {times.tolist()}")
        values = vector(d["values"], times.size, f"{where}.values")
        rate = number(d.get("rate", 0.0), f"{where}.rate", nonnegative=True)
        if rate == 0 and values[-1] != 0:
            raise DensnavError(f"{where}: the last value {values[-1]:g} never decays; give "
                               "'rate' > 0 or end the table at 0")
        return TableWeight(times, values, rate, spec)
    check_keys(d, ("kind", "times", "pieces"), where, ("times", "pieces"))
    times = vector(d["times"], None, f"{where}.times")
    if times.size < 1 or np.any(np.diff(times) <= 0) or times[0] <= 0:
        raise DensnavError(f"{where}.times: need ascending breakpoints > 0, got "
                           f"{times.tolist()}")
    pieces = d["pieces"]
    if not isinstance(pieces, list) or len(pieces) != times.size + 1:
        raise DensnavError(f"{where}.pieces: need {times.size + 1} weights for "
                           f"{times.size} breakpoints")
    return PiecewiseWeight(times, [parse_weight(w, f"{where}.pieces[{k}]")
                                   for k, w in enumerate(pieces)], spec)


def parse_weight(d: dict[str, Any], where: str) -> Weight | ClockWeight:
    """Build a weight from its table (see the module docstring for the vocabulary)."""
    kind = kind_of(d, WEIGHT_KINDS, where)
    if kind in ("table", "piecewise"):
        return _parse_clock_weight(kind, d, where)
    spec = dict(d)
    if kind == "exp":
        check_keys(d, ("kind", "rate", "amplitude"), where, ("rate",))
        rate = number(d["rate"], f"{where}.rate", positive=True)
        amp = number(d.get("amplitude", 1.0), f"{where}.amplitude")
        return Weight([[-rate]], [amp], [1.0], spec)
    if kind in ("cos", "sin"):
        check_keys(d, ("kind", "omega", "amplitude"), where, ("omega",))
        om = number(d["omega"], f"{where}.omega", positive=True)
        amp = number(d.get("amplitude", 1.0), f"{where}.amplitude")
        return Weight(*_exp_cos(0.0, om, amp, kind == "sin"), spec)
    if kind in ("exp_cos", "exp_sin"):
        check_keys(d, ("kind", "rate", "omega", "amplitude"), where, ("rate", "omega"))
        rate = number(d["rate"], f"{where}.rate", positive=True)
        om = number(d["omega"], f"{where}.omega", positive=True)
        amp = number(d.get("amplitude", 1.0), f"{where}.amplitude")
        return Weight(*_exp_cos(rate, om, amp, kind == "exp_sin"), spec)
    if kind in ("sum", "product"):
        check_keys(d, ("kind", "terms"), where, ("terms",))
        terms = d["terms"]
        if not isinstance(terms, list) or len(terms) < 1:
            raise DensnavError(f"{where}.terms: expected a non-empty list of weights")
        parts = [parse_weight(t, f"{where}.terms[{k}]") for k, t in enumerate(terms)]
        if any(isinstance(p, ClockWeight) for p in parts):
            raise DensnavError(f"{where}.terms: table and piecewise weights cannot be summed "
                               "or multiplied (write them as one table or piecewise weight)")
        if kind == "sum":
            F = scipy.linalg.block_diag(*[p.F for p in parts])
            return Weight(F, np.concatenate([p.s0 for p in parts]),
                          np.concatenate([p.e for p in parts]), spec)
        F, s0, e = parts[0].F, parts[0].s0, parts[0].e
        for p in parts[1:]:
            F = np.kron(F, np.eye(p.order)) + np.kron(np.eye(F.shape[0]), p.F)
            s0, e = np.kron(s0, p.s0), np.kron(e, p.e)
        return Weight(F, s0, e, spec)
    # ode
    check_keys(d, ("kind", "coefficients", "matrix", "initial"), where, ("initial",))
    if ("coefficients" in d) == ("matrix" in d):
        raise DensnavError(f"{where}: give exactly one of 'coefficients' (companion) or 'matrix'")
    if "coefficients" in d:
        a = vector(d["coefficients"], None, f"{where}.coefficients")
        K = a.shape[0]
        if K < 1:
            raise DensnavError(f"{where}.coefficients: need at least one coefficient")
        F = np.zeros((K, K))
        F[:-1, 1:] = np.eye(K - 1)
        F[-1, :] = a
    else:
        try:
            F = np.asarray(d["matrix"], dtype=float)
        except (TypeError, ValueError) as exc:
            raise DensnavError(f"{where}.matrix: expected a square matrix of numbers") from exc
        if F.ndim != 2 or F.shape[0] != F.shape[1] or not np.all(np.isfinite(F)):
            raise DensnavError(
                f"{where}.matrix: expected a finite square matrix, got {d['matrix']!r}")
        K = F.shape[0]
    s0 = vector(d["initial"], K, f"{where}.initial")
    e = np.zeros(K)
    e[0] = 1.0
    return Weight(F, s0, e, spec)


# ----------------------------------------------------------------------------- terms
@dataclass
class ObjectiveTerm:
    """One term ``w(t) b(x)`` of the objective."""

    basis: Basis
    weight: Weight | ClockWeight

    @property
    def order(self) -> int:
        return self.weight.order

    def to_dict(self) -> dict[str, Any]:
        return {"basis": self.basis.to_dict(), "weight": self.weight.to_dict()}


def parse_term(d: dict[str, Any], box: Box, where: str) -> ObjectiveTerm:
    check_keys(d, ("basis", "weight"), where, ("basis", "weight"))
    return ObjectiveTerm(parse_basis(d["basis"], box, f"{where}.basis"),
                         parse_weight(d["weight"], f"{where}.weight"))
