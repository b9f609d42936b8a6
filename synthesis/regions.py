"""Unsafe sets X_a (disks / balls and boxes), each with its gamma of eq. (9).

``gamma = 0`` is a hard constraint (rho = 0 on grid points of X_a plus int_{X_a} rho <= 0);
``gamma > 0`` bounds the occupation int_{X_a} rho <= gamma (probabilistic safety). A region is a
shape of :mod:`densnav_data.geometry` (``contains``, ``depth``, ``distance``...) with its name,
gamma and margin; it adds ``points(box)`` (extra points inside the region for the pointwise
constraint) and ``quadrature(box)`` (a rule for int_{X_a cap box}).

A **moving** set (``velocity = [...]``, or ``path = { times = [...], points = [...] }``: the
shape's centre at those times, linearly interpolated and held before the first and after the
last) is the shape translated by ``offset(t)``; ``contains_at(X, t)`` tests it at time t. Only
the clock program (``docs/clock.md``) synthesises for moving sets.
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
class Motion:
    """Translation of a moving set: ``velocity`` (n,) or a path of waypoints of its centre.

    ``times`` (P,) ascending and ``points`` (P, n) are the centre's path; ``centre`` (n,) is the
    shape's own centre (the offset is ``path(t) - centre``)."""

    velocity: np.ndarray | None = None
    times: np.ndarray | None = None
    points: np.ndarray | None = None
    centre: np.ndarray | None = None

    def offset(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float).reshape(-1)
        if self.velocity is not None:
            return t[:, None] * self.velocity[None, :]
        assert self.times is not None and self.points is not None and self.centre is not None
        P = np.stack([np.interp(t, self.times, self.points[:, d])
                      for d in range(self.points.shape[1])], axis=1)
        return P - self.centre[None, :]

    def velocity_at(self, t: float) -> np.ndarray:
        """(n,) the set's velocity at time t (a path's segment slope; 0 outside its times)."""
        if self.velocity is not None:
            return self.velocity.copy()
        assert self.times is not None and self.points is not None
        k = int(np.searchsorted(self.times, float(t), side="right")) - 1
        if k < 0 or k >= self.times.size - 1:
            return np.zeros(self.points.shape[1])
        return (self.points[k + 1] - self.points[k]) / (self.times[k + 1] - self.times[k])

    def speed(self) -> float:
        """The largest speed of the set."""
        if self.velocity is not None:
            return float(np.linalg.norm(self.velocity))
        assert self.times is not None and self.points is not None
        if self.times.size < 2:
            return 0.0
        v = np.diff(self.points, axis=0) / np.diff(self.times)[:, None]
        return float(np.max(np.linalg.norm(v, axis=1)))


def parse_motion(d: dict[str, Any], n: int, centre: np.ndarray, where: str) -> Motion | None:
    """The motion of a set from its ``velocity`` or ``path`` keys (None: a fixed set)."""
    if "velocity" in d and "path" in d:
        raise DensnavError(f"{where}: give 'velocity' or 'path', not both")
    if "velocity" in d:
        return Motion(velocity=vector(d["velocity"], n, f"{where}.velocity"))
    if "path" not in d:
        return None
    path = d["path"]
    if not isinstance(path, dict):
        raise DensnavError(f"{where}.path: expected {{ times = [...], points = [[...], ...] }}")
    check_keys(path, ("times", "points"), f"{where}.path", ("times", "points"))
    times = vector(path["times"], None, f"{where}.path.times")
    if times.size < 1 or np.any(np.diff(times) <= 0):
        raise DensnavError(f"{where}.path.times: need ascending times, got {times.tolist()}")
    try:
        pts = np.asarray(path["points"], dtype=float).reshape(times.size, n)
    except (TypeError, ValueError) as exc:
        raise DensnavError(f"{where}.path.points: expected {times.size} points of {n} "
                           f"coordinates, got {path['points']!r}") from exc
    return Motion(times=times, points=pts, centre=np.asarray(centre, dtype=float))


@dataclass
class Region:
    """An unsafe set: a ``shape`` with its ``gamma``; ``margin`` grows it for the pointwise
    hard constraint; ``spec`` is the table it was read from."""

    name: str
    gamma: float
    shape: Shape
    margin: float = 0.0
    spec: dict[str, Any] = field(default_factory=dict)
    motion: Motion | None = None

    @property
    def moving(self) -> bool:
        return self.motion is not None

    def offset(self, t: np.ndarray | float) -> np.ndarray:
        """(len(t), n) translation of the set at times t (zeros for a fixed set)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if self.motion is None:
            return np.zeros((t.size, self.shape.n))
        return self.motion.offset(t)

    def velocity_at(self, t: float) -> np.ndarray:
        """(n,) the set's velocity at time t (zeros for a fixed set)."""
        if self.motion is None:
            return np.zeros(self.shape.n)
        return self.motion.velocity_at(t)

    def contains_at(self, X: np.ndarray, t: np.ndarray | float) -> np.ndarray:
        """(N,) rows of X inside the set at time t (a scalar or one time per row)."""
        X = np.asarray(X, dtype=float)
        if self.motion is None:
            return self.shape.contains(X)
        t = np.broadcast_to(np.asarray(t, dtype=float), (X.shape[0],))
        return self.shape.contains(X - self.motion.offset(t))

    @property
    def kind(self) -> str:
        return self.shape.kind

    def contains(self, X: np.ndarray, grow: float = 0.0) -> np.ndarray:
        """Boolean mask (N,) of the rows of X (N, n) inside the region grown by ``grow``."""
        return self.shape.contains(X, grow)

    def depth(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Penetration depth (N,) and its gradient (N, n) (the shape's ``depth``)."""
        return self.shape.depth(X)

    def distance(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Euclidean distance (N,) to the region (0 inside) and its gradient (the shape's)."""
        return self.shape.distance(X)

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
    common = ("kind", "gamma", "name", "margin", "velocity", "path")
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
    centre = (np.asarray(shape.center_array) if isinstance(shape, Ball)
              else 0.5 * (shape.lo_array + shape.hi_array))
    return Region(name, gamma, shape, margin, dict(d), parse_motion(d, n, centre, where))
