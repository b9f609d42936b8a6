"""Initial densities delta_0 (not normalised unless ``normalize = true``), restricted to the box.

Kinds: ``bump`` (amplitude (1 - ||x - c||^2 / r^2)^power inside the ball, the paper's
delta_0 with power 4), ``gaussian`` (center, std), ``uniform`` (on the domain or a sub-box
lo/hi), ``samples`` (an .npy / .csv file of initial states, mass given by ``mass``; pdf from a
Gaussian kernel estimate). Each has ``pdf(X) -> (N,)``, ``sample(rng, N) -> (N, n)`` and
``mass`` = int_X delta_0.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box, as_rows
from densnav_data.textfiles import read_utf8
from estimation.quadrature import box_quadrature
from synthesis.spec import check_keys, kind_of, number, vector

INITIAL_KINDS = ("bump", "gaussian", "uniform", "samples")


class InitialDensity:
    """Base class: a nonnegative density on ``box``; subclasses define ``_raw_pdf``."""

    kind = ""

    def __init__(self, box: Box, spec: dict[str, Any], scale: float = 1.0) -> None:
        self.box = box
        self.spec = spec
        self.scale = scale
        self._mass: float | None = None

    def _raw_pdf(self, X: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _support_box(self) -> Box:
        return self.box

    def pdf(self, X: np.ndarray) -> np.ndarray:
        """delta_0 at the rows of X (0 outside the domain)."""
        X = as_rows(X, self.box.n, f"initial density ({self.kind})")
        return self.scale * self._raw_pdf(X) * self.box.contains(X)

    @property
    def max_pdf(self) -> float:
        """Upper bound of the pdf (used for rejection sampling)."""
        raise NotImplementedError

    @property
    def mass(self) -> float:
        """int_X delta_0 dx (Gauss quadrature on the support box)."""
        if self._mass is None:
            nodes = {1: 400, 2: 160, 3: 48}.get(self.box.n, 14)
            q = box_quadrature(self._support_box(), nodes)
            self._mass = float(q.integrate(self.pdf(q.points)))
        return self._mass

    def cell_masses(self, grid: Any, nodes: int) -> np.ndarray:
        """(N,) ``int_{cell i} delta_0`` over the cells of ``grid`` (a
        :class:`synthesis.chain.grid.CellGrid`): the Gauss rule of ``nodes`` per axis."""
        return grid.cell_average(self.pdf, nodes) * grid.cell_volume

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` i.i.d. draws from delta_0 / mass (rejection sampling on the support box)."""
        sup = self._support_box()
        out: list[np.ndarray] = []
        have, top = 0, self.max_pdf * self.scale
        while have < size:
            cand = sup.sample(rng, max(64, 2 * (size - have)))
            keep = cand[rng.random(cand.shape[0]) * top < self.pdf(cand)]
            out.append(keep)
            have += keep.shape[0]
        return np.concatenate(out)[:size]

    def to_dict(self) -> dict[str, Any]:
        return dict(self.spec)


class BumpDensity(InitialDensity):
    kind = "bump"

    def __init__(self, box, spec, center, radius, power, amplitude, scale=1.0):
        super().__init__(box, spec, scale)
        self.center, self.radius, self.power, self.amplitude = center, radius, power, amplitude

    def _raw_pdf(self, X):
        s = 1.0 - np.sum((X - self.center) ** 2, axis=1) / self.radius**2
        return self.amplitude * np.clip(s, 0.0, None) ** self.power

    def _support_box(self):
        lo = np.maximum(self.box.lo_array, self.center - self.radius)
        hi = np.minimum(self.box.hi_array, self.center + self.radius)
        return Box(tuple(lo), tuple(hi))

    @property
    def max_pdf(self):
        return self.amplitude


class GaussianDensity(InitialDensity):
    kind = "gaussian"

    def __init__(self, box, spec, center, std, amplitude, scale=1.0):
        super().__init__(box, spec, scale)
        self.center, self.std, self.amplitude = center, std, amplitude

    def _raw_pdf(self, X):
        return self.amplitude * np.exp(-0.5 * np.sum(((X - self.center) / self.std) ** 2, axis=1))

    @property
    def max_pdf(self):
        return self.amplitude


class UniformDensity(InitialDensity):
    kind = "uniform"

    def __init__(self, box, spec, region: Box, amplitude, scale=1.0):
        super().__init__(box, spec, scale)
        self.region, self.amplitude = region, amplitude

    def _raw_pdf(self, X):
        return self.amplitude * self.region.contains(X).astype(float)

    def _support_box(self):
        return self.region

    def cell_masses(self, grid: Any, nodes: int) -> np.ndarray:
        """Exact: each cell's overlap with the support box times the density (a Gauss rule
        weighs a discontinuous pdf by which nodes fall inside: on force-pillar's velocity
        cells, 2 nodes inside a support of 0.1 in a cell of 0.143, it doubled the mass)."""
        lo = np.maximum(self.region.lo_array, np.maximum(self.box.lo_array, grid.lo))
        hi = np.minimum(self.region.hi_array, np.minimum(self.box.hi_array, grid.hi))
        out = np.ones(())
        for d in range(grid.n_dims):
            edges = grid.lo[d] + grid.h[d] * np.arange(grid.shape[d] + 1)
            overlap = np.clip(np.minimum(edges[1:], hi[d]) - np.maximum(edges[:-1], lo[d]),
                              0.0, None)
            out = np.multiply.outer(out, overlap)
        return out.ravel() * (self.scale * self.amplitude)

    @property
    def mass(self):
        return float(self.scale * self.amplitude * self.region.volume)

    @property
    def max_pdf(self):
        return self.amplitude


class SampleDensity(InitialDensity):
    """Empirical delta_0 from a file of initial states; ``pdf`` is a Gaussian kernel estimate."""

    kind = "samples"

    def __init__(self, box, spec, points: np.ndarray, total_mass: float, scale=1.0):
        super().__init__(box, spec, scale)
        self.points = points
        self.total_mass = total_mass
        n = box.n
        self.bandwidth = points.std(axis=0) * points.shape[0] ** (-1.0 / (n + 4)) + 1e-9

    def _raw_pdf(self, X):
        Z = (X[:, None, :] - self.points[None, :, :]) / self.bandwidth
        k = np.exp(-0.5 * np.sum(Z**2, axis=2)).mean(axis=1)
        norm = np.prod(self.bandwidth) * (2 * np.pi) ** (self.box.n / 2)
        return self.total_mass * k / norm

    @property
    def mass(self):
        return float(self.scale * self.total_mass)

    @property
    def max_pdf(self):
        norm = np.prod(self.bandwidth) * (2 * np.pi) ** (self.box.n / 2)
        return self.total_mass / norm

    def sample(self, rng, size):
        return self.points[rng.integers(0, self.points.shape[0], size)]

    def moments(self, features) -> np.ndarray:
        """int Psi delta_0 as the empirical mean over the points (times the mass)."""
        return self.mass * features(self.points).mean(axis=0)


def _read_points(path: Path, where: str) -> np.ndarray:
    """The points of a ``samples`` file: an ``.npy`` array or comma-separated numbers."""
    try:
        if path.suffix == ".npy":
            pts = np.load(path, allow_pickle=False)
        else:
            pts = np.loadtxt(io.StringIO(read_utf8(path, "CSV")), delimiter=",", ndmin=2)
    except (ValueError, OSError, EOFError) as exc:
        first = (str(exc).splitlines() or [""])[0][:120]
        raise DensnavError(f"{where}: {path} is not an array of numbers ({first})") from None
    if not np.issubdtype(pts.dtype, np.number) or np.iscomplexobj(pts):
        raise DensnavError(f"{where}: {path} holds {pts.dtype} values, expected real numbers")
    return pts


def parse_initial(d: dict[str, Any], box: Box, where: str = "initial", base_dir: Path | None = None
                  ) -> InitialDensity:
    """Build delta_0 from its table; centres must lie in the domain."""
    kind = kind_of(d, INITIAL_KINDS, where)
    n = box.n
    common = ("kind", "normalize")
    if kind in ("bump", "gaussian"):
        extra = ("center", "radius", "power", "amplitude") if kind == "bump" else (
            "center", "std", "amplitude")
        check_keys(d, common + extra, where, ("center", "radius" if kind == "bump" else "std"))
        c = vector(d["center"], n, f"{where}.center")
        if not box.contains(c[None, :])[0]:
            raise DensnavError(
                f"{where}.center: {c.tolist()} lies outside the domain {box.to_dict()}")
        amp = number(d.get("amplitude", 1.0), f"{where}.amplitude", positive=True)
        if kind == "bump":
            dens: InitialDensity = BumpDensity(
                box, d, c, number(d["radius"], f"{where}.radius", positive=True),
                number(d.get("power", 4), f"{where}.power", positive=True), amp)
        else:
            std = np.broadcast_to(vector(d["std"], None, f"{where}.std"), (n,)).copy()
            if np.any(std <= 0):
                raise DensnavError(f"{where}.std: must be > 0, got {d['std']!r}")
            dens = GaussianDensity(box, d, c, std, amp)
    elif kind == "uniform":
        check_keys(d, common + ("lo", "hi", "amplitude"), where)
        lo = vector(d.get("lo", box.lo), n, f"{where}.lo")
        hi = vector(d.get("hi", box.hi), n, f"{where}.hi")
        if not (box.contains(lo[None]) & box.contains(hi[None]))[0] or np.any(lo >= hi):
            raise DensnavError(f"{where}: lo/hi {lo.tolist()}/{hi.tolist()} must be a sub-box "
                               f"of the domain with lo < hi")
        dens = UniformDensity(box, d, Box(tuple(lo), tuple(hi)),
                              number(d.get("amplitude", 1.0), f"{where}.amplitude", positive=True))
    else:
        check_keys(d, common + ("file", "mass"), where, ("file",))
        path = Path(d["file"])
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        if not path.is_file():
            raise DensnavError(f"{where}.file: {path} does not exist")
        pts = as_rows(_read_points(path, f"{where}.file"), n, f"{where}.file {path}")
        if not np.all(box.contains(pts)):
            raise DensnavError(f"{where}.file {path}: some initial states lie outside the domain")
        mass = number(d.get("mass", 1.0), f"{where}.mass", positive=True)
        dens = SampleDensity(box, d, pts, mass)
    if d.get("normalize", False):
        dens.scale = 1.0 / dens.mass
        dens._mass = None
    return dens
