"""Where the optimal occupancy concentrates, and what a program needs to resolve it there.

The optimal discounted occupancy piles up at the peaks of the objective, so the objective a
dictionary can reach is limited by how sharply its span concentrates there
(``docs/estimation.md``). :func:`objective_peaks` finds the peaks of a (time-integrated)
objective; the multi-resolution RBF dictionary refined on them is
:func:`estimation.rbf.multiresolution_rbf`; :func:`refined_points` and
:func:`refined_quadrature` are the collocation points and the quadrature that resolve its
narrow functions. The navigation problem's concentrated dictionary is built in
:mod:`synthesis.concentration`.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.quadrature import Quadrature, box_quadrature
from estimation.rbf import RBFDictionary

__all__ = ["objective_peaks", "refined_points", "refined_quadrature"]


def objective_peaks(objective: Callable[[np.ndarray], np.ndarray], box: Box, count: int = 1,
                    per_dim: int | None = None, separation: float | None = None) -> np.ndarray:
    """The ``count`` largest local maxima (P, n) of ``objective`` on a grid of the box.

    ``objective(X) -> (N,)`` is typically the time-integrated objective
    ``sum_i (int_0^inf w_i) b_i(x)``; maxima closer than ``separation`` (default a tenth of
    the largest box width) to a larger one are dropped. Each maximum is polished by one
    Newton-free local refinement (a finer grid around it).
    """
    n = box.n
    per_dim = per_dim or {1: 401, 2: 81, 3: 25}.get(n, 9)
    G = box.grid(per_dim)
    v = np.asarray(objective(G), dtype=float)
    sep = separation if separation is not None else 0.1 * float(np.max(box.widths))
    order = np.argsort(-v)
    peaks: list[np.ndarray] = []
    h = box.widths / (per_dim - 1)
    for i in order:
        x = G[i]
        if any(np.linalg.norm(x - p) < sep for p in peaks):
            continue
        # local maximum on the grid: no neighbour within one cell is larger
        near = np.all(np.abs(G - x) <= h * 1.01, axis=1)
        if v[near].max() > v[i]:
            continue
        lo = np.maximum(box.lo_array, x - h)
        hi = np.minimum(box.hi_array, x + h)
        F = Box(tuple(lo), tuple(hi)).grid(21)
        fv = np.asarray(objective(F), dtype=float)
        peaks.append(F[int(np.argmax(fv))])
        if len(peaks) >= count:
            break
    if not peaks:
        raise DensnavError("objective_peaks: the objective has no interior maximum on the grid")
    return np.asarray(peaks)


def refined_points(box: Box, dictionary: RBFDictionary, per_width: float = 2.0,
                   min_width: float | None = None) -> np.ndarray:
    """Collocation points resolving the narrow RBFs: a local grid, ``per_width`` points per
    width, over ``[c - 3 w, c + 3 w]`` around every centre narrower than the coarse level.

    The program's positivity and control-bound constraints hold only at grid points; a
    uniform grid coarser than the finest width lets rho dip below zero between them.
    """
    w = dictionary.widths
    wide = float(np.max(w)) if min_width is None else float(min_width)
    pts = []
    for c, s in zip(dictionary.centers, w, strict=True):
        if s >= wide:
            continue
        k = int(np.ceil(3.0 * per_width))
        ax = np.arange(-k, k + 1) * (s / per_width)
        mesh = np.meshgrid(*([ax] * box.n), indexing="ij")
        P = c[None, :] + np.stack([m.ravel() for m in mesh], axis=1)
        pts.append(P[box.contains(P)])
    if not pts:
        return np.zeros((0, box.n))
    P = np.concatenate(pts)
    return np.unique(np.round(P, 10), axis=0)


def refined_quadrature(box: Box, peaks: np.ndarray, finest: float, nodes: int = 40,
                       patch_nodes: int | None = None, patch_half_width: float | None = None
                       ) -> Quadrature:
    """Composite Gauss rule: ``nodes`` per axis on the box minus a patch around each peak
    (as sub-boxes of a split), plus a fine rule on each patch (``patch_nodes`` per axis,
    default 8 per finest width).

    The patches are axis-aligned boxes ``peak +- patch_half_width`` (default 6 x finest),
    clipped to the box and assumed disjoint.
    """
    peaks = np.atleast_2d(np.asarray(peaks, dtype=float))
    hw = float(patch_half_width) if patch_half_width is not None else 6.0 * finest
    pn = int(patch_nodes) if patch_nodes is not None else int(np.ceil(8 * 2 * hw / finest / 2))
    n = box.n
    # split every axis at the patch faces; keep cells outside all patches
    cuts = []
    for k in range(n):
        c = {box.lo[k], box.hi[k]}
        for p in peaks:
            c.add(float(np.clip(p[k] - hw, box.lo[k], box.hi[k])))
            c.add(float(np.clip(p[k] + hw, box.lo[k], box.hi[k])))
        cuts.append(np.array(sorted(c)))
    pts, wts = [], []
    for cell in itertools.product(*[range(len(c) - 1) for c in cuts]):
        lo = np.array([cuts[k][cell[k]] for k in range(n)])
        hi = np.array([cuts[k][cell[k] + 1] for k in range(n)])
        if np.any(hi - lo <= 1e-12):
            continue
        mid = 0.5 * (lo + hi)
        in_patch = any(np.all(np.abs(mid - p) < hw) for p in peaks)
        frac = float(np.max((hi - lo) / box.widths))
        q = pn if in_patch else max(4, int(np.ceil(nodes * frac)))
        rule = box_quadrature(Box(tuple(lo), tuple(hi)), q)
        pts.append(rule.points)
        wts.append(rule.weights)
    return Quadrature(np.concatenate(pts), np.concatenate(wts))
