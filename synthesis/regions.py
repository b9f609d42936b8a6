"""Unsafe sets X_a (disks / balls and boxes), each with its gamma of eq. (9).

``gamma = 0`` is a hard constraint (rho = 0 on grid points of X_a plus int_{X_a} rho <= 0);
``gamma > 0`` bounds the occupation int_{X_a} rho <= gamma (probabilistic safety). A region is a
shape of :mod:`densnav_data.geometry` (``contains``, ``depth``, ``distance``...) with its name,
gamma and margin; it adds ``points(box)`` (extra points inside the region for the pointwise
constraint) and ``quadrature(box)`` (a rule for int_{X_a cap box}).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.geometry import Ball, Box, Shape
from estimation.quadrature import Quadrature
from synthesis.spec import check_keys, kind_of, number, vector

REGION_KINDS = ("disk", "box")


@dataclass
class Region:
    """An unsafe set: a ``shape`` with its ``gamma``; ``margin`` grows it for the pointwise
    hard constraint; ``spec`` is the table it was read from."""

    name: str
    gamma: float
    shape: Shape
    margin: float = 0.0
    spec: dict[str, Any] = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return self.shape.kind

    def contains(self, X: np.ndarray, grow: float = 0.0) -> np.ndarray:
        """Boolean mask (N,) of the rows of X (N, n) inside the region grown by ``grow``."""
        return self.shape.contains(X, grow)

    def depth(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Penetration depth (N,) and its gradient (N, n) (the shape's ``depth``)."""
        return self.shape.depth(X)

    def intersects_boxes(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(N,) whether the region meets each closed box ``[lo_k, hi_k]`` (the shape's)."""
        return self.shape.intersects_boxes(lo, hi)

    def bounding_box(self, box: Box, grow: float = 0.0) -> Box:
        """The bounding box of the (grown) region, clipped to the domain ``box``."""
        sub = self.shape.bounding_box(grow).intersect(box)
        if sub is None:
            raise DensnavError(f"unsafe {self.name}: does not intersect the domain {box.to_dict()}")
        return sub

    def points(self, box: Box, per_dim: int = 9) -> np.ndarray:
        """A small grid of points inside the (grown) region and the domain."""
        P = self.bounding_box(box, self.margin).grid(per_dim)
        return P[self.contains(P, self.margin)]

    def quadrature(self, box: Box, nodes: int = 40) -> Quadrature:
        """A rule for ``int_{X_a cap box}`` (the shape's rule, ``nodes`` per axis)."""
        points, weights = self.shape.rule(nodes, within=box)
        return Quadrature(points, weights)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.spec)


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
        shape: Shape = Ball(tuple(c), number(d["radius"], f"{where}.radius", positive=True))
    else:
        check_keys(d, common + ("lo", "hi"), where, ("lo", "hi"))
        lo, hi = vector(d["lo"], n, f"{where}.lo"), vector(d["hi"], n, f"{where}.hi")
        if np.any(lo >= hi):
            raise DensnavError(f"{where}: need lo < hi, got lo={lo.tolist()}, hi={hi.tolist()}")
        shape = Box(tuple(lo), tuple(hi))
    if shape.bounding_box().intersect(box) is None:
        raise DensnavError(
            f"{where}: region {name!r} does not intersect the domain {box.to_dict()}")
    return Region(name, gamma, shape, margin, dict(d))
