"""Checking occupation bounds on the held feedback, and tightening the chain's bounds to meet them.

The chain's occupation rows are exact for the chain, but a feedback sampled every ``hold``
seconds moves along straight chords between samples and turns late near a set's boundary, so
near an active bound its occupation in the continuum can exceed the chain's. The check
simulates the model itself under the held feedback (RK4 sub-steps within each period, the
same fields the chain was built from) from a fixed, seeded sample of delta_0, integrates the
discounted time inside each probabilistic set, and the synthesis tightens the chain's bound of
every violated set by the measured ratio until the simulated occupations meet gamma with
:data:`CONFIDENCE_Z` standard errors to spare (a capped number of rounds).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

#: rollouts, RK4 sub-steps per held period and the seed of the check
CHECK_ROLLOUTS = 400
CHECK_SUBSTEPS = 4
CHECK_SEED = 12345
#: the simulation stops once no rollout moved for this many periods (or at the horizon)
PARKED_PERIODS = 50
#: a bound is met when the simulated occupation plus this many standard errors is <= gamma
CONFIDENCE_Z = 2.0
MAX_ROUNDS = 6


@dataclass
class HeldCheck:
    """Simulated discounted occupation of each probabilistic set (mass x time), with its
    standard error, and the horizon simulated."""

    occupation: np.ndarray
    stderr: np.ndarray
    horizon: float


def simulate_occupations(problem, fields: Callable[[np.ndarray], np.ndarray], policy,
                         hold: float, discount: float, regions: list,
                         horizon: float = 500.0) -> HeldCheck:
    """Discounted occupation of ``regions`` by ``policy`` held for ``hold`` seconds, on the
    model ``x' = f_0 + sum_j f_j u_j`` (see the module docstring)."""
    rng = np.random.default_rng(CHECK_SEED)
    X = np.asarray(problem.initial.sample(rng, CHECK_ROLLOUTS), dtype=float)
    mass = float(problem.initial.mass)
    R = X.shape[0]
    occ = np.zeros((len(regions), R))
    h = hold / CHECK_SUBSTEPS
    lo, hi = problem.box.lo_array, problem.box.hi_array

    def inside(Y: np.ndarray) -> np.ndarray:
        return np.stack([np.asarray(r.contains(Y), dtype=float) for r in regions])

    def rhs(Y: np.ndarray, U: np.ndarray) -> np.ndarray:
        F = np.asarray(fields(Y), dtype=float)
        return F[:, 0, :] + np.einsum("rjn,rj->rn", F[:, 1:, :], U)

    t, still, prev_in = 0.0, 0, inside(X)
    while t < horizon - 1e-12 and still < PARKED_PERIODS:
        U = np.asarray(policy(X, t), dtype=float)
        X_start = X.copy()
        for _ in range(CHECK_SUBSTEPS):
            k1 = rhs(X, U)
            k2 = rhs(X + 0.5 * h * k1, U)
            k3 = rhs(X + 0.5 * h * k2, U)
            k4 = rhs(X + h * k3, U)
            X = np.clip(X + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), lo, hi)
            now_in = inside(X)
            occ += 0.5 * h * (np.exp(-discount * t) * prev_in
                              + np.exp(-discount * (t + h)) * now_in)
            prev_in, t = now_in, t + h
        moved = np.abs(X - X_start).max() > 1e-12
        still = 0 if moved else still + 1
    return HeldCheck(mass * occ.mean(axis=1), mass * occ.std(axis=1, ddof=1) / np.sqrt(R), t)


def satisfied(check: HeldCheck, gamma: np.ndarray) -> bool:
    """Every simulated occupation's upper confidence bound is within its gamma."""
    return bool(np.all(check.occupation + CONFIDENCE_Z * check.stderr <= gamma))


def next_bounds(history: list[tuple[np.ndarray, HeldCheck]], gamma: np.ndarray) -> np.ndarray:
    """The chain's bounds for the next round, per violated set: a secant step on the simulated
    occupation as a function of the chain's bound through the last two rounds (the first
    round scales the bound by target / simulated), aiming at gamma less the confidence
    margin; kept within (0, gamma]."""
    bounds, check = history[-1]
    target = np.maximum(gamma - CONFIDENCE_Z * check.stderr, 0.5 * gamma)
    sim = check.occupation
    violated = sim + CONFIDENCE_Z * check.stderr > gamma
    step = bounds * target / np.maximum(sim, 1e-300)
    if len(history) > 1:
        b0, c0 = history[-2]
        slope = (sim - c0.occupation) / np.where(bounds != b0, bounds - b0, np.nan)
        secant = bounds + (target - sim) / np.where(slope > 0, slope, np.nan)
        step = np.where(np.isfinite(secant), secant, step)
    new = np.clip(step, 0.02 * bounds, gamma)
    return np.where(violated, np.minimum(new, bounds), bounds)
