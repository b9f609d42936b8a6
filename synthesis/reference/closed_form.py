"""The closed-form reference: the single integrator with a radial objective.

For ``x' = u``, ``|u_j| <= u_max`` and every basis radially non-increasing about one common
centre c with non-negative weights, the point of the reachable box ``x0 + [-t u_max, t u_max]^n``
closest to c is ``clip(c, x0 - t u_max, x0 + t u_max)``, and one trajectory (each coordinate at
full speed towards c_j until it arrives) passes through all of them, so it maximises
``b(x(t))`` at every t simultaneously (``docs/reference.md``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from synthesis.reference.model import attribute, basis_of


def integral_of_weight(w: Callable, t0: np.ndarray, t1: float) -> np.ndarray:
    """``int_{t0}^{t1} w`` per entry of t0 (t1 may be inf: doubling segments until negligible)."""
    t0 = np.asarray(t0, dtype=float)
    s, gw = np.polynomial.legendre.leggauss(16)

    def seg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        mid, half = 0.5 * (a + b), 0.5 * (b - a)
        T = mid[:, None] + half[:, None] * s[None, :]
        return half * (w(T.ravel()).reshape(T.shape) @ gw)

    if np.isfinite(t1):
        total = np.zeros_like(t0)
        edges = np.linspace(0.0, 1.0, 65)
        for k in range(64):
            a = t0 + (t1 - t0) * edges[k]
            b = t0 + (t1 - t0) * edges[k + 1]
            total += seg(a, b)
        return total
    total = np.zeros_like(t0)
    a, length = t0.copy(), 1.0
    for _ in range(60):
        part = seg(a, a + length)
        total += part
        a = a + length
        if np.all(np.abs(part) <= 1e-13 * np.maximum(np.abs(total), 1e-300)) and length > 1e3:
            return total
        length *= 1.5
    raise DensnavError("reference: the objective weights do not decay; pass a finite horizon")


def infinite_end(weights: list[Callable], rel: float = 1e-8) -> float:
    """A time after which every weight's remaining integral is below ``rel`` of its total."""
    ends = []
    for w in weights:
        total = float(integral_of_weight(w, np.zeros(1), np.inf)[0])
        hi = 1.0
        while abs(float(integral_of_weight(w, np.array([hi]), np.inf)[0])) > rel * abs(total):
            hi *= 2.0
            if hi > 1e8:
                raise DensnavError("reference: the objective weights decay too slowly")
        ends.append(hi)
    return max(ends)


def radial_center(term: Any, box: Any) -> np.ndarray | None:
    """Centre ``c`` if the term's basis is radially non-increasing about ``c`` (else None)."""
    b = basis_of(term)
    cand = None
    for obj in (b, getattr(b, "__self__", None), term, attribute(term, "basis_spec", "spec")):
        c = attribute(obj, "center", "centre")
        if c is not None:
            cand = np.asarray(c, dtype=float).ravel()
            break
    if cand is None or cand.shape[0] != box.n:
        return None
    # numerical check: b(c + r v) depends on r only and does not increase with r
    rng = np.random.default_rng(7)
    r = np.linspace(0.0, float(np.max(box.widths)) * 1.5, 41)
    V = rng.normal(size=(6, box.n))
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    P = cand[None, None, :] + r[None, :, None] * V[:, None, :]
    vals = np.asarray(b(P.reshape(-1, box.n)), dtype=float).reshape(6, r.size)
    scale = max(1e-12, float(np.abs(vals).max()))
    if np.abs(vals - vals[:1]).max() > 1e-9 * scale:
        return None
    if np.any(np.diff(vals, axis=1) > 1e-12 * scale):
        return None
    return cand


def closed_form_single_integrator(
    basis: Callable[[np.ndarray], np.ndarray],
    weight: Callable[[np.ndarray], np.ndarray],
    center: np.ndarray,
    u_max: float | np.ndarray,
    X0: np.ndarray,
    horizon: float | None = None,
    nodes: int = 24,
) -> np.ndarray:
    """``J_ref(x0) = int_0^T w(t) b(clip(c, x0 - t u_max, x0 + t u_max)) dt`` per row of X0.

    Valid for ``x' = u``, ``|u_j| <= u_max``, ``b`` radially non-increasing about ``c`` and
    ``w >= 0``. Integrated piecewise between the coordinates' arrival times with ``nodes``
    Gauss points per piece (the integrand is smooth there), then the parked tail exactly
    ``b(c) int_{t_arrive}^T w``.
    """
    X0 = np.atleast_2d(np.asarray(X0, dtype=float))
    c = np.asarray(center, dtype=float)
    T = np.inf if horizon is None else float(horizon)
    u_max = np.broadcast_to(np.asarray(u_max, dtype=float), c.shape)
    arrive = np.abs(c[None, :] - X0) / u_max  # (R, n)
    brk = np.sort(np.concatenate([np.zeros((X0.shape[0], 1)), arrive], axis=1), axis=1)
    brk = np.minimum(brk, T)
    s, gw = np.polynomial.legendre.leggauss(nodes)
    total = np.zeros(X0.shape[0])
    for k in range(brk.shape[1] - 1):
        a, b = brk[:, k], brk[:, k + 1]
        half = 0.5 * (b - a)
        t = 0.5 * (a + b)[:, None] + half[:, None] * s[None, :]  # (R, q)
        X = np.clip(c[None, None, :], X0[:, None, :] - t[..., None] * u_max,
                    X0[:, None, :] + t[..., None] * u_max)
        vals = np.asarray(basis(X.reshape(-1, c.size)), dtype=float).reshape(t.shape)
        wv = weight(t.ravel()).reshape(t.shape)
        total += half * ((wv * vals) @ gw)
    t_arr = brk[:, -1]
    bc = float(np.asarray(basis(c[None, :]), dtype=float)[0])
    live = t_arr < T
    if np.any(live):
        total[live] += bc * integral_of_weight(weight, t_arr[live], T)
    return total
