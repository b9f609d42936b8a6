"""The display frame of the rerun recording and the figures: the (x1, x2) plane in pixels.

rerun's 2-D view has its y axis pointing down and places an image's pixel (col, row) at
``[col, col + 1] x [row, row + 1]``. All 2-D content is logged in the pixel frame of the density
images, ``px = (x1 - lo1) / h1``, ``py = (hi2 - x2) / h2`` with ``h = width / P`` (P pixels per
axis), so the images and the overlays line up without relying on transforms and the state's
second coordinate points up on screen. States with n > 2 are drawn in the plane of the first
two coordinates, the others at the equilibrium (:func:`plane_lift`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from synthesis.problem import NavigationProblem

__all__ = ["DisplayFrame", "plane_lift"]


@dataclass(frozen=True)
class DisplayFrame:
    """Pixel frame of a P x P density grid over a 2-D box (see the module docstring)."""

    lo: tuple[float, float]
    hi: tuple[float, float]
    pixels: int

    @property
    def h(self) -> np.ndarray:
        return (np.asarray(self.hi) - np.asarray(self.lo)) / self.pixels

    def to_display(self, X: np.ndarray) -> np.ndarray:
        """World rows (..., 2) -> display rows (..., 2)."""
        X = np.asarray(X, dtype=float)
        h = self.h
        return np.stack([(X[..., 0] - self.lo[0]) / h[0], (self.hi[1] - X[..., 1]) / h[1]], -1)

    def to_world(self, P: np.ndarray) -> np.ndarray:
        """Display rows (..., 2) -> world rows (..., 2)."""
        P = np.asarray(P, dtype=float)
        h = self.h
        return np.stack([self.lo[0] + P[..., 0] * h[0], self.hi[1] - P[..., 1] * h[1]], -1)

    def cell_centers(self) -> np.ndarray:
        """(P * P, 2) world points of the pixel centres, row-major (row = image row)."""
        h = self.h
        x1 = self.lo[0] + (np.arange(self.pixels) + 0.5) * h[0]
        x2 = self.hi[1] - (np.arange(self.pixels) + 0.5) * h[1]
        G2, G1 = np.meshgrid(x2, x1, indexing="ij")
        return np.stack([G1.ravel(), G2.ravel()], axis=1)

    def histogram(self, X: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
        """(P, P) image of counts (or weights) of world points X (N, 2), rows top to bottom."""
        D = self.to_display(X)
        col = np.clip(np.floor(D[:, 0]).astype(int), 0, self.pixels - 1)
        row = np.clip(np.floor(D[:, 1]).astype(int), 0, self.pixels - 1)
        img = np.zeros((self.pixels, self.pixels))
        np.add.at(img, (row, col), 1.0 if weights is None else weights)
        return img

    def to_dict(self) -> dict[str, Any]:
        return {
            "lo": list(self.lo), "hi": list(self.hi), "pixels": self.pixels,
            "mapping": "px = (x1 - lo1) / h1, py = (hi2 - x2) / h2, h = (hi - lo) / pixels",
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DisplayFrame:
        return cls(tuple(d["lo"]), tuple(d["hi"]), int(d["pixels"]))


def plane_lift(problem: NavigationProblem) -> Callable[[np.ndarray], np.ndarray]:
    """Map points of the (x1, x2) plane to full states (other coordinates at the equilibrium).

    Problems with n > 2 (e.g. the force robot, x = (q, q')) are drawn in the plane of the first
    two coordinates with the remaining ones at the equilibrium's values (zero velocity)."""
    eq = np.asarray(problem.equilibrium, dtype=float)

    def lift(P: np.ndarray) -> np.ndarray:
        P = np.asarray(P, dtype=float)
        X = np.tile(eq, (P.shape[0], 1))
        X[:, :2] = P
        return X

    return lift
