"""Convergence by a deadline: ``[stabilization] kind = "deadline"``, ``time``, ``radius``,
``fraction`` (default 1.0), optional ``gain`` of the local stabiliser.

The constraint is linear in the occupancy: at time T_c at least ``fraction`` of delta_0's mass
lies in the ball of radius r around the equilibrium. The clock program imposes it with a
penalty mu on the chain's mass outside the ball at T_c (the constraint's Lagrangian). For a
hard deadline mu is large enough that the chain leaves at most
``synthesis.clock.synthesize.DEADLINE_TOL`` outside; for ``fraction < 1`` mu is the smallest
multiplier, found by bisection on log mu (:func:`fit_multiplier`, one backward sweep per
evaluation), at which the chain's outside mass is at most ``1 - fraction``. After T_c the
local stabiliser ``u = sat(-gain (x - x_e))`` keeps the state in the ball. A deadline
shorter than the minimum travel time from delta_0's support is refused.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from synthesis.chain.build import speed_bounds
from synthesis.spec import check_keys, number

DEADLINE_KEYS = ("kind", "time", "radius", "fraction", "gain")
#: bisection steps on log10 mu, over DECADES decades below the hard deadline's multiplier
BISECTIONS = 20
DECADES = 12.0
#: the bisection stops once the outside mass is within this share of the allowed one
FRACTION_RTOL = 1e-3


@dataclass
class Deadline:
    """A convergence deadline (see the module docstring)."""

    time: float
    radius: float
    fraction: float
    gain: float | None
    equilibrium: np.ndarray

    def cells_inside(self, grid: Any) -> np.ndarray:
        """(N,) cells lying wholly inside the ball."""
        c = grid.centres()
        far = np.linalg.norm(np.abs(c - self.equilibrium) + 0.5 * grid.h, axis=1)
        return far <= self.radius

    def stabiliser(self, problem: Any, hold: float, start: float) -> dict[str, Any]:
        """The local law from ``start`` (the chain's deadline) on: gain ``1 / (2 hold)`` by
        default (no overshoot when held)."""
        gain = self.gain if self.gain is not None else (0.5 / hold if hold > 0 else 2.0)
        return {"time": self.time, "start": start, "radius": self.radius,
                "fraction": self.fraction,
                "gain": float(gain), "equilibrium": self.equilibrium.tolist()}


def parse_deadline(problem: Any) -> Deadline | None:
    """The problem's deadline, or None when ``[stabilization] kind`` is not ``"deadline"``."""
    st = dict(problem.stabilization or {})
    if st.get("kind") != "deadline":
        return None
    where = f"{problem.source}: stabilization"
    check_keys(st, DEADLINE_KEYS, where, ("time", "radius"))
    fraction = number(st.get("fraction", 1.0), f"{where}.fraction", positive=True)
    if fraction > 1.0:
        raise DensnavError(f"{where}.fraction: must be in (0, 1], got {fraction}")
    if problem.n_positions != problem.n_dims:
        raise DensnavError(f"{where}: deadlines need a velocity robot (the local stabiliser "
                           f"is u = -gain (x - x_e)); problem {problem.name!r} is "
                           f"{problem.robot_kind}")
    gain = st.get("gain")
    return Deadline(number(st["time"], f"{where}.time", positive=True),
                    number(st["radius"], f"{where}.radius", positive=True), fraction,
                    None if gain is None else number(gain, f"{where}.gain", positive=True),
                    np.asarray(problem.equilibrium, dtype=float))


def minimum_travel_time(problem: Any, chain: Any, fields: Any, deadline: Deadline
                        ) -> tuple[float, np.ndarray]:
    """A lower bound on the time the slowest point of delta_0's support needs to reach the
    ball: per axis the distance to the ball over the largest speed along that axis
    (:func:`synthesis.chain.build.speed_bounds`), the largest over the axes, over the cells
    delta_0 charges (their corner nearest the ball); and that cell's centre."""
    grid = chain.grid
    v = speed_bounds(fields, grid, chain.rates.u_max)
    cells = np.flatnonzero(chain.initial > 1e-12 * float(chain.initial.max()))
    c = grid.centres(cells)
    gap = np.maximum(np.abs(c - deadline.equilibrium) - 0.5 * grid.h, 0.0)
    dist = np.maximum(np.linalg.norm(gap, axis=1) - deadline.radius, 0.0)
    # per axis: the axis' share of the straight path, at that axis' top speed
    share = gap / np.maximum(np.linalg.norm(gap, axis=1, keepdims=True), 1e-300)
    t = np.max(share * dist[:, None] / np.maximum(v, 1e-300), axis=1)
    i = int(np.argmax(t))
    return float(t[i]), c[i]


def fit_multiplier(sweep: Callable[[float], tuple[float, Any]], allowed: float, mu_max: float,
                   *, steps: int = BISECTIONS, decades: float = DECADES,
                   rtol: float = FRACTION_RTOL) -> tuple[float, Any, Any, int]:
    """The smallest multiplier mu in ``[mu_max 10^-decades, mu_max]`` whose sweep leaves at
    most ``allowed`` of the mass outside the ball, by bisection on log10 mu.

    ``sweep(mu) -> (outside, payload)``; the outside mass is non-increasing in mu (the
    Lagrangian's optimiser trades objective for the constraint as mu grows). Returns
    ``(mu, payload, below, sweeps)``: the best feasible mu found and its sweep, and
    ``(outside, sweep)`` at the largest infeasible mu tried (None if there is none): at a
    jump of the outside mass the LP optimum mixes these two. If even ``mu_max`` leaves more
    than ``allowed`` outside, its own sweep (the caller refuses the deadline).
    """
    hi = np.log10(mu_max)
    out_hi, best = sweep(mu_max)
    if out_hi > allowed:
        return mu_max, best, None, 1
    lo = hi - decades
    out_lo, payload = sweep(10.0 ** lo)
    if out_lo <= allowed:
        return 10.0 ** lo, payload, None, 2
    low = (out_lo, payload)
    n = 2
    for _ in range(steps):
        if allowed - out_hi <= rtol * allowed:
            break
        mid = 0.5 * (lo + hi)
        out, payload = sweep(10.0 ** mid)
        n += 1
        if out <= allowed:
            hi, out_hi, best = mid, out, payload
        else:
            lo, low = mid, (out, payload)
    return 10.0 ** hi, best, low, n
