"""A control-barrier safety filter that keeps a velocity robot out of the hard unsafe sets.

The program imposes hard safety (``gamma = 0``) on the density: ``rho = 0`` at collocation
points of the unsafe set and ``int_{X_a} rho <= 0``. A finite dictionary satisfies that only at
the points, and the recovered feedback ``u = rho_bar / rho`` is arbitrary where ``rho`` is
near zero, so trajectories can still cross an obstacle between the points (measured on the
suite's ``disk-hard``: 17 % of densnav-concentrated rollouts entered the disk). The filter
turns the density guarantee into a pointwise one for ``x' = u``:

for every hard obstacle with distance ``d(x)`` and outward normal ``n(x) = grad d``, the
barrier ``h(x) = d(x) - margin`` must satisfy ``h' = n . u >= -alpha h`` (Ames et al.'s
control-barrier condition; ``h`` can then only decay exponentially towards 0, never cross
it). The filtered input is the Euclidean projection of the nominal one onto
``{|u_j| <= u_max_j} ∩ {n_k . u >= -alpha h_k for every obstacle k}`` (a convex set that
contains ``u = 0`` whenever ``h >= 0``), computed by Dykstra's alternating projections,
vectorised over the rows. Where the nominal input already satisfies every condition it is
returned unchanged, so the filter only acts within ``u_max / alpha + margin`` of an obstacle.

A **moving** set (translated by ``o(t)`` at velocity ``v(t)``, :mod:`synthesis.regions`) has
``h(x, t) = d(x - o(t)) - margin`` and ``h' = n . (u - v)``: the condition becomes
``n . u >= n . v - alpha h``, the filter using the set's known velocity. (It may be
infeasible in the box when the set is faster than the robot; the projection then returns the
closest point found.)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from synthesis.actuation import saturate
from synthesis.problem import NavigationProblem

Policy = Callable[[np.ndarray, float], np.ndarray]

__all__ = ["BarrierFilter", "project_box_halfspaces"]


def project_box_halfspaces(U: np.ndarray, u_max: np.ndarray, normals: np.ndarray,
                           offsets: np.ndarray, iterations: int = 60,
                           tol: float = 1e-10) -> np.ndarray:
    """Rows of ``U`` projected onto ``{|u| <= u_max} ∩ {normals[:, k] . u >= offsets[:, k]}``.

    Parameters
    ----------
    U : (N, m) points to project.
    u_max : (m,) componentwise bound.
    normals : (N, K, m) half-space normals per row (a zero normal with offset <= 0 is void).
    offsets : (N, K) right-hand sides.
    iterations : at most this many Dykstra sweeps (the sets are a box and K half-spaces: a
        few dozen suffice for the filter's purpose, the final box projection keeps
        |u| <= u_max exactly); the sweeps stop early once no iterate moves by more than ``tol``.
    """
    X = U.copy()
    K = normals.shape[1]
    incr = [np.zeros_like(X) for _ in range(K + 1)]
    nn = np.einsum("nkm,nkm->nk", normals, normals)
    for _ in range(iterations):
        X_prev = X
        Y = X + incr[0]
        P = np.clip(Y, -u_max, u_max)
        incr[0] = Y - P
        X = P
        for k in range(K):
            Y = X + incr[k + 1]
            gap = offsets[:, k] - np.einsum("nm,nm->n", normals[:, k], Y)
            step = np.divide(gap, nn[:, k], out=np.zeros_like(gap), where=nn[:, k] > 0)
            P = Y + np.maximum(step, 0.0)[:, None] * normals[:, k]
            incr[k + 1] = Y - P
            X = P
        if np.max(np.abs(X - X_prev), initial=0.0) <= tol:
            break
    return np.clip(X, -u_max, u_max)


class BarrierFilter:
    """Wrap a policy so that a velocity robot never enters the problem's hard unsafe sets.

    Parameters
    ----------
    policy
        The nominal feedback ``policy(X, t) -> U`` (e.g. a densnav controller).
    problem
        A :class:`~synthesis.problem.NavigationProblem`; its unsafe regions with
        ``gamma == 0`` are filtered (probabilistic ones are left to the program).
    alpha
        Barrier rate (1/s): the distance to an obstacle may shrink at most like
        ``exp(-alpha t)``. With the robot's control period ``dt`` keep ``alpha dt < 1``.
    margin
        Clearance kept from every hard obstacle (the zero-order hold between control steps
        may eat into it by at most ``alpha dt`` of the current clearance).

    Raises
    ------
    DensnavError
        For a force-actuated robot (the condition above is for ``x' = u``; a second-order
        barrier is not implemented), or non-positive ``alpha``.
    """

    def __init__(self, policy: Policy, problem: NavigationProblem, *, alpha: float = 5.0,
                 margin: float = 0.01) -> None:
        if alpha <= 0 or margin < 0:
            raise DensnavError(f"safety filter: alpha must be > 0 and margin >= 0, got "
                               f"alpha={alpha}, margin={margin}")
        if not problem.robot_kind.single_integrator:
            raise DensnavError("safety filter: the barrier condition n . u >= -alpha h is for "
                               "the velocity robot (x' = u); the "
                               f"{problem.robot_kind.name} robot is not supported")
        hard = [region for region in problem.unsafe if float(region.gamma) == 0.0]
        self.names = [region.name for region in hard]
        self.regions = hard
        self.obstacles = [region.shape for region in hard]
        self.policy = policy
        self.alpha = float(alpha)
        self.margin = float(margin)
        self.u_max = problem.u_max.copy()

    def __call__(self, X: np.ndarray, t: float | None = None) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, dtype=float))
        U = saturate(np.asarray(self.policy(X, t), dtype=float).reshape(X.shape), self.u_max)
        if not self.obstacles:
            return U
        normals, offsets = [], []
        tt = 0.0 if t is None else float(np.max(np.asarray(t, dtype=float)))
        for region, obs in zip(self.regions, self.obstacles, strict=True):
            # a moving set: h = d(x - o(t)) - margin, h' = grad d . (u - v(t))
            d, g = obs.distance(X - region.offset(tt))
            normals.append(g)
            offsets.append(-self.alpha * (d - self.margin) + g @ region.velocity_at(tt))
        Nrm = np.stack(normals, axis=1)  # (N, K, n)
        off = np.stack(offsets, axis=1)  # (N, K)
        violated = np.any(np.einsum("nkm,nm->nk", Nrm, U) < off - 1e-12, axis=1)
        if np.any(violated):
            U[violated] = project_box_halfspaces(U[violated], self.u_max, Nrm[violated],
                                                 off[violated])
        return U

    def describe(self) -> dict[str, Any]:
        """Settings for provenance records."""
        inner = getattr(self.policy, "describe", None)
        return {"safety_filter": "control barrier (x' = u)", "alpha": self.alpha,
                "margin": self.margin, "obstacles": list(self.names),
                "policy": inner() if callable(inner) else type(self.policy).__name__}
