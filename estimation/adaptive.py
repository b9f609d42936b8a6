"""Dictionaries that concentrate where the optimal occupancy concentrates.

The optimal discounted occupancy rho piles up at the peaks of the objective (parking at the
peak of b is worth ~1/lambda per unit mass), so the objective a dictionary can reach is limited
by how sharply its span can concentrate there: a Gaussian bump of standard deviation sigma
captures ``int b rho / int rho = 1 / (1 + 4 s sigma^2 / 2)`` of b = exp(-s |x - c|^2) in 2-D
(DESIGN section 5: 0.74 with degree-8 polynomials, 0.89 with RBF width 0.25). A uniform grid
fine enough everywhere costs D ~ (width / sigma)^n functions; instead this module builds a
**multi-resolution** RBF dictionary: a coarse grid over the box (transport, the equilibrium)
plus patches of ever narrower RBFs centred on the objective's peaks (each level halves the
width, its centres spaced one width apart), and the matching collocation points and
quadrature the program needs to resolve them.

The result is a plain :class:`estimation.dictionaries.RBFDictionary` (arbitrary centres,
per-centre widths), so ``to_dict()`` / ``dictionary_from_dict`` round-trip it exactly; wrap it
in :class:`~estimation.dictionaries.OrthonormalDictionary` (``quadrature_nodes`` >= 4 / finest
width per unit length) to condition the LP.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.dictionaries import OrthonormalDictionary, RBFDictionary
from estimation.quadrature import Quadrature, box_quadrature

__all__ = ["objective_peaks", "multiresolution_rbf", "refined_points", "refined_quadrature",
           "concentrated_dictionary", "parse_mrrbf_spec"]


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


def _patch(center: np.ndarray, width: float, half: int, box: Box) -> np.ndarray:
    """Centres ``center + width * k``, k in {-half..half}^n, inside the box."""
    n = center.shape[0]
    ks = np.arange(-half, half + 1, dtype=float)
    mesh = np.meshgrid(*([ks] * n), indexing="ij")
    off = np.stack([m.ravel() for m in mesh], axis=1) * width
    P = center[None, :] + off
    return P[box.contains(P)]


def multiresolution_rbf(
    box: Box,
    peaks: np.ndarray,
    *,
    coarse: int = 10,
    coarse_width: float | None = None,
    levels: Sequence[float] = (0.1, 0.05),
    half: int = 1,
    extra_centers: np.ndarray | None = None,
    extra_width: float | None = None,
    constant: bool = True,
) -> RBFDictionary:
    """Coarse RBF grid plus patches of narrow RBFs on the peaks.

    Parameters
    ----------
    box
        Domain.
    peaks
        (P, n) points where the occupancy concentrates (:func:`objective_peaks`).
    coarse, coarse_width
        Coarse grid ``coarse^n`` spanning the box, width default = 1.125 x grid spacing
        (``rbf:grid=10,width=0.25`` on [-1, 1]^2).
    levels
        Widths of the refinement levels (decreasing); each level is a ``(2 half + 1)^n`` patch
        with spacing equal to its width, centred on every peak.
    extra_centers, extra_width
        Further centres (e.g. the equilibrium, for stabilisation) with their width
        (default: the finest level).
    constant
        Include the constant function (needed: otherwise the program is unbounded).
    """
    peaks = np.atleast_2d(np.asarray(peaks, dtype=float))
    if peaks.shape[1] != box.n:
        raise DensnavError(f"multiresolution_rbf: peaks have dimension {peaks.shape[1]}, box "
                           f"has {box.n}")
    if coarse < 2:
        raise DensnavError(f"multiresolution_rbf: coarse grid needs >= 2 points, got {coarse}")
    levels = [float(s) for s in levels]
    if any(s <= 0 for s in levels):
        raise DensnavError(f"multiresolution_rbf: level widths must be > 0, got {levels}")
    spacing = float(np.max(box.widths)) / (coarse - 1)
    cw = float(coarse_width) if coarse_width is not None else 1.125 * spacing
    centers = [box.grid(coarse)]
    widths = [np.full(centers[0].shape[0], cw)]
    for s in levels:
        for p in peaks:
            C = _patch(p, s, half, box)
            centers.append(C)
            widths.append(np.full(C.shape[0], s))
    if extra_centers is not None:
        E = np.atleast_2d(np.asarray(extra_centers, dtype=float))
        ew = float(extra_width) if extra_width is not None else (levels[-1] if levels else cw)
        centers.append(E)
        widths.append(np.full(E.shape[0], ew))
    C = np.concatenate(centers)
    Wd = np.concatenate(widths)
    # drop exact duplicates (same centre and width)
    key = np.round(np.hstack([C, Wd[:, None]]), 12)
    _, idx = np.unique(key, axis=0, return_index=True)
    idx = np.sort(idx)
    pk = ";".join("/".join(f"{v:.12g}" for v in p) for p in peaks)
    label = (f"mrrbf:grid={coarse},width={cw:.12g},levels={'/'.join(f'{s:g}' for s in levels)},"
             f"half={half},peaks={pk}")
    if extra_centers is not None:
        label = f"rbf:custom,k={C[idx].shape[0]}"
    return RBFDictionary(box, C[idx], Wd[idx], constant=constant, label=label)


def parse_mrrbf_spec(spec: str, box: Box) -> RBFDictionary:
    """Inverse of the ``spec`` of :func:`multiresolution_rbf`:
    ``mrrbf:grid=10,width=0.25,levels=0.1/0.05,half=1,peaks=0.5/-0.5[;x/y...]``."""
    if not spec.startswith("mrrbf:"):
        raise DensnavError(f"dictionary spec {spec!r}: expected mrrbf:...")
    kv = {}
    for part in filter(None, spec[len("mrrbf:"):].split(",")):
        if "=" not in part:
            raise DensnavError(f"dictionary spec {spec!r}: expected key=value, got {part!r}")
        k, v = part.split("=", 1)
        kv[k.strip()] = v.strip()
    allowed = {"grid", "width", "levels", "half", "peaks"}
    if set(kv) - allowed or "peaks" not in kv:
        raise DensnavError(f"dictionary spec {spec!r}: mrrbf takes grid=INT,width=FLOAT,"
                           "levels=W1/W2..,half=INT,peaks=X/Y[;X/Y] (peaks required)")
    try:
        peaks = np.array([[float(v) for v in p.split("/")] for p in kv["peaks"].split(";")])
        levels = [float(v) for v in kv["levels"].split("/")] if "levels" in kv else [0.1, 0.05]
        return multiresolution_rbf(
            box, peaks, coarse=int(kv.get("grid", 10)),
            coarse_width=float(kv["width"]) if "width" in kv else None, levels=levels,
            half=int(kv.get("half", 1)))
    except ValueError as exc:
        raise DensnavError(f"dictionary spec {spec!r}: {exc}") from exc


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
    import itertools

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


def concentrated_dictionary(
    problem: Any,
    *,
    levels: Sequence[float] = (0.1, 0.05),
    coarse: int = 10,
    half: int = 1,
    peaks: int = 1,
    include_equilibrium: bool = False,
    orthonormal: bool = True,
    quadrature_nodes: int | None = None,
) -> RBFDictionary | OrthonormalDictionary:
    """The multi-resolution dictionary for a navigation problem (peaks of its objective).

    Parameters
    ----------
    problem
        Uses ``box``, ``terms`` (``basis(X)``, ``weight.integral()`` or ``weight.value``),
        ``equilibrium``.
    levels, coarse, half
        See :func:`multiresolution_rbf`.
    peaks
        Number of objective peaks refined.
    include_equilibrium
        Add a patch at the equilibrium too (for the stabilised programs).
    orthonormal
        Wrap in :class:`OrthonormalDictionary` (Gram by ``quadrature_nodes`` Gauss nodes,
        default ``max(40, 5 * max width / finest level)``).
    """
    box = problem.box

    def integrated(X: np.ndarray) -> np.ndarray:
        out = np.zeros(X.shape[0])
        for term in problem.terms:
            w = term.weight
            wint = float(w.integral()) if hasattr(w, "integral") else 1.0
            out += wint * np.asarray(term.basis(X), dtype=float)
        return out

    P = objective_peaks(integrated, box, count=peaks)
    base = multiresolution_rbf(box, P, coarse=coarse, levels=levels, half=half)
    if include_equilibrium and levels:
        # a 3^n patch at the equilibrium at the middle level
        mid = float(levels[len(levels) // 2])
        E = _patch(np.asarray(problem.equilibrium, dtype=float), mid, 1, box)
        k = E.shape[0] + base.centers.shape[0]
        base = RBFDictionary(box, np.concatenate([base.centers, E]),
                             np.concatenate([base.widths, np.full(E.shape[0], mid)]),
                             constant=True, label=f"rbf:custom,k={k}")
    if not orthonormal:
        return base
    finest = float(np.min(base.widths))
    q = quadrature_nodes or int(max(40, np.ceil(5.0 * float(np.max(box.widths)) / finest)))
    return OrthonormalDictionary(base, quadrature_nodes=q)
