"""Gauss-Legendre tensor quadrature on a box, and the integrals built from it.

A rule with ``q`` nodes per axis integrates polynomials of degree ``2q - 1`` in each variable
exactly, so the Gram matrix of a degree-``d`` polynomial dictionary is exact with ``q = d + 1``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from densnav_data.geometry import Box


@dataclass(frozen=True)
class Quadrature:
    """Nodes ``points`` (Q, n) and weights ``weights`` (Q,) with sum(weights) = vol(box)."""

    points: np.ndarray
    weights: np.ndarray

    def integrate(self, values: np.ndarray) -> np.ndarray:
        """Integral of sampled values (Q, ...) over the box: ``weights @ values``."""
        return np.tensordot(self.weights, values, axes=(0, 0))


def box_quadrature(box: Box, nodes_per_dim: int) -> Quadrature:
    """Tensor Gauss-Legendre rule with ``nodes_per_dim`` nodes per axis on ``box``."""
    points, weights = box.rule(nodes_per_dim)
    return Quadrature(points=points, weights=weights)


def gram_matrix(features: Callable[[np.ndarray], np.ndarray], quad: Quadrature) -> np.ndarray:
    """``M = int Psi Psi^T dx`` (D, D) for a feature map ``features(X) -> (N, D)``."""
    P = features(quad.points)
    return (P * quad.weights[:, None]).T @ P


def project_function(
    features: Callable[[np.ndarray], np.ndarray],
    g: Callable[[np.ndarray], np.ndarray],
    quad: Quadrature,
) -> np.ndarray:
    """``int Psi g dx`` (D,) for ``g(X) -> (N,)``; (D, k) if ``g`` returns (N, k)."""
    P = features(quad.points)
    G = np.asarray(g(quad.points))
    return P.T @ (quad.weights[:, None] * G) if G.ndim == 2 else P.T @ (quad.weights * G)
