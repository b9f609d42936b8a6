"""Diagnostics of estimated generators: held-out derivative error, multi-step prediction of
observables, spectrum, the error against analytic generators and vector fields, and the
coverage of the state box by the data."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.linalg import expm

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.dictionaries import Dictionary
from estimation.operators import GeneratorOperators, analytic_model
from estimation.quadrature import box_quadrature, gram_matrix
from estimation.statistics import input_weights


def quadrature_nodes(dictionary: Dictionary) -> int:
    """Gauss nodes per axis that integrate products of two dictionary functions (exactly for
    polynomials of degree d: d + 1; 40 for RBF / orthonormalised dictionaries)."""
    degree = getattr(dictionary, "degree", None)
    return int(degree) + 2 if degree is not None else 40


def coordinate_coefficients(dictionary: Dictionary) -> np.ndarray:
    """A (n, D) with ``x_k ~ A[k] @ Psi(x)`` (L2 projection on the box; exact for polynomials)."""
    quad = box_quadrature(dictionary.box, quadrature_nodes(dictionary))
    P = dictionary.eval(quad.points)
    M = (P * quad.weights[:, None]).T @ P
    b = P.T @ (quad.weights[:, None] * quad.points)  # (D, n)
    return np.linalg.solve(M, b).T


def predict_dpsi(
    generators: np.ndarray, dictionary: Dictionary, X: np.ndarray, U: np.ndarray
) -> np.ndarray:
    """Predicted ``d/dt Psi(x)`` (N, D): row k is ``L(u_k) Psi(x_k)``, ``L(u) = L_0 + sum u_j L_j``.

    Parameters
    ----------
    generators
        (m+1, D, D) L_0..L_m (contract convention).
    dictionary
        The dictionary Psi they act on.
    X, U
        (N, n) states and (N, m) inputs.
    """
    P = dictionary.eval(X)
    W = input_weights(np.asarray(U, dtype=float))
    return np.einsum("nj,nk,jik->ni", W, P, generators)


def dpsi_error(
    generators: np.ndarray, dictionary: Dictionary, X: np.ndarray, U: np.ndarray, Xdot: np.ndarray
) -> float:
    """Relative Frobenius error ``||pred - dPsi||_F / ||dPsi||_F`` of the predicted ``d/dt Psi``
    on (held-out) samples, with ``dPsi = grad Psi(x) xdot``."""
    dpsi = np.einsum("ndk,nk->nd", dictionary.grad(X), Xdot)
    pred = predict_dpsi(generators, dictionary, X, U)
    return float(np.linalg.norm(pred - dpsi) / max(np.linalg.norm(dpsi), 1e-300))


def multistep_error(
    generators: np.ndarray,
    dictionary: Dictionary,
    episodes: list[dict[str, np.ndarray]],
    dt: float,
    horizon: int = 10,
) -> dict[str, float]:
    """Multi-step prediction of the state coordinates on held-out episodes.

    From Psi(x_0) of each episode, ``Psi_k = expm(dt L(u_k)) Psi_{k-1}`` with the logged (held)
    inputs, and ``x_k ~ A Psi_k``. Returned: ``relative`` = ||x_pred - x||_F / ||x - x_0||_F over
    the first ``horizon`` steps of every episode (0 perfect, 1 = no better than standing still),
    and ``rmse`` (state units).
    """
    if horizon < 1:
        raise DensnavError(f"multi-step prediction: horizon must be >= 1 step, got {horizon}")
    A = coordinate_coefficients(dictionary)
    runs = [(np.asarray(ep["x"], dtype=float), np.asarray(ep["u"], dtype=float))
            for ep in episodes if len(ep["x"]) >= 2]
    if not runs:
        raise DensnavError("multi-step prediction: no held-out episode has 2 rows")
    steps = np.array([min(horizon, len(x) - 1) for x, _ in runs])
    H, n, m = int(steps.max()), runs[0][0].shape[1], generators.shape[0] - 1
    Xp = np.zeros((len(runs), H + 1, n))  # episodes padded to the longest horizon
    Up = np.zeros((len(runs), H + 1, m))
    for e, (x, u) in enumerate(runs):
        Xp[e, : steps[e] + 1], Up[e, : steps[e] + 1] = x[: steps[e] + 1], u[: steps[e] + 1]
    psi = dictionary.eval(Xp[:, 0])  # (E, D), all episodes advanced together
    num = den = 0.0
    for k in range(1, H + 1):
        live = np.flatnonzero(steps >= k)
        Lu = generators[0] + np.einsum("ej,jab->eab", Up[live, k], generators[1:])
        psi[live] = np.einsum("eab,eb->ea", expm(dt * Lu), psi[live])
        num += float(np.sum((psi[live] @ A.T - Xp[live, k]) ** 2))
        den += float(np.sum((Xp[live, k] - Xp[live, 0]) ** 2))
    count = int(steps.sum())
    return {"relative": float(np.sqrt(num / max(den, 1e-300))), "rmse": float(np.sqrt(num / count)),
            "horizon_steps": int(horizon), "n_predictions": count}


def spectrum(generators: np.ndarray, k: int = 8) -> dict[str, Any]:
    """Leading eigenvalues (largest real part first) of the drift generator L_0 and the
    spectral radius of each input generator."""
    ev = np.linalg.eigvals(generators[0])
    ev = ev[np.argsort(-ev.real)][:k]
    return {
        "drift_leading": [[float(v.real), float(v.imag)] for v in ev],
        "drift_max_real": float(ev.real.max()) if ev.size else 0.0,
        "input_spectral_radius": [
            float(np.abs(np.linalg.eigvals(L)).max()) for L in generators[1:]
        ],
    }


def analytic_generators(operators: GeneratorOperators, dictionary: Dictionary) -> np.ndarray:
    """Projected analytic generators ``W_j M^{-1}`` (m+1, D, D) on ``dictionary``."""
    quad = box_quadrature(dictionary.box, quadrature_nodes(dictionary))
    W = operators.weak_form(dictionary, quad)
    M = gram_matrix(dictionary.eval, quad)
    return np.linalg.solve(M.T, W.transpose(0, 2, 1)).transpose(0, 2, 1)


def generator_error(
    generators: np.ndarray, dictionary: Dictionary, analytic: str | GeneratorOperators
) -> dict[str, Any]:
    """Relative Frobenius error of each L_j against analytic generators.

    ``per_operator[j] = ||L_j - L_j*||_F / ||L_j*||_F``; a true generator that is zero (the
    single integrator's drift) is measured against the mean norm of the nonzero true ones.
    ``max`` is the worst of them and ``overall`` the error of the stacked operator.
    """
    ops = analytic_model(analytic) if isinstance(analytic, str) else analytic
    if ops.n_inputs + 1 != generators.shape[0]:
        raise DensnavError(
            f"generator error: {getattr(ops, 'name', 'analytic model')} has {ops.n_inputs} inputs, "
            f"the estimate has {generators.shape[0] - 1}"
        )
    true = analytic_generators(ops, dictionary)
    norms = np.linalg.norm(true, axis=(1, 2))
    ref = float(norms[norms > 0].mean()) if np.any(norms > 0) else 1.0
    per = [float(np.linalg.norm(generators[j] - true[j]) / (norms[j] if norms[j] > 0 else ref))
           for j in range(true.shape[0])]
    overall = float(np.linalg.norm(generators - true) / max(np.linalg.norm(true), 1e-300))
    return {"reference": getattr(ops, "name", str(analytic)), "per_operator": per,
            "max": max(per), "overall": overall}


def servo_lag_bias(time_constant: float, timestep: float, dt: float) -> dict[str, float]:
    """Predicted relative bias of single-integrator generators for a velocity servo.

    A MuJoCo velocity servo ``m v' = kv (u - v)`` integrated implicitly (implicitfast) at the
    physics timestep h contracts ``v - u`` by ``r = 1 / (1 + h / tau)`` per step, tau = m / kv.
    Over a hold of S = dt / h steps starting from the previous velocity:

    * qvel at the end of the hold: ``v = u + r^S (v_prev - u)``  ->  bias ``r^S``;
    * backward difference (mean velocity; semi-implicit position update ``q += h v_new``):
      ``u + delta (v_prev - u)`` with ``delta = r (1 - r^S) / (S (1 - r))`` (~ tau / dt).

    With i.i.d. inputs, v_prev is uncorrelated with u_k, so the regression shrinks L_j by the
    factor (1 - bias): the relative generator error is ~ bias (plus sampling noise).
    """
    steps = max(int(round(dt / timestep)), 1)
    r = 1.0 / (1.0 + timestep / time_constant)
    return {
        "time_constant": float(time_constant),
        "timestep": float(timestep),
        "steps_per_hold": steps,
        "xdot": float(r**steps),
        "backward": float(r * (1.0 - r**steps) / (steps * (1.0 - r))),
    }


#: Gauss nodes per axis of the field-error quadrature, by state dimension (the fields compared
#: are smooth; 40^2 and 8^4 nodes resolve the shipped currents and double integrator).
FIELD_ERROR_NODES = {1: 80, 2: 40, 3: 14, 4: 8}


def field_error(
    fields: Callable[[np.ndarray], np.ndarray],
    reference: GeneratorOperators,
    box: Box,
    nodes: int | None = None,
) -> dict[str, Any]:
    """Relative RMS error over the box of estimated vector fields against reference fields.

    ``per_field[j] = ||f_j_hat - f_j||_{L2(X)} / ||f_j||_{L2(X)}`` (Euclidean norm of the
    vector at each point, integrated by Gauss-Legendre quadrature over the box, i.e. the RMS
    over the box relative to the RMS of the true field); a true field that is zero (no drift) is
    measured against the mean norm of the nonzero ones. ``max`` is the worst.

    Parameters
    ----------
    fields
        ``fields(X) -> (N, m+1, n)``, e.g. ``OperatorModel.fields``.
    reference
        Operators with a ``fields`` callable (a ``VectorFieldOperators``).
    box
        The box X.
    nodes
        Gauss nodes per axis (default :data:`FIELD_ERROR_NODES`).
    """
    quad = box_quadrature(box, nodes or FIELD_ERROR_NODES.get(box.n, 6))
    F_hat = np.asarray(fields(quad.points))
    F = np.asarray(reference.fields(quad.points))
    if F_hat.shape != F.shape:
        raise DensnavError(
            f"field error: estimated fields have shape {F_hat.shape}, the reference "
            f"{getattr(reference, 'name', '')} {F.shape}"
        )
    err = np.sqrt(quad.integrate(np.sum((F_hat - F) ** 2, axis=2)))
    norms = np.sqrt(quad.integrate(np.sum(F**2, axis=2)))
    ref = float(norms[norms > 0].mean()) if np.any(norms > 0) else 1.0
    per = [float(e / (nrm if nrm > 0 else ref)) for e, nrm in zip(err, norms, strict=True)]
    return {"reference": getattr(reference, "name", "reference"), "per_field": per,
            "max": max(per), "norm": "RMS over the box of |f_hat - f| / RMS of |f|"}


class CoverageCounter:
    """Counts of samples per cell of a ``bins^n`` grid of the box (and per slab of a ``4 bins``
    grid of each axis), accumulated block by block; :meth:`summary` is :func:`coverage`."""

    def __init__(self, box: Box, bins: int = 6) -> None:
        self.box, self.bins = box, int(bins)
        self.counts = np.zeros(self.bins**box.n, dtype=np.int64)
        self.slabs = np.zeros((box.n, 4 * self.bins), dtype=bool)
        self.lo = np.full(box.n, np.inf)
        self.hi = np.full(box.n, -np.inf)
        self.n_samples = self.n_inside = 0

    def add(self, X: np.ndarray) -> None:
        """Count the rows of X (N, n)."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        if X.size == 0:
            return
        box, b = self.box, self.bins
        inside = box.contains(X)
        s = (X[inside] - box.lo_array) / box.widths
        idx = np.clip((s * b).astype(np.int64), 0, b - 1)
        self.counts += np.bincount(np.ravel_multi_index(idx.T, (b,) * box.n),
                                   minlength=self.counts.size)
        fine = np.clip((s * 4 * b).astype(np.int64), 0, 4 * b - 1)
        for k in range(box.n):
            self.slabs[k, fine[:, k]] = True
        self.lo = np.minimum(self.lo, X.min(axis=0))
        self.hi = np.maximum(self.hi, X.max(axis=0))
        self.n_samples += X.shape[0]
        self.n_inside += int(inside.sum())

    def summary(self, min_count: int = 5) -> dict[str, Any]:
        return {
            "bins": self.bins,
            "cells": int(self.counts.size),
            "occupied": float(np.mean(self.counts > 0)),
            f"occupied_{min_count}": float(np.mean(self.counts >= min_count)),
            "inside": self.n_inside / self.n_samples if self.n_samples else 0.0,
            "axis_slabs_occupied": self.slabs.mean(axis=1).tolist(),
            "axis_range": np.stack([self.lo, self.hi], axis=1).tolist() if self.n_samples
            else [],
        }


def coverage(X: np.ndarray, box: Box, bins: int = 6, min_count: int = 5) -> dict[str, Any]:
    """How the samples X (N, n) fill the box: the fraction of the ``bins^n`` equal cells holding
    at least one and at least ``min_count`` samples, the fraction of the samples inside, and per
    axis the fraction of ``4 bins`` equal slabs that hold a sample and the sample range."""
    counter = CoverageCounter(box, bins)
    counter.add(X)
    return counter.summary(min_count)
