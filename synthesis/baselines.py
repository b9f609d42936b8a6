"""Baseline navigation policies: what a user would try before densnav.

Every baseline is a vectorised policy ``policy(X (N, n), t) -> U (N, m)`` with
``|U[:, j]| <= u_max`` componentwise, never NaN, usable wherever a densnav controller is:

* :class:`ProportionalPolicy`: saturated proportional control ``u = sat(k (c(t) - q))`` to the
  highest-weight target ``c(t)``;
* :class:`PotentialFieldPolicy`: an artificial potential field, attractive quadratic
  ``k_att ||q - c||^2 / 2`` plus Khatib's repulsive term ``eta (1/d - 1/d0)^2 / 2`` within the
  influence distance ``d0`` of every obstacle, the force saturated;
* :class:`DensityFeedbackPolicy`: the analytic density-function feedback of Zheng, Narayanan and
  Vaidya (RA-L 2023, "Safe navigation using density functions"): ``u`` along the gradient of
  ``rho(q) = prod_i Psi_i(q) / V(q)^alpha`` with ``V = ||q - c||^2`` and smooth inverse bumps
  ``Psi_i`` that are 0 inside obstacle i and 1 beyond its sensing margin; the gradient is
  analytic, normalised, and scaled by ``min(u_max, k ||q - c||)`` (exponential approach).

Position-level laws act on the first ``n_pos`` coordinates. For a force-actuated robot (state
``x = (q, q')``, ``n = 2 n_pos``) the position-level law gives a desired velocity ``v_d(q)`` and
the force tracks it, ``u = sat(k_v (v_d - q'))`` (for the proportional law this is the PD law
``sat(k_v (k (c - q) - q'))``).

Targets and obstacles (shapes of :mod:`densnav_data.geometry` in position space) come from a
problem with :func:`targets_from_problem` and :func:`obstacles_from_problem`, or are given
directly; :func:`make_baseline` builds any baseline
by name from a :class:`~synthesis.problem.NavigationProblem`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.geometry import Shape, as_rows
from synthesis.actuation import RobotKind, saturate
from synthesis.actuation import robot_kind as robot_kind_of
from synthesis.problem import NavigationProblem

WeightFn = Callable[[float], np.ndarray]


Obstacle = Shape  # a shape of densnav_data.geometry in position space (Ball or Box)


class _Baseline:
    """Common machinery: targets, time-varying target choice, force-robot velocity tracking.

    Parameters
    ----------
    targets
        (K, p) candidate target positions (p = n_pos).
    u_max
        Componentwise input bound (scalar or (m,)).
    robot_kind
        ``"velocity"`` (x = q, n = p) or ``"force"`` (x = (q, q'), n = 2 p): see
        :mod:`synthesis.actuation`.
    weights
        ``weights(t) -> (K,)`` the importance of each target at time t; None: target 0 always.
    velocity_gain
        Force robot only: ``u = sat(velocity_gain (v_d - q'))``.
    """

    name = "baseline"

    def __init__(
        self,
        targets: np.ndarray,
        u_max: float | Sequence[float],
        *,
        robot_kind: str | RobotKind = "velocity",
        weights: WeightFn | None = None,
        velocity_gain: float = 5.0,
    ) -> None:
        T = np.atleast_2d(np.asarray(targets, dtype=float))
        if T.size == 0 or not np.isfinite(T).all():
            raise DensnavError(f"{self.name}: targets must be a finite (K, p) array, got {T!r}")
        self.targets = T
        self.n_pos = T.shape[1]
        self.robot_kind = robot_kind_of(robot_kind)
        self.n_state = self.robot_kind.n_state(self.n_pos)
        self.u_max = np.broadcast_to(np.asarray(u_max, dtype=float), (self.n_pos,)).copy()
        if np.any(self.u_max <= 0):
            raise DensnavError(f"{self.name}: u_max must be > 0, got {u_max}")
        self.weights = weights
        self.velocity_gain = float(velocity_gain)

    @property
    def force_actuated(self) -> bool:
        return self.robot_kind.order == 2

    def target(self, t: float | None) -> np.ndarray:
        """The highest-weight target at time ``t`` (target 0 when no weights are given)."""
        if self.weights is None or len(self.targets) == 1:
            return self.targets[0]
        w = np.asarray(self.weights(0.0 if t is None else float(t)), dtype=float).ravel()
        return self.targets[int(np.argmax(w))]

    def velocity(self, Q: np.ndarray, goal: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def __call__(self, X: np.ndarray, t: float | None = None) -> np.ndarray:
        X = as_rows(X, self.n_state, self.name)
        goal = self.target(t)
        Q = X[:, : self.n_pos]
        V = self.velocity(Q, goal)
        if self.force_actuated:
            V = saturate(V, self.u_max)  # desired velocity bounded like the velocity robot's
            V = self.velocity_gain * (V - X[:, self.n_pos :])
        return saturate(V, self.u_max)

    def describe(self) -> dict[str, Any]:
        """Settings for provenance records."""
        return {"baseline": self.name, "targets": self.targets.tolist(),
                "u_max": self.u_max.tolist(), "n_state": self.n_state}


class ProportionalPolicy(_Baseline):
    """Saturated proportional control ``u = sat(gain (c(t) - q))`` (module docstring)."""

    name = "proportional"

    def __init__(self, targets, u_max, *, gain: float = 5.0, **kwargs) -> None:
        super().__init__(targets, u_max, **kwargs)
        if gain <= 0:
            raise DensnavError(f"proportional: gain must be > 0, got {gain}")
        self.gain = float(gain)

    def velocity(self, Q: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return self.gain * (goal - Q)

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "gain": self.gain}


class PotentialFieldPolicy(_Baseline):
    """Artificial potential field with Khatib-style obstacle repulsion (module docstring).

    ``u = sat(k_att (c - q) + sum_i eta (1/d_i - 1/d0) / d_i^2 grad d_i)`` for ``d_i < d0``,
    ``d_i`` the distance to obstacle i (floored at ``min_distance`` so it stays finite).
    Defaults (k_att = 2, eta = 0.02, d0 = 0.25) work under a 10 Hz zero-order hold: with
    k_att = 5 the sampled field chatters to a halt in front of a disk (measured on disk-hard)."""

    name = "potential-field"

    def __init__(
        self,
        targets,
        u_max,
        obstacles: Sequence[Obstacle] = (),
        *,
        k_att: float = 2.0,
        eta: float = 0.02,
        influence: float = 0.25,
        min_distance: float = 1e-3,
        **kwargs,
    ) -> None:
        super().__init__(targets, u_max, **kwargs)
        if k_att <= 0 or eta < 0 or influence <= 0:
            raise DensnavError(
                f"potential-field: need k_att > 0, eta >= 0, influence > 0; got "
                f"k_att={k_att}, eta={eta}, influence={influence}"
            )
        self.obstacles = tuple(obstacles)
        self.k_att, self.eta, self.influence = float(k_att), float(eta), float(influence)
        self.min_distance = float(min_distance)

    def velocity(self, Q: np.ndarray, goal: np.ndarray) -> np.ndarray:
        F = self.k_att * (goal - Q)
        for obs in self.obstacles:
            d, g = obs.distance(Q)
            d = np.maximum(d, self.min_distance)
            push = self.eta * (1.0 / d - 1.0 / self.influence) / d**2
            mag = np.where(d < self.influence, push, 0.0)
            F = F + mag[:, None] * g
        return F

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "k_att": self.k_att, "eta": self.eta,
                "influence": self.influence, "obstacles": [repr(o) for o in self.obstacles]}


def smooth_step(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The C^inf step ``phi(tau) = f(tau) / (f(tau) + f(1 - tau))``, ``f(s) = exp(-1/s)`` (s > 0).

    Returns ``(phi, dphi/dtau)``; phi = 0 for tau <= 0 and 1 for tau >= 1. Inside (0, 1),
    ``phi = sigmoid(1/(1-tau) - 1/tau)`` and ``phi' = phi (1 - phi) (1/tau^2 + 1/(1-tau)^2)``."""
    tau = np.asarray(tau, dtype=float)
    inside = (tau > 0) & (tau < 1)
    s = np.where(inside, tau, 0.5)
    z = 1.0 / (1.0 - s) - 1.0 / s
    phi_in = 0.5 * (1.0 + np.tanh(0.5 * z))  # sigmoid(z), overflow-free
    dphi_in = phi_in * (1.0 - phi_in) * (1.0 / s**2 + 1.0 / (1.0 - s) ** 2)
    phi = np.where(inside, phi_in, np.where(tau >= 1, 1.0, 0.0))
    dphi = np.where(inside, dphi_in, 0.0)
    return phi, dphi


class DensityFeedbackPolicy(_Baseline):
    """Density-function feedback (Zheng, Narayanan, Vaidya, RA-L 2023), module docstring.

    ``rho(q) = prod_i Psi_i(q) / V(q)^alpha``, ``V = ||q - c||^2``,
    ``Psi_i(q) = phi(d_i(q) / margin)`` with :func:`smooth_step` ``phi`` and ``d_i`` the distance to
    obstacle i. Since rho > 0 outside the obstacles, grad rho is parallel to
    ``grad log rho = sum_i grad Psi_i / Psi_i - alpha grad V / V`` (computed analytically);
    ``u = sat(min(u_max, gain ||q - c||) grad rho / ||grad rho||)``; u = 0 where rho = 0.
    """

    name = "density-feedback"

    def __init__(
        self,
        targets,
        u_max,
        obstacles: Sequence[Obstacle] = (),
        *,
        alpha: float = 1.0,
        margin: float = 0.2,
        gain: float = 5.0,
        **kwargs,
    ) -> None:
        super().__init__(targets, u_max, **kwargs)
        if alpha <= 0 or margin <= 0 or gain <= 0:
            raise DensnavError(
                f"density-feedback: need alpha, margin, gain > 0; got alpha={alpha}, "
                f"margin={margin}, gain={gain}"
            )
        self.obstacles = tuple(obstacles)
        self.alpha, self.margin, self.gain = float(alpha), float(margin), float(gain)

    def density(self, Q: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """rho(q) (N,) (infinite at the goal)."""
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        V = np.sum((Q - goal) ** 2, axis=1)
        num = np.ones(Q.shape[0])
        for obs in self.obstacles:
            d, _ = obs.distance(Q)
            num = num * smooth_step(d / self.margin)[0]
        with np.errstate(divide="ignore"):
            return num / V**self.alpha

    def grad_log_density(self, Q: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(grad log rho (N, p), mask (N,) of rows where rho > 0)``, analytic."""
        diff = Q - goal
        V = np.sum(diff**2, axis=1)
        G = -self.alpha * 2.0 * np.divide(diff, V[:, None], out=np.zeros_like(diff),
                                          where=V[:, None] > 0)
        alive = np.ones(Q.shape[0], dtype=bool)
        for obs in self.obstacles:
            d, g = obs.distance(Q)
            psi, dpsi = smooth_step(d / self.margin)
            alive &= psi > 0
            ratio = np.divide(dpsi, psi * self.margin, out=np.zeros_like(psi), where=psi > 0)
            G = G + ratio[:, None] * g
        return G, alive

    def velocity(self, Q: np.ndarray, goal: np.ndarray) -> np.ndarray:
        G, alive = self.grad_log_density(Q, goal)
        norm = np.linalg.norm(G, axis=1)
        speed = np.minimum(self.u_max.min(), self.gain * np.linalg.norm(Q - goal, axis=1))
        scale = np.divide(speed, norm, out=np.zeros_like(norm), where=(norm > 0) & alive)
        return scale[:, None] * G

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "alpha": self.alpha, "margin": self.margin,
                "gain": self.gain, "obstacles": [repr(o) for o in self.obstacles]}


# --------------------------------------------------------------------------------------------
# adapters from a NavigationProblem
# --------------------------------------------------------------------------------------------
def _attr(obj: Any, *names: str) -> Any:
    """First present attribute (or mapping key) among ``names``; None when absent."""
    for name in names:
        if isinstance(obj, dict) and name in obj:
            return obj[name]
        if hasattr(obj, name):
            return getattr(obj, name)
    return None


def obstacles_from_problem(problem: NavigationProblem) -> list[Obstacle]:
    """The unsafe regions of ``problem`` as position-space obstacles."""
    return [region.shape.leading(problem.n_positions) for region in problem.unsafe]


def targets_from_problem(problem: Any, grid: int = 201) -> np.ndarray:
    """(K, p) distinct target positions, from the objective's terms: the basis centre when the
    basis states one, else the maximiser of the basis over a ``grid`` tensor grid of the
    position domain (velocities 0 for the force robot). Duplicates (several terms on one basis
    location, e.g. a weight written as a sum of terms) are merged."""
    n_pos = problem.n_positions
    out: list[np.ndarray] = []
    for term in problem.terms:
        basis = _attr(term, "basis")
        center = _attr(basis, "center") if basis is not None else None
        if center is not None:
            c = np.asarray(center, dtype=float)[:n_pos]
        else:
            lo, hi = problem.box.lo_array[:n_pos], problem.box.hi_array[:n_pos]
            axes = [np.linspace(a, b, grid) for a, b in zip(lo, hi, strict=True)]
            P = np.stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")], axis=1)
            X = np.zeros((P.shape[0], problem.box.n))
            X[:, :n_pos] = P
            c = P[int(np.argmax(np.asarray(basis(X), dtype=float)))]
        if not any(np.allclose(c, o) for o in out):
            out.append(c)
    if not out:
        raise DensnavError(f"baselines: problem {getattr(problem, 'name', '?')!r} has no objective")
    return np.asarray(out)


def weights_from_problem(problem: Any) -> WeightFn:
    """``t -> (K,)`` the objective density m(c_k, t) at each target (at rest for the force
    robot): the target with the largest value is the highest-weight target at time t."""
    targets = targets_from_problem(problem)
    X = np.zeros((len(targets), problem.box.n))
    X[:, : targets.shape[1]] = targets

    B = np.asarray(problem.bases(X), dtype=float)  # the targets are fixed: b_i(c_k) once

    def weights(t: float) -> np.ndarray:
        return B @ np.asarray(problem.weights(np.asarray(float(t))), dtype=float)[0]

    return weights


BASELINES: dict[str, type[_Baseline]] = {
    "proportional": ProportionalPolicy,
    "potential-field": PotentialFieldPolicy,
    "density-feedback": DensityFeedbackPolicy,
}


def make_baseline(name: str, problem: Any, **options: Any) -> _Baseline:
    """Build baseline ``name`` (a key of :data:`BASELINES`) for ``problem``.

    Targets, their time-varying weights, u_max, the state dimension and (for the potential field
    and the density feedback) the obstacles come from the problem; ``options`` override the
    baseline's settings (gains, influence distance, alpha, margin...)."""
    try:
        cls = BASELINES[name]
    except KeyError:
        raise DensnavError(f"unknown baseline {name!r}; choose from {sorted(BASELINES)}") from None
    kwargs: dict[str, Any] = {"robot_kind": problem.robot_kind}
    targets = targets_from_problem(problem)
    if len(targets) > 1:
        kwargs["weights"] = weights_from_problem(problem)
    if cls is not ProportionalPolicy:
        kwargs["obstacles"] = obstacles_from_problem(problem)
    kwargs.update(options)
    return cls(targets, problem.u_max, **kwargs)
