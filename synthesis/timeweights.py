"""Weights given in time rather than by a linear ODE: ``table`` and ``piecewise``.

They have a value at every time, tail integrals and bounds (what the evaluation's tail and the
clock program need), and no state-space form: only the clock program takes them
(``docs/clock.md``). Parsing is in :mod:`synthesis.objective` (``parse_weight``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: Gauss nodes per piece for the integrals of piecewise weights
PIECE_NODES = 64


class ClockWeight:
    """A weight given by values in time rather than a linear ODE (``table``, ``piecewise``):
    ``value(t)``, ``tail_integral(T)``, ``tail_abs_bound(T)``, ``integral()``. It has no
    state-space form (``stationary`` is False, ``order`` 0): only the clock program takes it."""

    stationary = False
    order = 0

    def __init__(self, spec: dict[str, Any]) -> None:
        self.spec = spec

    def value(self, t: np.ndarray | float) -> np.ndarray:
        raise NotImplementedError

    def tail_integral(self, T: float) -> float:
        raise NotImplementedError

    def tail_abs_bound(self, T: float) -> float:
        raise NotImplementedError

    def integral(self) -> float:
        return self.tail_integral(0.0)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.spec)


class TableWeight(ClockWeight):
    """Linear interpolation of ``values`` at ``times``; ``values[-1] exp(-rate (t - t_last))``
    after the last time."""

    def __init__(self, times: np.ndarray, values: np.ndarray, rate: float,
                 spec: dict[str, Any]) -> None:
        super().__init__(spec)
        self.times, self.values, self.rate = times, values, float(rate)

    def value(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        out = np.interp(t, self.times, self.values)
        late = t > self.times[-1]
        return np.where(late, self.values[-1] * np.exp(-self.rate * np.where(
            late, t - self.times[-1], 0.0)), out)

    def _integral(self, T: float, f: Any) -> float:
        tl, vl = float(self.times[-1]), float(self.values[-1])
        tail = 0.0 if vl == 0.0 else f(vl) * np.exp(-self.rate * max(T - tl, 0.0)) / self.rate
        if T >= tl:
            return float(tail)
        knots = np.concatenate([[T], self.times[self.times > T]])
        vals = np.interp(knots, self.times, self.values)
        # exact for the linear pieces when f is the identity; |.| is bounded by the trapezoid
        # of |values| (a linear piece's |.| is convex)
        return float(np.sum(0.5 * (f(vals[1:]) + f(vals[:-1])) * np.diff(knots)) + tail)

    def tail_integral(self, T: float) -> float:
        return self._integral(T, lambda v: v)

    def tail_abs_bound(self, T: float) -> float:
        return self._integral(T, np.abs)


class PiecewiseWeight(ClockWeight):
    """Piece p (a weight of any kind, at the absolute time) on ``[t_p, t_{p+1})``."""

    def __init__(self, times: np.ndarray, pieces: list[Any], spec: dict[str, Any]) -> None:
        super().__init__(spec)
        self.times, self.pieces = times, pieces

    def value(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        which = np.searchsorted(self.times, t, side="right")
        out = np.zeros(t.shape)
        for p, piece in enumerate(self.pieces):
            sel = which == p
            if np.any(sel):
                out[sel] = piece.value(t[sel])
        return out

    def _integral(self, T: float, f: Any, last: Any) -> float:
        s, w = np.polynomial.legendre.leggauss(PIECE_NODES)
        edges = np.concatenate([[0.0], self.times])
        total = 0.0
        for p, piece in enumerate(self.pieces[:-1]):
            a, b = max(float(edges[p]), T), float(edges[p + 1])
            if b > a:
                x = 0.5 * (a + b) + 0.5 * (b - a) * s
                total += 0.5 * (b - a) * float(w @ f(piece.value(x)))
        return total + float(last(max(T, float(self.times[-1]))))

    def tail_integral(self, T: float) -> float:
        return self._integral(T, lambda v: v, self.pieces[-1].tail_integral)

    def tail_abs_bound(self, T: float) -> float:
        # Gauss sums of |w| on the smooth pieces, the last piece's own bound
        return self._integral(T, np.abs, self.pieces[-1].tail_abs_bound)
