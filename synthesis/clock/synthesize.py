"""``synthesize_clock``: the time-expanded chain program, a problem in, a feedback u(x, t) out.

Steps (``docs/clock.md``): the static chain of the problem (upwind rates, hard fixed sets
blocked, held-control admissibility near them), the reward bases' cell averages, the horizon
T (the deadline's time, else ``[synthesis] horizon``, else ``[evaluation] horizon``), the step
``delta = T / ceil(T max_rate)``, the tail value at T (the stationary chain of the terms with
weights ``a exp(-lambda t)``, or, with a deadline, the value of resting at the equilibrium
minus a penalty outside the ball), the moving sets' cells per level, and one backward sweep
(:mod:`synthesis.clock.program`).
"""

from __future__ import annotations

import resource
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.geometry import Ball, Box
from densnav_data.provenance import provenance
from synthesis.chain.build import (
    cell_nodes,
    hold_action_mask,
    hold_zone,
    speed_bounds,
    touching_cells,
)
from synthesis.chain.chain import ControlledChain
from synthesis.chain.iteration import action_effort, policy_iteration
from synthesis.chain.rates import upwind_rates
from synthesis.chain.synthesize import fields_of, problem_grid, synthesize_chain
from synthesis.clock.controller import ClockChainController
from synthesis.clock.deadline import Deadline, fit_multiplier, minimum_travel_time, parse_deadline
from synthesis.clock.program import backward_sweep
from synthesis.timeweights import PiecewiseWeight

#: default number of levels (intervals on which the moving sets' cells are frozen)
DEFAULT_LEVELS = 64
#: penalty rate on a moving hard set's cells, and at the deadline outside the ball, relative
#: to the largest objective over the horizon
PENALTY = 1e4
#: share of the robot's one-period travel added to the moving sets' growth
MARGIN_ROBOT = 0.0
#: the chain's mass outside the ball at a hard deadline above which the deadline is infeasible
DEADLINE_TOL = 1e-6


@dataclass
class ClockResult:
    """Outcome of :func:`synthesize_clock`."""

    status: str
    objective_predicted: float
    controller: ClockChainController
    solve_seconds: float
    report: dict[str, Any]
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        return {"status": self.status, "method": "clock",
                "objective_predicted": self.objective_predicted,
                "solve_seconds": round(self.solve_seconds, 4), **self.report,
                "notes": self.notes}


def _tail_terms(problem: Any, T: float) -> tuple[float, list[tuple[int, float]], list[int]]:
    """The common rate of the terms whose weights are ``a exp(-lambda t)`` (K = 1) after T (a
    piecewise weight's last piece counts when it starts by T), those terms with their
    amplitudes, and the other terms' indices."""
    exp_terms, others, rate = [], [], None
    for k, term in enumerate(problem.terms):
        w = term.weight
        if isinstance(w, PiecewiseWeight) and float(w.times[-1]) <= T:
            w = w.pieces[-1]
        lam = -float(w.F[0, 0]) if w.order == 1 and getattr(w, "stationary", True) else None
        if lam is not None and lam > 0 and (rate is None or abs(lam - rate) <= 1e-12 * lam):
            rate = lam
            exp_terms.append((k, float(w.e[0] * w.s0[0])))
        else:
            others.append(k)
    return (1.0 if rate is None else rate), exp_terms, others


def _static_chain(problem: Any, fields: Any, grid: Any, m: int, hold: float,
                  reward: np.ndarray, rate: float) -> ControlledChain:
    """The chain with the fixed hard sets blocked (and held-control masks near them)."""
    u_max = problem.u_max_vector(m)
    rates = upwind_rates(fields, grid, u_max, n_inputs=m, face_nodes=2)
    d = problem.initial.cell_masses(grid, cell_nodes(grid.n_dims))
    hard = [r for r in problem.unsafe if not r.moving]
    if any(float(r.gamma) > 0 for r in problem.unsafe):
        bad = next(r for r in problem.unsafe if float(r.gamma) > 0)
        raise DensnavError(f"{problem.source}: unsafe set {bad.name!r} has gamma > 0; the "
                           "clock program takes hard sets only (gamma = 0)")
    blocked = np.zeros(grid.n_cells, dtype=bool)
    blocked_by = []
    for region in hard:
        cells = touching_cells(region, grid)
        blocked |= cells
        blocked_by.append((str(region.name), cells))
    A = int(np.prod([inp.n_atoms for inp in rates.inputs]))
    mask, zone = None, np.zeros(grid.n_cells, dtype=bool)
    if hold > 0 and hard:
        zone = hold_zone(hard, grid, hold * speed_bounds(fields, grid, u_max)) & ~blocked
        mask = np.ones((grid.n_cells, A), dtype=bool)
        cells = np.flatnonzero(zone)
        mask[cells] = hold_action_mask(hard, fields, grid, rates, hold, cells)
    return ControlledChain(rates, rate, reward, d, blocked, [], [], mask, zone, blocked_by)


def _moving_cells(problem: Any, grid: Any, t0: float, t1: float, margin: float
                  ) -> np.ndarray:
    """(N,) cells that a moving set, grown by ``margin``, touches at some time in [t0, t1]."""
    out = np.zeros(grid.n_cells, dtype=bool)
    for region in problem.unsafe:
        if not region.moving:
            continue
        a, b = region.offset(np.array([t0, t1]))
        mid, half = 0.5 * (a + b), 0.5 * np.abs(b - a)
        sh = region.shape
        if isinstance(sh, Ball):
            shape: Any = Ball(tuple(sh.center_array + mid),
                              sh.radius + float(np.linalg.norm(half)) + margin)
        else:
            shape = Box(tuple(sh.lo_array + mid - half - margin),
                        tuple(sh.hi_array + mid + half + margin))
        out |= touching_cells(shape, grid)
    return out


def _horizon(problem: Any, deadline: Deadline | None, horizon: float | None,
             hold: float) -> float:
    if deadline is not None:
        # one control period early: a held control is up to one period stale, and the local
        # law covers the last period (docs/clock.md, section 3)
        return deadline.time - hold if deadline.time > 2 * hold else deadline.time
    if horizon is not None:
        return float(horizon)
    syn = problem.synthesis or {}
    return float(syn.get("horizon", (problem.evaluation or {}).get("horizon", 500.0)))


def synthesize_clock(problem: Any, operators: Any, *, cells: int | Sequence[int] | None = None,
                     levels: int | None = None, hold: float | None = None,
                     horizon: float | None = None, substeps: int = 1,
                     moving_margin: float | None = None, progress: Any = None) -> ClockResult:
    """Solve ``problem``'s time-expanded chain program and recover the feedback u(x, t).

    Parameters
    ----------
    problem
        A :class:`synthesis.problem.NavigationProblem`: any weights, hard unsafe sets (fixed or
        moving), optionally ``[stabilization] kind = "deadline"``.
    operators
        Anything with ``fields(X) -> (N, m + 1, n)``, ``n_dims`` and ``n_inputs``.
    cells
        Cells per axis (default the problem's ``[synthesis] cells``, else the chain's default).
    levels
        Intervals on which the moving sets' cells are frozen (default ``[synthesis] levels``,
        else 64, more when a set moves more than one cell per level).
    hold
        The control period (default ``[evaluation] control_dt``, else 0.1 s): moving sets are
        grown by the distance robot and set cover in one period.
    horizon
        End of the time-expanded part (ignored with a deadline: its time).
    substeps
        Steps per CFL step (>= 1; more: a finer time discretisation).
    moving_margin
        Growth of the moving sets (default: what the set covers in one period, plus
        :data:`MARGIN_ROBOT` x the robot's, plus half a cell diagonal).
    progress
        Called with a short message (unused for now but kept for the common interface).

    Length: one linear recipe (chain, horizon, tail, penalties, sweep, report) whose steps
    share many locals; splitting it would pass them all around.
    """
    t_start, cpu_start = time.perf_counter(), time.process_time()
    fields = fields_of(operators, problem)
    m = int(operators.n_inputs)
    grid = problem_grid(problem, cells)
    if hold is None:
        hold = float((problem.evaluation or {}).get("control_dt", 0.1))
    deadline = parse_deadline(problem)
    T = _horizon(problem, deadline, horizon, hold)
    if not T > 0:
        raise DensnavError(f"{problem.source}: the clock program's horizon must be > 0, got {T}")
    nodes = cell_nodes(grid.n_dims)
    B = np.stack([grid.cell_average(term.basis, nodes) for term in problem.terms], axis=1)
    rate, tail_terms, others = _tail_terms(problem, T)
    tail_reward = sum((a * B[:, k] for k, a in tail_terms), np.zeros(grid.n_cells))
    chain = _static_chain(problem, fields, grid, m, hold, tail_reward, rate)
    d = chain.initial
    mass = float(d.sum())
    K = int(np.ceil(T * chain.rates.max_rate() * max(1, int(substeps))))
    delta = T / K
    t_mid = (np.arange(K) + 0.5) * delta
    W = problem.weights(t_mid)  # (K, terms)
    bmax = float(np.max(np.abs(B).max(axis=0) @ np.abs(W).max(axis=0).reshape(-1, 1)))
    scale = PENALTY * max(bmax * T, 1.0)
    notes: list[str] = []
    zero = np.argmin(np.where(chain.allowed, action_effort(chain), np.inf), axis=1)
    report: dict[str, Any] = {"cells": list(grid.shape), "steps": K, "delta": delta,
                              "horizon": T}
    if deadline is not None:
        t_min, where = minimum_travel_time(problem, chain, fields, deadline)
        report["minimum_travel_time"] = t_min
        if deadline.time < t_min:
            raise DensnavError(
                f"{problem.source}: [stabilization] time = {deadline.time:g} s is shorter than "
                f"the minimum travel time {t_min:.4g} s from delta_0's support (at "
                f"{np.round(where, 3).tolist()}) into the ball of radius {deadline.radius:g}; "
                "the deadline is infeasible")
        after = sum(float(problem.terms[k].weight.tail_integral(T)
                          * problem.terms[k].basis(problem.equilibrium[None])[0])
                    for k in range(len(problem.terms)))
        inside = deadline.cells_inside(grid)
        if not inside.any():
            raise DensnavError(f"{problem.source}: [stabilization] radius = {deadline.radius:g}"
                               " holds no whole cell; use more cells or a larger radius")
        terminal = np.full(grid.n_cells, after)
        terminal_penalty = np.where(inside, 0.0, 1.0)  # times the multiplier
        terminal_action, tail_controls = zero, None
    else:
        terminal_penalty = None
        if tail_terms:
            res = policy_iteration(chain)
            terminal = np.exp(-rate * T) * np.nan_to_num(res.evaluation.V)
            terminal_action = res.policy.indices()
            tail_controls = chain.controls(res.policy)
        else:
            terminal, terminal_action = np.zeros(grid.n_cells), zero
            tail_controls = np.zeros((grid.n_cells, m))
        if others:
            bound = sum(float(np.abs(B[:, k]).max() * problem.terms[k].weight.tail_abs_bound(T))
                        for k in others)
            report["dropped_tail_bound"] = bound * mass
            notes.append(f"terms {others} are left out after T = {T:g} s (their tail is at "
                         f"most {bound * mass:.3g})")
    moving = [r for r in problem.unsafe if r.moving]
    penalty = None
    if moving:
        speed = float(np.linalg.norm(speed_bounds(fields, grid, chain.rates.u_max)))
        vmax = max(r.motion.speed() for r in moving)
        L = int(levels or (problem.synthesis or {}).get("levels", DEFAULT_LEVELS))
        L = max(L, int(np.ceil(T * vmax / float(np.min(grid.h)))))
        per = int(np.ceil(K / L))
        margin = (float(moving_margin) if moving_margin is not None else
                  hold * (MARGIN_ROBOT * speed + vmax) + 0.5 * float(np.linalg.norm(grid.h)))
        masks = [_moving_cells(problem, grid, lv * per * delta, min(K, (lv + 1) * per) * delta,
                               margin) for lv in range(int(np.ceil(K / per)))]
        report |= {"levels": len(masks), "moving_margin": margin}

        def penalty(k: int) -> np.ndarray:
            return masks[k // per] * scale
    else:
        report["levels"] = 1

    def reward(k: int) -> np.ndarray:
        return B @ W[k]

    live = chain.live

    def sweep(mu: float) -> tuple[float, Any]:
        out = backward_sweep(chain, n_steps=K, delta=delta, reward=reward,
                             terminal_value=terminal, terminal_action=terminal_action,
                             penalty=penalty, terminal_penalty=(
                                 None if terminal_penalty is None else mu * terminal_penalty),
                             value_scale=bmax * T + float(np.max(np.abs(terminal))))
        return (0.0 if terminal_penalty is None else float(d[live] @ out.P0[live]) / mu / mass,
                out)

    mu, below = scale, None
    if deadline is not None and deadline.fraction < 1.0:
        mu, sol, below, n_sweeps = fit_multiplier(sweep, 1.0 - deadline.fraction, scale)
        report |= {"deadline_multiplier": mu, "deadline_sweeps": n_sweeps}
    else:
        sol = sweep(scale)[1]
    J = float(d[live] @ (sol.V0 + sol.O0 + sol.P0)[live])
    if deadline is not None:
        outside = float(d[live] @ sol.P0[live]) / mu / mass
        report["chain_outside_fraction"] = outside
        if below is not None:
            report |= _mixture(J, outside, below, 1.0 - deadline.fraction, d[live], live)
        report["objective_penalised"] = float(d[live] @ sol.V0[live])
        if outside > max(DEADLINE_TOL, 1.0 - deadline.fraction):
            raise DensnavError(
                f"{problem.source}: [stabilization] time = {deadline.time:g} s: the chain "
                f"leaves {outside:.3g} of delta_0 outside the ball at the deadline; the "
                "deadline is infeasible on this grid")
    if deadline is not None:
        report |= _deadline_cost(problem, operators, grid, hold, J)
    if moving:
        report["chain_moving_occupation"] = float(d[live] @ sol.O0[live]) / scale
    controls = _action_controls(chain)
    base = controls(np.arange(grid.n_cells), sol.base)
    events = controls(sol.event_cells, sol.event_actions)
    seconds = time.perf_counter() - t_start
    report |= {"events": int(sol.event_steps.size), "n_viable_cells": int(live.sum()),
               "program_size": {"cells": grid.n_cells, "steps": K, "actions": chain.n_actions,
                                "occupancy_variables": grid.n_cells * K * chain.n_actions},
               "cpu_seconds": round(time.process_time() - cpu_start, 3),
               "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    info = dict(report, solve_seconds=round(seconds, 3),
                operators=getattr(operators, "name", type(operators).__name__))
    controller = ClockChainController(
        grid, base, sol.event_steps, sol.event_cells, events, delta, K,
        chain.rates.u_max, tail=tail_controls,
        deadline=None if deadline is None else deadline.stabiliser(problem, hold, T),
        exact=chain.hold_zone,
        landing=hold if problem.robot_kind.single_integrator and hold > 0 else 0.0,
        problem=problem.to_dict(), objective_predicted=J,
        provenance=provenance(method="clock", cells=list(grid.shape), steps=K, hold=hold),
        info=info)
    return ClockResult("optimal", J, controller, seconds, report, notes)


def _mixture(J: float, out_hi: float, below: tuple[float, Any], allowed: float,
             d: np.ndarray, live: np.ndarray) -> dict[str, float]:
    """The LP optimum at a jump of the outside mass: the share p of the policy ``below``
    (``(outside, sweep)``, infeasible alone) mixed with the feasible one (objective J,
    outside ``out_hi``) so that exactly ``allowed`` is outside, and the mixture's objective
    (each robot would draw its policy at the start; reported, not a controller)."""
    out_lo, low = below
    p = float(np.clip((allowed - out_hi) / (out_lo - out_hi), 0.0, 1.0)) if out_lo > out_hi \
        else 0.0
    J_lo = float(d @ (low.V0 + low.O0 + low.P0)[live])
    return {"objective_mixture": (1 - p) * J + p * J_lo, "mixture_share": p}


def _deadline_cost(problem: Any, operators: Any, grid: Any, hold: float, J: float
                   ) -> dict[str, Any]:
    """The same problem without the deadline, by the stationary chain program on the same
    grid when it applies (one weight rate, fixed sets): its value and the deadline's cost."""
    spec = problem.to_dict()
    spec.pop("stabilization", None)
    try:
        free = synthesize_chain(problem.from_dict(spec), operators, cells=list(grid.shape),
                                hold=hold).objective_predicted
    except DensnavError as exc:
        return {"objective_without_deadline": None, "deadline_cost_note": str(exc)}
    return {"objective_without_deadline": free,
            "deadline_cost_relative": (free - J) / abs(free) if free else None}


def _action_controls(chain: ControlledChain) -> Any:
    """``controls(cells, actions) -> (E, m)``: the atoms of joint actions in cells."""
    def controls(cells: np.ndarray, actions: np.ndarray) -> np.ndarray:
        atoms = chain.action_atoms(np.asarray(actions, dtype=np.int64))
        return np.stack([inp.atoms[cells, k] for inp, k in zip(chain.rates.inputs, atoms,
                                                                strict=True)], axis=1)
    return controls
