"""Geometry shared by every stage: rows of points, boxes and balls.

Arrays of points are rows of samples, (N, n) (:func:`as_rows`). Two shapes, :class:`Box` (the
state domain X = [lo, hi], box obstacles and box indicators) and :class:`Ball` (disks,
absorbing neighbourhoods), share one small interface (:class:`Shape`): membership
(``contains``, optionally grown), penetration depth and distance with their gradients,
bounding box, restriction to the leading coordinates (position space), an outline in the
plane of the first two coordinates, and integration rules (``rule``: nodes and weights on the
shape, intersected with a box). Unsafe sets, objective indicators, baseline obstacles, the
safety filter and the absorbing set of the stabilisers are all built on them
(``docs/architecture.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from densnav_data.errors import DensnavError


def as_rows(X: Any, n: int, where: str) -> np.ndarray:
    """Points as a float (N, n) array of rows.

    A 1-D array is one point when ``n > 1`` and a column of N points when ``n == 1``; anything
    else of the wrong shape raises a :class:`DensnavError` naming ``where``.
    """
    X = np.asarray(X, dtype=float)
    if X.ndim == 1:
        X = X[:, None] if n == 1 else X[None, :]
    if X.ndim != 2 or X.shape[1] != n:
        raise DensnavError(f"{where}: expected samples of shape (N, {n}), got {X.shape}")
    return X


def _gauss_tensor(lo: np.ndarray, hi: np.ndarray, nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Tensor Gauss-Legendre nodes (Q, n) and weights (Q,) on the box [lo, hi]."""
    if nodes < 1:
        raise DensnavError(f"quadrature: nodes_per_dim must be >= 1, got {nodes}")
    s, w = np.polynomial.legendre.leggauss(nodes)
    axes, weights = [], []
    for a, b in zip(lo, hi, strict=True):
        axes.append(0.5 * (b - a) * s + 0.5 * (a + b))
        weights.append(0.5 * (b - a) * w)
    mesh = np.meshgrid(*axes, indexing="ij")
    wmesh = np.meshgrid(*weights, indexing="ij")
    points = np.stack([m.ravel() for m in mesh], axis=1)
    wts = np.prod(np.stack([m.ravel() for m in wmesh], axis=1), axis=1)
    return points, wts


class Shape(Protocol):
    """What a region of the state space offers (rows of samples everywhere).

    ``kind`` ("box" or "disk"), ``n`` (its dimension); ``contains(X, grow)`` (N,) membership of
    the rows of X in the set grown by ``grow``; ``depth(X)`` the penetration depth (positive
    inside) and ``distance(X)`` the Euclidean distance to the set (0 inside), each with its
    gradient (N, X.shape[1]), reading only the shape's own leading coordinates of X;
    ``intersects_boxes(lo, hi)`` (N,) whether the closed set meets each closed box
    ``[lo_k, hi_k]`` (again on the leading coordinates of the (N, >= n) corners);
    ``bounding_box(grow)``; ``leading(k)`` the shape in the first k coordinates;
    ``radial_center`` the centre about which the set is radially symmetric (None for a box);
    ``outline(count)`` a closed polyline in the plane of the first two coordinates;
    ``rule(nodes, within)`` integration nodes and weights on the shape (cap ``within``);
    ``to_dict()`` its parameters.
    """

    kind: str

    @property
    def n(self) -> int: ...

    @property
    def radial_center(self) -> np.ndarray | None: ...

    def contains(self, X: np.ndarray, grow: float = 0.0) -> np.ndarray: ...

    def depth(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def distance(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def intersects_boxes(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray: ...

    def bounding_box(self, grow: float = 0.0) -> Box: ...

    def leading(self, k: int) -> Shape: ...

    def outline(self, count: int = 65) -> np.ndarray: ...

    def rule(self, nodes: int, within: Box | None = None) -> tuple[np.ndarray, np.ndarray]: ...

    def to_dict(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class Box:
    """An axis-aligned box ``[lo_1, hi_1] x ... x [lo_n, hi_n]``.

    Parameters
    ----------
    lo, hi
        Lower and upper corners, each of shape (n,), with ``lo < hi`` componentwise.
    """

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    kind = "box"

    def __post_init__(self) -> None:
        lo = tuple(float(v) for v in np.atleast_1d(self.lo))
        hi = tuple(float(v) for v in np.atleast_1d(self.hi))
        if len(lo) != len(hi) or not lo:
            raise DensnavError(f"box: lo {lo} and hi {hi} must have the same non-zero length")
        if not all(np.isfinite(lo + hi)):
            raise DensnavError(f"box: bounds must be finite, got lo={lo}, hi={hi}")
        if any(a >= b for a, b in zip(lo, hi, strict=True)):
            raise DensnavError(f"box: need lo < hi in every coordinate, got lo={lo}, hi={hi}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)
        for name, v in (("_lo", lo), ("_hi", hi)):
            a = np.asarray(v)
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @classmethod
    def cube(cls, n: int, half_width: float = 1.0) -> Box:
        """The cube ``[-half_width, half_width]^n``."""
        return cls((-half_width,) * n, (half_width,) * n)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Box:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(tuple(d["lo"]), tuple(d["hi"]))
        except (KeyError, TypeError) as exc:
            raise DensnavError(f"box: expected {{'lo': [...], 'hi': [...]}}, got {d!r}") from exc

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-able form ``{"lo": [...], "hi": [...]}``."""
        return {"lo": list(self.lo), "hi": list(self.hi)}

    @property
    def n(self) -> int:
        """Dimension of the box."""
        return len(self.lo)

    @property
    def lo_array(self) -> np.ndarray:
        return np.asarray(self.lo)

    @property
    def hi_array(self) -> np.ndarray:
        return np.asarray(self.hi)

    @property
    def widths(self) -> np.ndarray:
        return self.hi_array - self.lo_array

    @property
    def volume(self) -> float:
        return float(np.prod(self.widths))

    @property
    def radial_center(self) -> None:
        """None: a box indicator is not radially symmetric."""
        return None

    def contains(self, X: np.ndarray, grow: float = 0.0) -> np.ndarray:
        """Boolean mask (N,) of the rows of ``X`` (N, n) inside the box (grown by ``grow``)."""
        X = as_rows(X, self.n, "box")
        return np.all((X >= self._lo - grow) & (X <= self._hi + grow), axis=1)

    def depth(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The smallest gap to a face (positive inside) and its gradient (N, X.shape[1])."""
        k = self.n
        Y = np.asarray(X, dtype=float)[:, :k]
        gaps = np.concatenate([Y - self._lo, self._hi - Y], axis=1)  # inside: all positive
        j = np.argmin(gaps, axis=1)
        rows = np.arange(Y.shape[0])
        grad = np.zeros(np.shape(X))
        grad[rows, j % k] = np.where(j < k, 1.0, -1.0)
        return gaps[rows, j], grad

    def distance(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Euclidean distance (N,) to the box (0 inside) and its gradient (N, X.shape[1]).

        The distance to a convex set is C^1 outside it: grad d = (x - proj(x)) / d."""
        k = self.n
        Y = np.asarray(X, dtype=float)[:, :k]
        diff = Y - np.clip(Y, self._lo, self._hi)
        d = np.linalg.norm(diff, axis=1)
        grad = np.zeros(np.shape(X))
        grad[:, :k] = np.divide(diff, d[:, None], out=np.zeros_like(diff), where=d[:, None] > 0)
        return d, grad

    def intersects_boxes(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(N,) whether the box meets each closed box ``[lo_k, hi_k]`` (leading coordinates)."""
        k = self.n
        lo, hi = np.asarray(lo, dtype=float)[:, :k], np.asarray(hi, dtype=float)[:, :k]
        return np.all((lo <= self._hi) & (hi >= self._lo), axis=1)

    def bounding_box(self, grow: float = 0.0) -> Box:
        return self if grow == 0 else Box(tuple(self._lo - grow), tuple(self._hi + grow))

    def intersect(self, other: Box) -> Box | None:
        """The intersection with ``other`` (None when it has no interior)."""
        lo = np.maximum(self._lo, other._lo)
        hi = np.minimum(self._hi, other._hi)
        return None if np.any(lo >= hi) else Box(tuple(lo), tuple(hi))

    def leading(self, k: int) -> Box:
        """The box in the first ``k`` coordinates."""
        return Box(self.lo[:k], self.hi[:k])

    def outline(self, count: int = 5) -> np.ndarray:
        """The rectangle of the first two coordinates, closed: (5, 2) corners."""
        (a, b), (c, d) = self.lo[:2], self.hi[:2]
        return np.array([[a, b], [c, b], [c, d], [a, d], [a, b]], dtype=float)

    def rule(self, nodes: int, within: Box | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Tensor Gauss-Legendre rule, ``nodes`` per axis, on the box (cap ``within``)."""
        box = self if within is None else self.intersect(within)
        if box is None:
            return np.zeros((0, self.n)), np.zeros(0)
        return _gauss_tensor(box._lo, box._hi, nodes)

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` points uniformly distributed in the box, shape (size, n)."""
        return self.lo_array + rng.random((size, self.n)) * self.widths

    def grid(self, points_per_dim: int) -> np.ndarray:
        """A tensor grid with ``points_per_dim`` points per axis, including the faces; (P^n, n)."""
        axes = [np.linspace(a, b, points_per_dim) for a, b in zip(self.lo, self.hi, strict=True)]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)

    def check_dim(self, n: int, what: str) -> None:
        """Raise a :class:`DensnavError` naming ``what`` if ``n`` differs from the box dimension."""
        if n != self.n:
            raise DensnavError(
                f"{what}: state dimension {n} does not match the box dimension {self.n}"
            )


@dataclass(frozen=True)
class Ball:
    """The closed ball (a disk in 2-D) ``||x - center|| <= radius``.

    Parameters
    ----------
    center
        (n,) centre.
    radius
        Radius (> 0).
    """

    center: tuple[float, ...]
    radius: float
    kind = "disk"

    def __post_init__(self) -> None:
        c = tuple(float(v) for v in np.atleast_1d(self.center))
        r = float(self.radius)
        if not c or not all(np.isfinite(c)) or not (np.isfinite(r) and r > 0):
            raise DensnavError(f"ball: need a finite centre and radius > 0, got {c}, {r}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "radius", r)
        a = np.asarray(c)
        a.setflags(write=False)
        object.__setattr__(self, "_c", a)

    def to_dict(self) -> dict[str, Any]:
        return {"center": list(self.center), "radius": self.radius}

    @property
    def n(self) -> int:
        return len(self.center)

    @property
    def center_array(self) -> np.ndarray:
        return np.asarray(self.center)

    @property
    def radial_center(self) -> np.ndarray:
        return self.center_array

    def contains(self, X: np.ndarray, grow: float = 0.0) -> np.ndarray:
        """Boolean mask (N,): ``||x - center|| <= radius + grow``."""
        X = as_rows(X, self.n, "ball")
        return np.sum((X - self._c) ** 2, axis=1) <= (self.radius + grow) ** 2

    def interior(self, X: np.ndarray) -> np.ndarray:
        """Boolean mask (N,) of the open ball ``||x - center|| < radius``."""
        d = np.asarray(X) - self._c
        return np.einsum("ij,ij->i", d, d) < self.radius**2

    def depth(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``radius - ||x - center||`` (positive inside) and its gradient (N, X.shape[1])."""
        k = self.n
        d = np.asarray(X, dtype=float)[:, :k] - self._c
        nrm = np.sqrt(np.einsum("ij,ij->i", d, d)) + 1e-12
        grad = np.zeros(np.shape(X))
        grad[:, :k] = -d / nrm[:, None]
        return self.radius - nrm, grad

    def intersects_boxes(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(N,) whether the ball meets each closed box ``[lo_k, hi_k]`` (leading coordinates):
        the box's point nearest the centre lies in the ball."""
        k = self.n
        lo, hi = np.asarray(lo, dtype=float)[:, :k], np.asarray(hi, dtype=float)[:, :k]
        nearest = np.clip(self._c, lo, hi)
        return np.sum((nearest - self._c) ** 2, axis=1) <= self.radius**2

    def distance(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (N,) to the ball (0 inside) and its gradient (N, X.shape[1]): the outward
        unit normal direction (0 at the centre)."""
        k = self.n
        diff = np.asarray(X, dtype=float)[:, :k] - self._c
        r = np.linalg.norm(diff, axis=1)
        grad = np.zeros(np.shape(X))
        grad[:, :k] = np.divide(diff, r[:, None], out=np.zeros_like(diff), where=r[:, None] > 0)
        return np.maximum(r - self.radius, 0.0), grad

    def bounding_box(self, grow: float = 0.0) -> Box:
        r = self.radius + grow
        return Box(tuple(self._c - r), tuple(self._c + r))

    def leading(self, k: int) -> Ball:
        """The ball in the first ``k`` coordinates."""
        return Ball(self.center[:k], self.radius)

    def outline(self, count: int = 65) -> np.ndarray:
        """The circle of the first two coordinates, closed: (count, 2) points."""
        th = np.linspace(0.0, 2 * np.pi, count)
        return self._c[:2] + self.radius * np.stack([np.cos(th), np.sin(th)], 1)

    def circle(self, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """2-D: ``count`` points on the boundary (at mid-arc), their arc-length weights and the
        outward unit normals."""
        th = np.linspace(0.0, 2 * np.pi, count, endpoint=False) + np.pi / count
        out = np.stack([np.cos(th), np.sin(th)], axis=1)
        return self._c + self.radius * out, np.full(count, 2 * np.pi * self.radius / count), out

    def rule(self, nodes: int, within: Box | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Integration rule on the ball (cap ``within``): in 2-D the polar Gauss rule (exact for
        smooth integrands on the disk, ``nodes`` radii x ``2 nodes`` angles), masked to
        ``within``; otherwise the tensor Gauss rule on the bounding box, masked to the ball."""
        if self.n != 2:
            box = self.bounding_box() if within is None else self.bounding_box().intersect(within)
            if box is None:
                return np.zeros((0, self.n)), np.zeros(0)
            P, W = box.rule(nodes)
            mask = self.contains(P)
            return P[mask], W[mask]
        s, w = np.polynomial.legendre.leggauss(nodes)
        r = 0.5 * self.radius * (s + 1.0)
        wr = 0.5 * self.radius * w * r
        th = np.linspace(0.0, 2 * np.pi, 2 * nodes, endpoint=False)
        R, TH = np.meshgrid(r, th, indexing="ij")
        r_, th_ = R.ravel(), TH.ravel()
        P = self._c + np.stack([r_ * np.cos(th_), r_ * np.sin(th_)], 1)
        W = np.repeat(wr, th.size) * (2 * np.pi / th.size)
        if within is None:
            return P, W
        mask = within.contains(P)
        return P[mask], W[mask]
