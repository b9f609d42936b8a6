"""Unsafe sets X_a (disks / balls and boxes), each with its gamma of eq. (9).

``gamma = 0`` is a hard constraint (rho = 0 on grid points of X_a plus int_{X_a} rho <= 0);
``gamma > 0`` bounds the occupation int_{X_a} rho <= gamma (probabilistic safety). Each region
provides ``contains(X)``, ``depth(X)`` (penetration depth and its gradient), ``points(box)``
(extra points inside the region for the pointwise constraint) and ``quadrature(box)`` (a rule
for int_{X_a cap box}).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.quadrature import Quadrature, box_quadrature
from synthesis.spec import as_rows, check_keys, kind_of, number, vector

REGION_KINDS = ("disk", "box")


@dataclass
class Region:
    """An unsafe set with its gamma; ``margin`` grows it for the pointwise hard constraint."""

    kind: ClassVar[str] = ""
    name: str
    gamma: float
    margin: float = 0.0
    spec: dict[str, Any] = field(default_factory=dict)

    def contains(self, X: np.ndarray, grow: float = 0.0) -> np.ndarray:
        raise NotImplementedError

    def depth(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Penetration depth (N,) of the rows of X (positive inside, minus the distance to
        the boundary outside, for a disk; the smallest gap to a face, for a box) and its
        gradient (N, n). Only the region's own leading coordinates of X are read."""
        raise NotImplementedError

    def points(self, box: Box, per_dim: int = 9) -> np.ndarray:
        """A small grid of points inside the (grown) region and the domain."""
        sub = self.bounding_box(box, self.margin)
        P = sub.grid(per_dim)
        return P[self.contains(P, self.margin)]

    def bounding_box(self, box: Box, grow: float = 0.0) -> Box:
        raise NotImplementedError

    def intersects_boxes(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Whether the closed region meets each closed box ``[lo_k, hi_k]`` (rows of (N, n))."""
        raise NotImplementedError

    def quadrature(self, box: Box, nodes: int = 40) -> Quadrature:
        """Gauss rule on the bounding box, masked to the region (default)."""
        q = box_quadrature(self.bounding_box(box), nodes)
        mask = self.contains(q.points)
        return Quadrature(q.points[mask], q.weights[mask])

    def to_dict(self) -> dict[str, Any]:
        return dict(self.spec)


@dataclass
class DiskRegion(Region):
    kind: ClassVar[str] = "disk"
    center: np.ndarray = field(default_factory=lambda: np.zeros(2))
    radius: float = 0.0

    def contains(self, X, grow=0.0):
        X = as_rows(X, self.center.shape[0], f"unsafe {self.name}")
        return np.sum((X - self.center) ** 2, axis=1) <= (self.radius + grow) ** 2

    def depth(self, X):
        k = self.center.shape[0]
        d = np.asarray(X, dtype=float)[:, :k] - self.center
        nrm = np.sqrt(np.einsum("ij,ij->i", d, d)) + 1e-12
        grad = np.zeros(np.shape(X))
        grad[:, :k] = -d / nrm[:, None]
        return self.radius - nrm, grad

    def intersects_boxes(self, lo, hi):
        nearest = np.clip(self.center, lo, hi)  # the box's point closest to the centre
        return np.sum((nearest - self.center) ** 2, axis=1) <= self.radius ** 2

    def bounding_box(self, box, grow=0.0):
        r = self.radius + grow
        lo = np.maximum(box.lo_array, self.center - r)
        hi = np.minimum(box.hi_array, self.center + r)
        return Box(tuple(lo), tuple(hi))

    def quadrature(self, box, nodes=40):
        if self.center.shape[0] != 2:
            return super().quadrature(box, nodes)
        # polar Gauss rule (exact for smooth integrands on the disk), masked to the domain
        s, w = np.polynomial.legendre.leggauss(nodes)
        r = 0.5 * self.radius * (s + 1.0)
        wr = 0.5 * self.radius * w * r
        th = np.linspace(0.0, 2 * np.pi, 2 * nodes, endpoint=False)
        R, TH = np.meshgrid(r, th, indexing="ij")
        r_, th_ = R.ravel(), TH.ravel()
        P = self.center + np.stack([r_ * np.cos(th_), r_ * np.sin(th_)], 1)
        W = np.repeat(wr, th.size) * (2 * np.pi / th.size)
        mask = box.contains(P)
        return Quadrature(P[mask], W[mask])


@dataclass
class BoxRegion(Region):
    kind: ClassVar[str] = "box"
    lo: np.ndarray = field(default_factory=lambda: np.zeros(2))
    hi: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def contains(self, X, grow=0.0):
        X = as_rows(X, self.lo.shape[0], f"unsafe {self.name}")
        return np.all((X >= self.lo - grow) & (X <= self.hi + grow), axis=1)

    def depth(self, X):
        k = self.lo.shape[0]
        Y = np.asarray(X, dtype=float)[:, :k]
        gaps = np.concatenate([Y - self.lo, self.hi - Y], axis=1)  # inside: all positive
        j = np.argmin(gaps, axis=1)
        rows = np.arange(Y.shape[0])
        grad = np.zeros(np.shape(X))
        grad[rows, j % k] = np.where(j < k, 1.0, -1.0)
        return gaps[rows, j], grad

    def intersects_boxes(self, lo, hi):
        return np.all((lo <= self.hi) & (hi >= self.lo), axis=1)

    def bounding_box(self, box, grow=0.0):
        lo = np.maximum(box.lo_array, self.lo - grow)
        hi = np.minimum(box.hi_array, self.hi + grow)
        return Box(tuple(lo), tuple(hi))

    def quadrature(self, box, nodes=40):
        return box_quadrature(self.bounding_box(box), nodes)


def parse_region(d: dict[str, Any], box: Box, where: str, index: int) -> Region:
    """Build an unsafe region from its table (gamma >= 0, inside or overlapping the domain)."""
    kind = kind_of(d, REGION_KINDS, where)
    n = box.n
    common = ("kind", "gamma", "name", "margin")
    name = str(d.get("name", f"unsafe[{index}]"))
    if "gamma" not in d:
        raise DensnavError(f"{where}: missing required key 'gamma' (0 = hard, > 0 = probabilistic)")
    gamma = number(d["gamma"], f"{where}.gamma", nonnegative=True)
    margin = number(d.get("margin", 0.0), f"{where}.margin", nonnegative=True)
    if kind == "disk":
        check_keys(d, common + ("center", "radius"), where, ("center", "radius"))
        c = vector(d["center"], n, f"{where}.center")
        r = number(d["radius"], f"{where}.radius", positive=True)
        reg: Region = DiskRegion(name, gamma, margin, dict(d), center=c, radius=r)
    else:
        check_keys(d, common + ("lo", "hi"), where, ("lo", "hi"))
        lo, hi = vector(d["lo"], n, f"{where}.lo"), vector(d["hi"], n, f"{where}.hi")
        if np.any(lo >= hi):
            raise DensnavError(f"{where}: need lo < hi, got lo={lo.tolist()}, hi={hi.tolist()}")
        reg = BoxRegion(name, gamma, margin, dict(d), lo=lo, hi=hi)
    bb_lo = np.maximum(box.lo_array, reg.bounding_box(Box.cube(n, 1e9)).lo_array)
    bb_hi = np.minimum(box.hi_array, reg.bounding_box(Box.cube(n, 1e9)).hi_array)
    if np.any(bb_lo >= bb_hi):
        raise DensnavError(
            f"{where}: region {name!r} does not intersect the domain {box.to_dict()}")
    return reg
