"""The braking filter: the closed-loop end of braking viability (:mod:`synthesis.chain.braking`).

Each control period the held control (the chain's, or the lookahead's) is simulated over one
period on the model, its fields read multilinearly from the cell centres; it is kept if its
sub-step points miss the hard sets (grown by half the longest chord between them) and it ends
in an admissible cell, or braking from its end point itself misses them. Otherwise the
controller holds the safe control of a grid over the box (or the brakes) whose end point is
best for the chain's value function V. Braking from a point keeps the robot on its own braking
trajectory, so a robot starting in an admissible cell never enters a hard set, between samples
included, as far as the model is the robot. The filter also moves robots the lookahead holds at
rest below V's peak (the stall rule, :meth:`BrakingFilter.filter`), and it runs for every robot
with inertia in a sampled loop, hard sets or not.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.ndimage import maximum_filter, minimum_filter

from synthesis.chain.braking import (
    SUBSTEPS,
    Brakes,
    FieldsFn,
    braking_hits,
    hard_regions,
    held_path,
)
from synthesis.chain.grid import CellGrid
from synthesis.problem import NavigationProblem

#: candidate control values per input of the filter's fallback search
LEVELS = 9
#: candidate values per input when a resting robot is held at rest (the 8 directions)
STALL_LEVELS = 3
#: a control within this fraction of u_max of the brakes' holds a resting robot at rest
STALL_U = 1.0 / 16
#: stalled states whose search result the filter remembers
STALL_MEMO = 1 << 16


@dataclass
class BrakingFilter:
    """The closed-loop safety filter (see the module docstring).

    Attributes
    ----------
    grid
        The cells.
    brakes
        The braking law.
    fields
        (N, m + 1, n) the model's fields at the cell centres (read multilinearly).
    admissible
        (N,) the chain's viable cells (where braking is safe from the whole cell).
    hard
        (N,) the cells touching a hard set.
    values
        (N,) the chain's value function, filled on blocked cells (scores the fallbacks).
    regions
        The hard sets.
    """

    grid: CellGrid
    brakes: Brakes
    fields: np.ndarray
    admissible: np.ndarray
    hard: np.ndarray
    values: np.ndarray
    regions: list[Any]
    free: np.ndarray = field(init=False, repr=False)
    _stall_memo: dict[bytes, np.ndarray] = field(init=False, repr=False, default_factory=dict)

    def __post_init__(self) -> None:
        self.free = free_cells(self.grid, self.fields, self.admissible, self.brakes)

    def field_at(self, X: np.ndarray) -> np.ndarray:
        """(R, m + 1, n) the fields at the rows of X, multilinear between the centres."""
        flat = self.fields.reshape(self.fields.shape[0], -1)
        return self.grid.interpolate(flat, X).reshape(X.shape[0], *self.fields.shape[1:])

    def safe(self, X: np.ndarray, U: np.ndarray, exact: bool = True) -> np.ndarray:
        """(R,) whether holding U (R, m) from X (R, n) for one period is safe: every sub-step
        point lies farther from each hard set than half the row's longest chord between them
        (so the segments miss the sets), and the end is in an admissible cell or (``exact``)
        braking from the end point itself misses them. Each row is decided on its own path
        alone, whatever else is in the batch."""
        ok = self.free[self.grid.cell_of(X)]
        rest = np.flatnonzero(~ok)
        if rest.size:
            ok[rest] = self._held(X[rest], U[rest], exact)[0]
        return ok

    def _held(self, X: np.ndarray, U: np.ndarray, exact: bool) -> tuple[np.ndarray, np.ndarray]:
        """(:meth:`safe`'s answer (R,) by the held path, the end points (R, n) of the held
        period)."""
        path = held_path(self.field_at, X, U, self.brakes.period)
        chord = np.max([np.linalg.norm(b - a, axis=1)
                        for a, b in zip(path[:-1], path[1:], strict=True)], axis=0)
        ok = np.ones(X.shape[0], dtype=bool)
        for P in path:
            for region in self.regions:
                ok &= np.asarray(region.distance(P)[0]) > 0.5 * chord
        end = path[-1]
        ok &= _inside(end, self.grid.lo, self.grid.hi)
        adm = ok & self.admissible[self.grid.cell_of(end)]
        check = np.flatnonzero(ok & ~adm) if exact else np.zeros(0, dtype=np.int64)
        if check.size:
            adm[check] = ~braking_hits(self.regions, self.field_at, self.brakes, end[check])
        return adm, end

    def filter(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """(R, m): U where holding it one period is safe (:meth:`safe`) and it does not hold a
        resting robot at rest; elsewhere :meth:`search`'s control.

        A resting robot held at rest by the lookahead has found every one-period end point
        lower in V: from rest the positions move by ``u dt^2 / 2`` in a period, below what the
        multilinear V resolves, while the velocity change is read against the neighbouring
        velocity cells. Scored after one more period of braking (:meth:`search` with
        ``settle``), a move is compared with staying at rest where it ends; the robot moves
        only if that is better. A robot resting where V peaks (no rise within a tenth of a
        cell) is not stalled, wherever it is; resting elsewhere in a cell the chain's policy
        rests in, it is (the chain rests anywhere in the cell, the held loop can creep to the
        peak: on ``force-example2`` the robot's own fields' controller, whose target cell the
        chain rests in exactly, achieved 2.0212 with such cells exempt and 2.0270 without)."""
        ok = self.safe(X, U)
        # the brakes are needed where the robot rests or U is unsafe
        need = ~ok | self.brakes.at_rest(X)
        brake = np.zeros_like(U)
        brake[need] = self.brakes.control(X[need], self.field_at(X[need]))
        stall = ok & need & np.all(np.abs(U - brake) <= STALL_U * self.brakes.u_max, axis=1)
        stall[stall] = self._uphill(X[stall])
        out = U.copy()
        unsafe, stalled = np.flatnonzero(~ok), np.flatnonzero(stall)
        if unsafe.size:
            out[unsafe] = self.search(X[unsafe], brake[unsafe], False, LEVELS)
        if stalled.size:
            out[stalled] = self._stall_controls(X[stalled], brake[stalled])
        return out

    def _stall_controls(self, X: np.ndarray, brake: np.ndarray) -> np.ndarray:
        """:meth:`search` with ``settle`` for stalled robots, remembered per state: a robot the
        search keeps at rest is at the very same state next period (95 % of the searches on
        ``force-example2`` repeat one done before), and the answer is a function of the state
        alone (``brake`` is the brakes' control there). At most :data:`STALL_MEMO` states are
        kept; the memory is emptied when full (0: no memory)."""
        if STALL_MEMO <= 0:
            return self.search(X, brake, True, STALL_LEVELS)
        keys = [x.tobytes() for x in np.ascontiguousarray(X, dtype=float)]
        out = np.empty_like(brake)
        todo = []
        for i, k in enumerate(keys):
            known = self._stall_memo.get(k)
            if known is None:
                todo.append(i)
            else:
                out[i] = known
        if todo:
            out[todo] = self.search(X[todo], brake[todo], True, STALL_LEVELS)
            if len(self._stall_memo) + len(todo) > STALL_MEMO:
                self._stall_memo.clear()
            for i in todo:
                self._stall_memo[keys[i]] = out[i].copy()
        return out

    def search(self, X: np.ndarray, brake: np.ndarray, settle: bool, levels: int = LEVELS
               ) -> np.ndarray:
        """(R, m) the safe control of a ``levels``-per-input grid over the box, or the brakes
        ``brake`` (R, m) (safe wherever the robot is: braking keeps it on its own braking
        trajectory), whose end point after one period is best for V; with ``settle`` the
        better of that end point and the one after a further period of braking."""
        axes = [np.linspace(-u, u, levels) for u in self.brakes.u_max]
        grid_u = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))
        R, C = X.shape[0], grid_u.shape[0] + 1
        cand = np.concatenate([np.broadcast_to(grid_u, (R, C - 1, grid_u.shape[1])),
                               brake[:, None, :]], axis=1).reshape(R * C, -1)
        Xc = np.repeat(X, C, axis=0)
        safe, end = self._held(Xc, cand, exact=False)
        safe = safe.reshape(R, C)
        none = np.flatnonzero(~safe[:, :-1].any(axis=1))
        if none.size:  # no candidate ends in an admissible cell: test their end points
            rows = (none[:, None] * C + np.arange(C - 1)[None]).ravel()
            safe[none, :-1] = self.safe(Xc[rows], cand[rows]).reshape(none.size, C - 1)
        safe[:, -1] = True
        V = self._value(end)
        if settle:
            stop = held_path(self.field_at, end, self.brakes.control(end, self.field_at(end)),
                             self.brakes.period)[-1]
            V = np.maximum(V, self._value(stop))
        score = np.where(safe, V.reshape(R, C), -np.inf)
        score[:, -1] += 1e-9 * np.abs(score[:, -1])  # staying wins ties
        return cand.reshape(R, C, -1)[np.arange(R), np.argmax(score, axis=1)]

    def _uphill(self, X: np.ndarray) -> np.ndarray:
        """(R,) whether V at rest rises in some direction of the axes no input moves (a
        probe of a tenth of a cell in each of the 3^k - 1 directions): a robot resting at a
        maximum of its resting V is parked, not stalled."""
        if X.shape[0] == 0:
            return np.zeros(0, dtype=bool)
        n = X.shape[1]
        free = np.setdiff1d(np.arange(n), self.brakes.axes)
        dirs = np.stack(np.meshgrid(*([[-1.0, 0.0, 1.0]] * free.size), indexing="ij"),
                        axis=-1).reshape(-1, free.size)
        dirs = dirs[np.any(dirs != 0, axis=1)]
        step = np.zeros((dirs.shape[0], n))
        step[:, free] = dirs * 0.1 * self.grid.h[free]
        here = self._value(X)
        probe = self._value((X[:, None, :] + step[None]).reshape(-1, n)).reshape(X.shape[0], -1)
        return np.any(probe > here[:, None] + 1e-9 * np.abs(here[:, None]), axis=1)

    def _value(self, P: np.ndarray) -> np.ndarray:
        return self.grid.interpolate(self.values, np.clip(P, self.grid.lo, self.grid.hi))

    def to_arrays(self) -> dict[str, np.ndarray]:
        b = self.brakes
        return {"brake_fields": self.fields, "brake_admissible": self.admissible.astype(np.uint8),
                "brake_hard": self.hard.astype(np.uint8), "brake_values": self.values,
                "brake_axes": b.axes,
                "brake_rest": b.rest, "brake_u_max": b.u_max, "brake_tol": b.tol,
                "brake_period": np.array([b.period])}

    @classmethod
    def from_arrays(cls, grid: CellGrid, arrays: dict[str, np.ndarray],
                    problem: dict[str, Any] | None) -> BrakingFilter | None:
        """The filter saved by :meth:`to_arrays` (None if there is none); its hard sets are
        rebuilt from the controller's ``problem``."""
        if "brake_fields" not in arrays or problem is None:
            return None
        brakes = Brakes(np.asarray(arrays["brake_axes"], dtype=np.int64),
                        np.asarray(arrays["brake_rest"], dtype=float),
                        np.asarray(arrays["brake_u_max"], dtype=float),
                        float(np.asarray(arrays["brake_period"])[0]),
                        np.asarray(arrays["brake_tol"], dtype=float))
        return cls(grid, brakes, np.asarray(arrays["brake_fields"], dtype=float),
                   np.asarray(arrays["brake_admissible"]).astype(bool),
                   np.asarray(arrays["brake_hard"]).astype(bool),
                   np.asarray(arrays["brake_values"], dtype=float),
                   hard_regions(NavigationProblem.from_dict(problem).unsafe))


def free_cells(grid: CellGrid, fields: np.ndarray, admissible: np.ndarray, brakes: Brakes
               ) -> np.ndarray:
    """(N,) the cells from which any held control is safe for one period without looking.

    Inside the centres' hull the filter's fields are convex combinations of the centres', so
    along axis d no held control moves the robot faster than ``s_d = |f_0| + sum_j |f_j|
    u_max_j`` at the fastest centre it can read (RK4's stage points included): at most
    ``k_d = ceil(s_d dt / h_d)`` cells in a period ``dt``, first with ``s_d`` the maximum over
    the box, then over the centres that bound reaches (a second, local pass). A cell whose
    cells up to ``k_d + 1`` away per axis all lie in the box and are admissible keeps every
    point of the path (stages included) in admissible cells inside the hull, at least the
    smallest cell width from any hard set (the cells touching one are not admissible), and
    ends in an admissible cell: :meth:`BrakingFilter.safe` is then True by its own rule
    whenever that width exceeds half the longest possible sub-step chord. Empty when it
    does not."""
    F = np.asarray(fields, dtype=float)
    speed = np.abs(F[:, 0, :]) + np.einsum("m,cmn->cn", brakes.u_max, np.abs(F[:, 1:, :]))
    top = np.max(speed, axis=0)  # (n,)
    chord = float(np.linalg.norm(top * brakes.period / SUBSTEPS))
    if not np.all(np.isfinite(top)) or float(np.min(grid.h)) <= 0.5 * chord:
        return np.zeros(grid.n_cells, dtype=bool)
    # the centres a path from a cell can read lie within its global reach plus one cell
    span = tuple(2 * (np.ceil(top * brakes.period / grid.h).astype(np.int64) + 1) + 1)
    local = np.stack([maximum_filter(speed[:, d].reshape(grid.shape), size=span,
                                     mode="nearest").ravel() for d in range(grid.n_dims)],
                     axis=1)  # (N, n)
    reach = np.ceil(local * brakes.period / grid.h).astype(np.int64) + 1
    block = np.asarray(admissible, dtype=bool).reshape(grid.shape)
    free = np.zeros(grid.n_cells, dtype=bool)
    kinds, which = np.unique(reach, axis=0, return_inverse=True)
    for k, r in enumerate(kinds):
        cells = np.flatnonzero(which.ravel() == k)
        free[cells] = minimum_filter(block, size=tuple(2 * r + 1), mode="constant",
                                     cval=False).ravel()[cells]
    return free


def braking_filter(grid: CellGrid, brakes: Brakes | None, live: np.ndarray, blocked: np.ndarray,
                   fields: FieldsFn, values: np.ndarray, regions: list[Any]
                   ) -> BrakingFilter | None:
    """The closed-loop filter of a chain with ``brakes`` (None without): the model's fields at
    every cell centre, the chain's viable cells as the admissible ones, ``blocked`` (the cells
    touching a hard set) as the ones a held path must miss, ``values`` (N,) the filled value
    function."""
    if brakes is None:
        return None
    F = np.concatenate([np.asarray(fields(grid.centres(c)), dtype=float)
                        for c in grid.chunks(1)])
    return BrakingFilter(grid, brakes, F, np.asarray(live, dtype=bool),
                         np.asarray(blocked, dtype=bool), np.asarray(values, dtype=float),
                         list(regions))


def _inside(P: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.all((P >= lo) & (P <= hi), axis=1)
