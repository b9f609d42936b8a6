"""A navigation problem on a cell grid: the controlled chain the occupancy program runs on.

* reward ``b_i``: the average over cell i of ``sum_k a_k b_k(x)``, the objective's bases times
  their weights' amplitudes (every term must have a weight ``a_k exp(-lambda t)`` with one
  common rate ``lambda``: the discount);
* initial mass ``d_i = int_{cell i} delta_0`` (Gauss rule per cell);
* hard unsafe sets (``gamma = 0``): every cell that touches one is blocked;
* probabilistic sets: one occupation row ``sum_i frac_i rho_i <= gamma``, ``frac_i`` the
  fraction of cell i inside the set (exact for cells fully inside, sub-cell midpoints on cells
  the boundary crosses).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from synthesis.chain.braking import brakes_for, braking_cells, hard_regions
from synthesis.chain.chain import ControlledChain, OccupationConstraint
from synthesis.chain.grid import CellGrid
from synthesis.chain.rates import upwind_rates

#: Gauss points per axis for the cell averages of delta_0 and of the reward, by dimension
CELL_NODES = {1: 6, 2: 4, 3: 3}
CELL_NODES_HIGH_DIM = 2
#: midpoints per axis on a boundary cell for the volume fraction inside a probabilistic set
FRACTION_POINTS = {1: 64, 2: 16, 3: 8}
FRACTION_POINTS_HIGH_DIM = 4
#: period of the braking law when the controller is continuous (hold = 0)
BRAKE_PERIOD = 0.01


def one_discount(problem: Any) -> bool:
    """Whether the objective's weights are all ``a exp(-lambda t)`` with one rate lambda (what
    the stationary chain program takes; :func:`discount_and_reward` names what is not)."""
    weights = [t.weight for t in problem.terms]
    if any(not getattr(w, "stationary", True) or w.order != 1 for w in weights):
        return False
    rates = [-float(w.F[0, 0]) for w in weights]
    return all(abs(r - rates[0]) <= 1e-12 * max(abs(rates[0]), 1.0) for r in rates)


def discount_and_reward(problem: Any) -> tuple[float, Any]:
    """The common rate lambda of the objective's weights and ``b(X) = sum_k a_k b_k(X)``.

    Raises when a weight is not ``a exp(-lambda t)`` or two terms have different rates (the
    stationary chain has one discount; time-varying weights need the clock program)."""
    rates, amps = [], []
    for k, term in enumerate(problem.terms):
        w = term.weight
        if not getattr(w, "stationary", True):
            raise DensnavError(
                f"{problem.source}: objective[{k}] has a {w.spec.get('kind')} weight; only the "
                "clock program takes weights given in time (use method 'clock')")
        if w.order != 1:
            raise DensnavError(
                f"{problem.source}: objective[{k}] has a weight of order K = {w.order}; the "
                "stationary chain program needs weights a exp(-lambda t) (use method 'paper' "
                "for Proposition 1's relaxation)")
        rates.append(-float(w.F[0, 0]))
        amps.append(float(w.e[0] * w.s0[0]))
    lam = rates[0]
    if any(abs(r - lam) > 1e-12 * max(abs(lam), 1.0) for r in rates):
        raise DensnavError(f"{problem.source}: the objective's weights decay at different rates "
                           f"{sorted(set(rates))}; the stationary chain program needs one rate")
    if not lam > 0:
        raise DensnavError(f"{problem.source}: the objective's weights must decay (rate {lam:g})")
    terms = list(problem.terms)

    def reward(X: np.ndarray) -> np.ndarray:
        return sum(a * t.basis(X) for a, t in zip(amps, terms, strict=True))

    return lam, reward


def cell_nodes(n: int) -> int:
    return CELL_NODES.get(n, CELL_NODES_HIGH_DIM)


def cell_boxes(grid: CellGrid, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = grid.centres(cells)
    return c - 0.5 * grid.h, c + 0.5 * grid.h


def touching_cells(region: Any, grid: CellGrid, margin: np.ndarray | None = None
                   ) -> np.ndarray:
    """(N,) bool: the closed cell, grown by ``margin`` (n,) per axis, meets the region."""
    grow = np.zeros(grid.n_dims) if margin is None else np.asarray(margin, dtype=float)
    out = np.zeros(grid.n_cells, dtype=bool)
    for cells in grid.chunks(4):
        lo, hi = cell_boxes(grid, cells)
        out[cells] = region.intersects_boxes(lo - grow, hi + grow)
    return out


def speed_bounds(fields: Any, grid: CellGrid, u_max: np.ndarray) -> np.ndarray:
    """(n,) bound of |x'_d| over the cell centres and the control box:
    ``max_x |f_0d(x)| + sum_j |f_jd(x)| u_max_j``."""
    out = np.zeros(grid.n_dims)
    for cells in grid.chunks(1):
        F = np.asarray(fields(grid.centres(cells)), dtype=float)
        speed = np.abs(F[:, 0, :]) + np.einsum("njd,j->nd", np.abs(F[:, 1:, :]), u_max)
        out = np.maximum(out, speed.max(axis=0))
    return out


def region_fractions(region: Any, grid: CellGrid, touching: np.ndarray) -> np.ndarray:
    """(N,) fraction of each cell inside the region (see the module docstring)."""
    n = grid.n_dims
    frac = np.zeros(grid.n_cells)
    cand = np.flatnonzero(touching)
    k = FRACTION_POINTS.get(n, FRACTION_POINTS_HIGH_DIM)
    mids = (np.stack(np.meshgrid(*([(np.arange(k) + 0.5) / k - 0.5] * n), indexing="ij"),
                     axis=-1).reshape(-1, n))
    for start in range(0, cand.size, max(1, (1 << 18) // mids.shape[0])):
        cells = cand[start:start + max(1, (1 << 18) // mids.shape[0])]
        P = grid.centres(cells)[:, None, :] + mids[None] * grid.h
        inside = np.asarray(region.contains(P.reshape(-1, n))).reshape(cells.size, -1)
        frac[cells] = inside.mean(axis=1)
    return frac


def hold_zone(regions: list[Any], grid: CellGrid, margin: np.ndarray) -> np.ndarray:
    """(N,) cells that one held control may carry into a hard set: the cell grown by
    ``margin`` (the per-axis travel bound of one control period) meets one."""
    zone = np.zeros(grid.n_cells, dtype=bool)
    for region in regions:
        zone |= touching_cells(region, grid, margin)
    return zone


def _action_velocities(fields: Any, grid: CellGrid, rates: Any, cells: np.ndarray
                       ) -> np.ndarray:
    """(C, A, n) velocity at the centres of ``cells`` under every joint action."""
    atoms = [inp.atoms[cells] for inp in rates.inputs]  # (C, K_j) each
    F = np.asarray(fields(grid.centres(cells)), dtype=float)  # (C, m+1, n)
    idx = np.stack(np.meshgrid(*[np.arange(a.shape[1]) for a in atoms], indexing="ij"),
                   axis=-1).reshape(-1, len(atoms))  # (A, m) atom indices
    u = np.stack([a[:, idx[:, j]] for j, a in enumerate(atoms)], axis=-1)  # (C, A, m)
    return F[:, None, 0, :] + np.einsum("cjd,caj->cad", F[:, 1:, :], u)


def hold_action_mask(regions: list[Any], fields: Any, grid: CellGrid, rates: Any,
                     hold: float, cells: np.ndarray) -> np.ndarray:
    """(len(cells), A): the joint actions whose sweep over one held period, from anywhere in
    the cell, misses every hard set. The sweep moves the cell by ``s * v * hold``,
    ``s in [0, 1]``, with v the velocity at the cell centre under the action; it is covered by
    the bounding boxes of the cell's translates over consecutive pieces of ``[0, 1]``."""
    n = grid.n_dims
    D = _action_velocities(fields, grid, rates, cells) * hold  # (C, A, n) travel in one period
    steps = int(np.ceil(np.max(np.abs(D) / grid.h, initial=0.0))) + 1
    lo0, hi0 = cell_boxes(grid, cells)
    ok = np.ones(D.shape[:2], dtype=bool)
    s = np.linspace(0.0, 1.0, steps + 1)
    for a, b in zip(s[:-1], s[1:], strict=True):
        lo = (lo0[:, None, :] + np.minimum(a * D, b * D)).reshape(-1, n)
        hi = (hi0[:, None, :] + np.maximum(a * D, b * D)).reshape(-1, n)
        for region in regions:
            ok &= ~np.asarray(region.intersects_boxes(lo, hi)).reshape(ok.shape)
    return ok


def hold_fractions(region: Any, fields: Any, grid: CellGrid, rates: Any, hold: float,
                   cells: np.ndarray) -> np.ndarray:
    """(len(cells), A): the fraction of one held period during which action a's sweep of the
    cell touches the region (translates of the cell at midpoints in time)."""
    n = grid.n_dims
    D = _action_velocities(fields, grid, rates, cells) * hold
    steps = int(np.ceil(np.max(np.abs(D) / grid.h, initial=0.0))) + 1
    lo0, hi0 = cell_boxes(grid, cells)
    frac = np.zeros(D.shape[:2])
    for s in (np.arange(steps) + 0.5) / steps:
        lo = (lo0[:, None, :] + s * D).reshape(-1, n)
        hi = (hi0[:, None, :] + s * D).reshape(-1, n)
        frac += np.asarray(region.intersects_boxes(lo, hi)).reshape(frac.shape)
    return frac / steps


def build_chain(problem: Any, fields: Any, grid: CellGrid, *, n_inputs: int,
                face_nodes: int = 2, hold: float = 0.0,
                braking: np.ndarray | None = None) -> ControlledChain:
    """The controlled chain of ``problem`` on ``grid`` for the vector fields ``fields``.

    ``hold`` > 0 is the control period of a sampled-data controller: hard sets are then grown
    by the distance the state can travel in one period (:func:`speed_bounds` x hold, per axis),
    so that no held control reaches them from an admissible cell. ``braking`` (N,) gives the
    cells the brakes cannot stop before a hard set instead of testing them on ``fields``
    (another chain's, e.g. the nominal fit's for a bootstrap replicate); it is used only where
    the system has brakes."""
    lam, reward = discount_and_reward(problem)
    for region in problem.unsafe:
        if getattr(region, "moving", False):
            raise DensnavError(f"{problem.source}: unsafe set {region.name!r} moves; the "
                               "stationary chain program needs fixed sets (use method 'clock')")
    u_max = problem.u_max_vector(n_inputs)
    rates = upwind_rates(fields, grid, u_max, n_inputs=n_inputs, face_nodes=face_nodes)
    nodes = cell_nodes(grid.n_dims)
    b = grid.cell_average(reward, nodes)
    d = problem.initial.cell_masses(grid, nodes)
    blocked = np.zeros(grid.n_cells, dtype=bool)
    constraints = []
    hard = hard_regions(problem.unsafe)
    A = int(np.prod([inp.n_atoms for inp in rates.inputs]))
    margin = hold * speed_bounds(fields, grid, u_max) if hold > 0 else None
    blocked_by = []
    for region in problem.unsafe:
        if float(region.gamma) == 0.0:
            cells = touching_cells(region, grid)
            blocked |= cells
            blocked_by.append((str(region.name), cells))
            continue
        W = np.repeat(touching_cells(region, grid).astype(float)[:, None], A, axis=1)
        if margin is not None:
            near = np.flatnonzero(touching_cells(region, grid, margin))
            W[near] = hold_fractions(region, fields, grid, rates, hold, near)
        constraints.append(OccupationConstraint(str(region.name), W, float(region.gamma)))
    notes = []
    if rates.split_faces:
        notes.append(f"{rates.split_faces} cell faces split where a field changes sign")
    mask, zone = None, np.zeros(grid.n_cells, dtype=bool)
    if margin is not None and hard:
        zone = hold_zone(hard, grid, margin) & ~blocked
        cells = np.flatnonzero(zone)
        mask = np.ones((grid.n_cells, A), dtype=bool)
        mask[cells] = hold_action_mask(hard, fields, grid, rates, hold, cells)
    # the braking law of a robot with inertia (None where every axis has an input): the
    # viability test below with hard sets, the closed-loop filter's brakes in any case
    brakes = brakes_for(rates.principal, grid, problem.equilibrium, u_max,
                        hold if hold > 0 else BRAKE_PERIOD)
    if brakes is None or not hard:
        braking = None
    elif braking is None:
        braking = braking_cells(hard, fields, grid, brakes, blocked)
    else:
        braking = np.asarray(braking, dtype=bool).reshape(grid.n_cells)
    chain = ControlledChain(rates, lam, b, d, blocked, constraints, notes, mask, zone, blocked_by,
                            braking, brakes)
    if braking is not None:
        chain.notes.append(f"{int(braking.sum())} cells cannot brake before a hard set; "
                           f"{int(np.count_nonzero(chain.braked_rate))} viable cells reflect "
                           "drift at their edge")
    if chain.reflected_faces:
        chain.notes.append(f"{chain.reflected_faces} drift rates through the box faces reflected "
                           "(no input moves those axes)")
    return chain
