"""Gaussian RBF dictionaries, including the multi-resolution ones refined on given peaks.

:class:`RBFDictionary` holds arbitrary centres with per-centre widths (and the constant
function), so ``to_dict()`` / :func:`estimation.dictionaries.dictionary_from_dict` round-trip
it exactly. :func:`multiresolution_rbf` builds a coarse grid over the box plus patches of ever
narrower RBFs centred on given points (the objective's peaks: ``docs/estimation.md``), and
:func:`parse_mrrbf_spec` reads its ``mrrbf:...`` spec back.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box, as_rows
from densnav_data.limits import MAX_DICTIONARY, check_count

__all__ = ["RBFDictionary", "multiresolution_rbf", "parse_mrrbf_spec", "patch_centers"]


class RBFDictionary:
    """Gaussian RBFs ``exp(-||x - c||^2 / (2 w^2))``, with the constant function first.

    Parameters
    ----------
    box
        Domain.
    centers
        (K, n) centres.
    widths
        Scalar or (K,) standard deviations.
    constant
        Include the constant function (needed: without it the navigation program is unbounded).
    """

    kind = "rbf"

    def __init__(
        self,
        box: Box,
        centers: np.ndarray,
        widths: float | np.ndarray,
        constant: bool = True,
        label: str | None = None,
    ) -> None:
        centers = np.atleast_2d(np.asarray(centers, dtype=float))
        if centers.shape[1] != box.n:
            raise DensnavError(f"rbf: centres have dimension {centers.shape[1]}, box has {box.n}")
        widths = np.broadcast_to(np.asarray(widths, dtype=float), (centers.shape[0],)).copy()
        if np.any(widths <= 0) or not np.all(np.isfinite(widths)):
            raise DensnavError(f"rbf: widths must be positive and finite, got {widths.min()}")
        self.box = box
        self.centers = centers
        self.widths = widths
        self.constant = bool(constant)
        self._label = label

    @classmethod
    def on_grid(cls, box: Box, per_dim: int, width: float, constant: bool = True) -> RBFDictionary:
        """Centres on a ``per_dim``^n grid spanning the box (faces included)."""
        if per_dim < 1:
            raise DensnavError(f"rbf: grid must be >= 1 centre per axis, got {per_dim}")
        check_count(f"rbf:grid={per_dim} in {box.n} dimensions: the number of functions",
                    per_dim ** box.n, MAX_DICTIONARY)
        return cls(
            box, box.grid(per_dim), width, constant, label=f"rbf:grid={per_dim},width={width:g}"
        )

    @property
    def n_features(self) -> int:
        return self.centers.shape[0] + int(self.constant)

    @property
    def n_dims(self) -> int:
        return self.box.n

    @property
    def spec(self) -> str:
        return self._label or f"rbf:custom,k={self.centers.shape[0]}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "rbf",
            "box": self.box.to_dict(),
            "centers": self.centers.tolist(),
            "widths": self.widths.tolist(),
            "constant": self.constant,
            "label": self.spec,
        }

    def _gauss(self, X: np.ndarray) -> np.ndarray:
        """exp(-|x - c|^2 / (2 w^2)), (N, K). In 1-D and 2-D the squared distance is summed
        coordinate by coordinate (no (N, K, n) temporary; the same sums as einsum's, to the
        bit), else by einsum."""
        if X.shape[1] > 2:
            diff = X[:, None, :] - self.centers[None, :, :]
            return np.exp(-0.5 * np.einsum("nkj,nkj->nk", diff, diff) / self.widths**2)
        r2 = (X[:, 0, None] - self.centers[None, :, 0]) ** 2
        if X.shape[1] == 2:
            r2 += (X[:, 1, None] - self.centers[None, :, 1]) ** 2
        return np.exp(-0.5 * r2 / self.widths**2)

    def eval(self, X: np.ndarray) -> np.ndarray:
        X = as_rows(X, self.n_dims, self.spec)
        G = self._gauss(X)
        return np.hstack([np.ones((X.shape[0], 1)), G]) if self.constant else G

    def grad(self, X: np.ndarray) -> np.ndarray:
        X = as_rows(X, self.n_dims, self.spec)
        G = self._gauss(X)
        diff = X[:, None, :] - self.centers[None, :, :]  # (N, K, n)
        dG = -(G / self.widths**2)[:, :, None] * diff
        if self.constant:
            dG = np.concatenate([np.zeros((X.shape[0], 1, self.n_dims)), dG], axis=1)
        return dG



def patch_centers(center: np.ndarray, width: float, half: int, box: Box) -> np.ndarray:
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
            C = patch_centers(p, s, half, box)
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


