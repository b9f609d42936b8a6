"""Deterministic viability of hard sets for a robot with inertia: the braking test.

On axes no input moves (a force robot's positions, ``q' = v``) the chain moves mass at the
rate of the drift whatever the control, so from a cell whose velocity points at a hard set
some probability reaches the set before the velocity changes: "zero probability of entry" in
the diffusive chain makes every such cell non-viable at any distance. The continuum robot can
brake. This module makes hard-set viability deterministic instead:

* the **brakes** drive each input's principal axis (the axis it moves most: a velocity) to the
  problem's equilibrium value as fast as the control box allows, by the sampled deadbeat law
  ``u = sat(G^+ (-(x_a - rest) / dt - f_0a))`` held for each control period ``dt`` (``G`` the
  input fields along the braked axes; for ``q'' = u - q'`` this is ``u = -u_max sign(v)`` until
  one period can stop the robot);
* a cell is **admissible** if the braking trajectories from its 2^n corners, integrated on the
  model (RK4, :data:`SUBSTEPS` per period) until they rest, sweep boxes (the bounding box of
  the corners at consecutive sub-steps) that miss every hard set. For fields monotone in the
  state (the force robot's are linear) the corner trajectories bound the whole cell's;
* the closed-loop end (:mod:`synthesis.chain.braking_filter`): a held control is kept only if
  its sub-step path avoids the cells touching a hard set and it ends in an admissible cell;
  otherwise the robot brakes. Braking from a point keeps it on its own braking trajectory
  (the law is a state feedback at the samples), so a robot that starts in an admissible cell
  never enters a hard set, between samples included, as far as the model is the robot.

The chain then runs on the admissible cells: drift rates into non-admissible cells are dropped
(reflected, as at the box faces; see :mod:`synthesis.chain.chain`) and their occupancy-weighted
flux is reported. Systems whose every axis some input moves (``x' = u``) have no braking axes
and are left exactly as they were.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from synthesis.actuation import saturate
from synthesis.chain.grid import CellGrid

#: RK4 steps per control period
SUBSTEPS = 4
#: a braking trajectory still moving after this many periods counts as unsafe
MAX_PERIODS = 100
#: at rest: every braked axis within this fraction of its cell width of the rest value
REST_TOL = 1e-3
#: points per chunk of the corner simulation
CHUNK = 1 << 17

FieldsFn = Callable[[np.ndarray], np.ndarray]


@dataclass
class Brakes:
    """The braking law (see the module docstring).

    Attributes
    ----------
    axes
        (k,) the braked axes (the inputs' principal axes).
    rest
        (k,) their values at rest.
    u_max
        (m,) control bound.
    period
        Control period the law is held for (s).
    tol
        (k,) distance from rest counted as stopped.
    """

    axes: np.ndarray
    rest: np.ndarray
    u_max: np.ndarray
    period: float
    tol: np.ndarray

    def control(self, X: np.ndarray, F: np.ndarray) -> np.ndarray:
        """(R, m) braking controls at the rows of X (R, n) with fields F (R, m + 1, n) there."""
        G = F[:, 1:, :][:, :, self.axes]  # (R, m, k)
        want = -(X[:, self.axes] - self.rest) / self.period - F[:, 0, self.axes]  # (R, k)
        # least squares for u G = want: (G G^T) u = G want (regularised at 1e-12 of its scale)
        GG = G @ G.transpose(0, 2, 1)
        eps = 1e-12 * np.trace(GG, axis1=1, axis2=2)[:, None, None] + 1e-300
        u = np.linalg.solve(GG + eps * np.eye(GG.shape[1]),
                            np.einsum("rmk,rk->rm", G, want)[..., None])[..., 0]
        return saturate(u, self.u_max)

    def at_rest(self, X: np.ndarray) -> np.ndarray:
        return np.all(np.abs(X[:, self.axes] - self.rest) <= self.tol, axis=1)


def brakes_for(principal: list[int | None], grid: CellGrid, equilibrium: np.ndarray,
               u_max: np.ndarray, period: float) -> Brakes | None:
    """The brakes of a system whose inputs are principal for ``principal`` (per axis, the
    input moving it, None where no input does), or None when every axis has an input (no
    inertia: the chain's viability is already deterministic)."""
    if None not in principal:
        return None
    axes = np.array([d for d, j in enumerate(principal) if j is not None], dtype=np.int64)
    if axes.size == 0:
        return None
    eq = np.asarray(equilibrium, dtype=float)
    return Brakes(axes, eq[axes], np.asarray(u_max, dtype=float), float(period),
                  REST_TOL * grid.h[axes])


def _rk4(fields: FieldsFn, X: np.ndarray, U: np.ndarray, dt: float) -> np.ndarray:
    def rate(Y: np.ndarray) -> np.ndarray:
        F = np.asarray(fields(Y), dtype=float)
        return F[:, 0, :] + np.einsum("rm,rmn->rn", U, F[:, 1:, :])

    k1 = rate(X)
    k2 = rate(X + 0.5 * dt * k1)
    k3 = rate(X + 0.5 * dt * k2)
    k4 = rate(X + dt * k3)
    return X + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def held_path(fields: FieldsFn, X: np.ndarray, U: np.ndarray, period: float) -> list[np.ndarray]:
    """The :data:`SUBSTEPS` + 1 points (R, n) of one period holding U (R, m) from X (RK4)."""
    out = [X]
    for _ in range(SUBSTEPS):
        out.append(_rk4(fields, out[-1], U, period / SUBSTEPS))
    return out


def braking_hits(regions: list[Any], fields: FieldsFn, brakes: Brakes, X: np.ndarray,
                 groups: int = 1, members: np.ndarray | None = None) -> np.ndarray:
    """(G,) whether braking from the rows of X (R, n) sweeps into a hard set.

    By default row ``g * groups + c`` is point c of group g (R / groups groups); ``members``
    (G, k) instead lists the rows of each group (shared rows are simulated once: the corners
    of neighbouring cells). A group's sweep is the bounding box of its points at consecutive
    sub-steps; a group still moving after :data:`MAX_PERIODS` periods hits."""
    if members is None:
        members = np.arange(X.shape[0]).reshape(-1, groups)
    return _brake(regions, fields, brakes, X, members)[0]


def stopping_points(fields: FieldsFn, brakes: Brakes, X: np.ndarray) -> np.ndarray:
    """(R, n) where braking from the rows of X (R, n) comes to rest (NaN rows: still moving
    after :data:`MAX_PERIODS` periods)."""
    moving, P = _brake([], fields, brakes, X, np.arange(X.shape[0])[:, None])
    P[moving] = np.nan
    return P


def _brake(regions: list[Any], fields: FieldsFn, brakes: Brakes, X: np.ndarray,
           members: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(hit or still moving (G,), last points (R, n)) of :func:`braking_hits`: a row is
    simulated while one of its groups is moving."""
    G = members.shape[0]
    hit = np.zeros(G, dtype=bool)
    moving = np.ones(G, dtype=bool)
    P = np.array(X, dtype=float)
    where = np.full(P.shape[0], -1, dtype=np.int64)
    for _ in range(MAX_PERIODS):
        live = np.flatnonzero(moving)
        rows = np.unique(members[live])
        if rows.size == 0:
            break
        where[rows] = np.arange(rows.size)
        local = where[members[live]]  # (L, k) positions in the simulated rows
        Xr = P[rows]
        U = brakes.control(Xr, np.asarray(fields(Xr), dtype=float))
        path = held_path(fields, Xr, U, brakes.period)
        for a, b in zip(path[:-1], path[1:], strict=True):
            lo = np.minimum(a, b)[local].min(axis=1)
            hi = np.maximum(a, b)[local].max(axis=1)
            for region in regions:
                hit[live] |= np.asarray(region.intersects_boxes(lo, hi), dtype=bool)
        P[rows] = path[-1]
        rest = brakes.at_rest(path[-1])[local].all(axis=1)
        moving[live] = ~rest & ~hit[live]
    return hit | moving, P


def admissible_cells(regions: list[Any], fields: FieldsFn, grid: CellGrid, brakes: Brakes,
                     cells: np.ndarray) -> np.ndarray:
    """(len(cells),) bool: braking from every corner of the cell misses every hard set
    (see the module docstring). A corner shared by cells of one chunk is simulated once."""
    n = grid.n_dims
    offsets = np.stack(np.meshgrid(*([[0, 1]] * n), indexing="ij"), axis=-1).reshape(-1, n)
    k = offsets.shape[0]
    lattice = np.asarray(grid.shape) + 1
    out = np.zeros(cells.size, dtype=bool)
    step = max(1, CHUNK // k)
    for start in range(0, cells.size, step):
        part = cells[start:start + step]
        index = np.stack(np.unravel_index(part, grid.shape), axis=1)  # (C, n)
        vertex = np.ravel_multi_index((index[:, None, :] + offsets[None]).reshape(-1, n).T,
                                      lattice)
        unique, members = np.unique(vertex, return_inverse=True)
        X = np.asarray(grid.box.lo) + np.stack(np.unravel_index(unique, lattice), axis=1) * grid.h
        out[start:start + step] = ~braking_hits(regions, fields, brakes, X,
                                                members=members.reshape(-1, k))
    return out


def braking_cells(regions: list[Any], fields: FieldsFn, grid: CellGrid, brakes: Brakes,
                  blocked: np.ndarray) -> np.ndarray:
    """(N,) the cells off ``blocked`` from which the brakes cannot keep the robot off the hard
    ``regions``.

    Screened first on the cell centres: a cell whose centre's braking sweep, grown per axis by
    half the cell and by the largest braked cell width (the corners' trajectories stay that
    close to the centre's when a braked-axis offset of half a cell moves the stopping point by
    less than a cell, as for ``q'' = u - q'``: ``d stop / d v = v / (1 + v) < 1``), misses every
    set is admissible; the others take the corner test (:func:`admissible_cells`)."""
    cells = np.flatnonzero(~np.asarray(blocked, dtype=bool))
    grow = 0.5 * grid.h + float(np.max(grid.h[brakes.axes]))
    grown = [_Grown(r, grow) for r in regions]
    near = np.zeros(cells.size, dtype=bool)
    for start in range(0, cells.size, CHUNK):
        part = cells[start:start + CHUNK]
        near[start:start + CHUNK] = braking_hits(grown, fields, brakes, grid.centres(part))
    out = np.zeros(grid.n_cells, dtype=bool)
    out[cells[near]] = ~admissible_cells(regions, fields, grid, brakes, cells[near])
    return out


@dataclass
class _Grown:
    """A region whose box test is grown by ``grow`` (n,) per axis."""

    region: Any
    grow: np.ndarray

    def intersects_boxes(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        return self.region.intersects_boxes(lo - self.grow, hi + self.grow)


def hard_regions(unsafe: list[Any]) -> list[Any]:
    """The sets of ``unsafe`` with gamma = 0."""
    return [r for r in unsafe if float(r.gamma) == 0.0]
