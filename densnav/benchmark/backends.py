"""Closed-loop evaluation backends of the benchmark suite: MuJoCo or model-based RK4.

Every closed-loop method is evaluated on the same initial states ``X0`` by one backend:
``mujoco`` (:func:`densnav.evaluation.evaluate`, batched MuJoCo closed loop) or ``rk4`` (the
model-based rollouts of :mod:`synthesis.rollout`, for fast tests).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from densnav.benchmark.registry import SuiteSettings
from densnav.evaluation import evaluate, interval_metrics
from densnav.metrics import compute_metrics, trajectory_objective
from densnav_data.errors import DensnavError
from synthesis.actuation import analytic_operators
from synthesis.rollout import integrate_rk4


@dataclass
class Evaluation:
    """One method on one problem: per-rollout objectives and eval's metrics."""

    per_rollout: np.ndarray  # (R,) mass x objective of each rollout (their mean is J)
    metrics: dict[str, Any]
    X: np.ndarray | None = None  # (R, T+1, n) trajectories (for figures)


def _mass(problem: Any) -> float:
    return float(problem.initial.mass)


def _per_rollout(problem: Any, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    trunc, tail = trajectory_objective(problem, t, X)
    return _mass(problem) * (trunc + tail)


@dataclass
class _Rollouts:
    """The fields of :class:`sim.batched.ClosedLoopResult` that eval's metrics read."""

    t: np.ndarray
    X: np.ndarray
    U: np.ndarray
    control_dt: float
    timestep: float
    substeps: int = 1
    wall_seconds: float = 0.0


def _evaluate_rk4(problem: Any, policy: Any, X0: np.ndarray, s: SuiteSettings,
                  predicted: float | None) -> Evaluation:

    fields = analytic_operators(problem).fields
    n_steps = int(round(s.horizon / s.control_dt))
    t0 = time.perf_counter()
    X = integrate_rk4(fields, policy, X0, s.control_dt, n_steps)
    t = np.arange(n_steps + 1) * s.control_dt
    U = np.stack([policy(X[:, k], float(t[k])) for k in range(n_steps)], axis=1)
    ro = _Rollouts(t, X, U, s.control_dt, s.control_dt, 1, time.perf_counter() - t0)
    metrics, _ = compute_metrics(problem, ro, objective_predicted=predicted, seed=s.seed)
    metrics |= interval_metrics(policy, metrics["objective_mc"])
    return Evaluation(per_rollout=_per_rollout(problem, t, X), metrics=metrics, X=X)


def _evaluate_mujoco(problem: Any, policy: Any, X0: np.ndarray, s: SuiteSettings,
                     predicted: float | None) -> Evaluation:
    res = evaluate(problem, policy, n_rollouts=X0.shape[0], horizon=s.horizon,
                   control_dt=s.control_dt, seed=s.seed, objective_predicted=predicted,
                   reference_rollouts=0, progress=False, X0=X0)
    X, t = np.asarray(res.rollouts.X), np.asarray(res.rollouts.t)
    if X.shape[0] != X0.shape[0] or not np.allclose(X[:, 0, :], X0, atol=1e-6):
        raise DensnavError("benchmark: the evaluation did not start from the suite's samples X0 "
                           "(same seed, same delta_0 sampler expected)")
    return Evaluation(per_rollout=_per_rollout(problem, t, X), metrics=dict(res.metrics), X=X)


def evaluate_policy(problem: Any, policy: Any, X0: np.ndarray, settings: SuiteSettings,
                    predicted: float | None = None) -> Evaluation:
    """Closed-loop evaluation of ``policy`` from exactly the states ``X0``."""
    if settings.backend == "rk4":
        return _evaluate_rk4(problem, policy, X0, settings, predicted)
    if settings.backend == "mujoco":
        return _evaluate_mujoco(problem, policy, X0, settings, predicted)
    raise DensnavError(f"benchmark: backend {settings.backend!r} is not 'mujoco' or 'rk4'")
