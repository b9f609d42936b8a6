"""One-period lookahead on the chain's value function: the sampled-data end of a chain policy.

The chain's policy is a continuous-time feedback. Held for a control period ``dt`` it jumps:
over a parking cell narrower than ``u_max dt`` (the state chatters around it), past a turn
into a gap narrower than ``u_max dt`` (the state oscillates along a wall). Where that can
happen, the controller holds instead the control whose end point after one period is best for
the chain's value function V:

    u(x) = argmax_{u in C} V(x + (f_0 + F u) dt)    over candidates whose sweep is clear,

with V read multilinearly (blocked cells below every viable value, lower the deeper they
lie) and the model's fields at the cell centre. The candidates C are a tensor grid of
:data:`LEVELS` values per input, the chain's own control, and the least-squares controls that
land on the best parking cells within reach. A candidate is clear when points along its chord,
spaced at most half a cell, avoid blocked cells and the box's outside (a hard set is wrapped
in a layer of blocked cells at least one cell thick, so the chord cannot cross it unseen).

It runs on the *lookahead zone* only: cells within one period's travel of a hard set or of a
parking cell. Elsewhere the chain's control is already right for the held loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_cdt, maximum_filter

from synthesis.actuation import saturate
from synthesis.chain.grid import CellGrid

#: candidate control values per input (a tensor grid over the box)
LEVELS = 9
#: at most this many parking cells (the best by value) give landing candidates
MAX_LANDING = 64


@dataclass
class Lookahead:
    """See the module docstring.

    Attributes
    ----------
    grid
        The cells.
    values
        (N,) V with blocked cells filled (see :func:`synthesis.chain.iteration.filled_values`).
    blocked
        (N,) cells a chord must not cross.
    zone
        (N,) cells where the lookahead replaces the chain's control.
    fields
        (N, m + 1, n) f_0..f_m at the cell centres (zero outside the zone).
    parking
        (P, n) centres of the best parking cells.
    hold
        The control period dt (> 0).
    """

    grid: CellGrid
    values: np.ndarray
    blocked: np.ndarray
    zone: np.ndarray
    fields: np.ndarray
    parking: np.ndarray
    hold: float

    def __post_init__(self) -> None:
        self._clearance = blocked_clearance(self.grid, self.blocked)
        self._summit = summit(self.grid, self.values, self.parking)
        # least-squares inverse of each zone cell's input matrix F (m, n): (F F^T)^+ F
        F = self.fields[:, 1:, :]
        self._pinv = np.zeros_like(F)
        zone = np.flatnonzero(self.zone)
        if zone.size:
            Fz = F[zone]
            self._pinv[zone] = np.linalg.pinv(Fz @ Fz.transpose(0, 2, 1)) @ Fz

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"lookahead_values": self.values, "lookahead_blocked": self.blocked.astype(np.uint8),
                "lookahead_zone": self.zone.astype(np.uint8), "lookahead_fields": self.fields,
                "lookahead_parking": self.parking}

    @classmethod
    def from_arrays(cls, grid: CellGrid, arrays: dict[str, np.ndarray], hold: float
                    ) -> Lookahead | None:
        if "lookahead_values" not in arrays:
            return None
        return cls(grid, arrays["lookahead_values"], arrays["lookahead_blocked"].astype(bool),
                   arrays["lookahead_zone"].astype(bool), arrays["lookahead_fields"],
                   arrays["lookahead_parking"], float(hold))

    def _landing(self, X: np.ndarray, F0: np.ndarray, cell: np.ndarray,
                 targets: np.ndarray | None = None) -> np.ndarray:
        """(R, P, m) least-squares controls landing on each of ``targets`` (P, n; default the
        parking cells) from each row (in ``cell``)."""
        targets = self.parking if targets is None else targets
        pinv = self._pinv[cell]  # (R, m, n)
        rhs = (targets[None] - X[:, None, :]) / self.hold - F0[:, None, :]  # (R, P, n)
        return rhs @ pinv.transpose(0, 2, 1)

    def controls(self, X: np.ndarray, U_chain: np.ndarray, u_max: np.ndarray) -> np.ndarray:
        """The lookahead controls (R, m) for the rows of X (all in the zone).

        Where the parking cell of largest V also holds the supremum of V over the box (the
        usual case: the best place to rest is the best place), a row that can land on it
        within u_max along a clear chord has found the argmax without the search."""
        out = np.empty((X.shape[0], u_max.size))
        todo = np.arange(X.shape[0])
        if self._summit is not None:
            cell = self.grid.cell_of(X)
            F0, F = self.fields[cell, 0, :], self.fields[cell, 1:, :]
            u = self._landing(X, F0, cell, self._summit[None, :])[:, 0, :]  # (R, m)
            D = (F0 + np.einsum("rm,rmn->rn", u, F)) * self.hold
            lands = np.all(np.abs(X + D - self._summit) <= 1e-9 * self.grid.h, axis=1)
            ok = lands & np.all(np.abs(u) <= u_max, axis=1) & self._clear(X, D[:, None, :])[:, 0]
            out[ok] = u[ok]
            todo = np.flatnonzero(~ok)
        if todo.size:
            out[todo] = self._search(X[todo], U_chain[todo], u_max)
        return out

    def _search(self, X: np.ndarray, U_chain: np.ndarray, u_max: np.ndarray) -> np.ndarray:
        """The argmax over the candidate controls (see the module docstring)."""
        R, n = X.shape
        m = u_max.size
        cell = self.grid.cell_of(X)
        F0, F = self.fields[cell, 0, :], self.fields[cell, 1:, :]  # (R, n), (R, m, n)
        axes = [np.linspace(-u, u, LEVELS) for u in u_max]
        grid_u = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, m)
        cand = np.concatenate([np.broadcast_to(grid_u, (R, *grid_u.shape)), U_chain[:, None, :],
                               saturate(self._landing(X, F0, cell), u_max)], axis=1)
        D = (F0[:, None, :] + cand @ F) * self.hold  # (R, C, n)
        end = X[:, None, :] + D
        clear = self._clear(X, D)
        V = self.grid.interpolate(self.values, np.clip(end, self.grid.lo,
                                                      self.grid.hi).reshape(-1, n))
        score = np.where(clear, V.reshape(R, -1), -np.inf)
        best = np.argmax(score, axis=1)
        out = cand[np.arange(R), best]
        stuck = ~np.isfinite(score[np.arange(R), best])
        out[stuck] = U_chain[stuck]
        return out

    def _clear(self, X: np.ndarray, D: np.ndarray) -> np.ndarray:
        """(R, C): the chord from X along D avoids blocked cells and the outside.

        The box is convex, so a chord from an inside point stays inside iff its end does; a
        row whose chords all end fewer cells away (per axis) than its cell's clearance to the
        nearest blocked cell cannot meet one, and only its ends are checked (rows outside the
        box take the full check)."""
        lo, hi = self.grid.lo, self.grid.hi
        ok = _inside(X[:, None, :] + D, lo, hi)
        reach = np.max(np.ceil(np.max(np.abs(D), axis=1) / self.grid.h), axis=1) + 1  # (R,)
        near = np.flatnonzero((reach >= self._clearance[self.grid.cell_of(X)])
                              | ~_inside(X, lo, hi))
        if near.size == 0:
            return ok
        Xn, Dn = X[near], D[near]
        steps = int(np.ceil(np.max(np.abs(Dn) / (0.5 * self.grid.h), initial=0.0))) + 1
        for s in np.linspace(0.0, 1.0, steps + 1)[1:]:
            P = Xn[:, None, :] + s * Dn
            cells = self.grid.cell_of(P.reshape(-1, X.shape[1])).reshape(Dn.shape[:2])
            ok[near] &= _inside(P, lo, hi) & ~self.blocked[cells]
        return ok


def _inside(P: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``all(lo <= P <= hi)`` over the last axis (one comparison per axis: faster than a
    reduction over a short axis)."""
    ok = (P[..., 0] >= lo[0]) & (P[..., 0] <= hi[0])
    for d in range(1, P.shape[-1]):
        ok &= (P[..., d] >= lo[d]) & (P[..., d] <= hi[d])
    return ok


def summit(grid: CellGrid, values: np.ndarray, parking: np.ndarray) -> np.ndarray | None:
    """The centre of the parking cell of largest V if V's supremum over the box is attained
    there, else None. The multilinear interpolant (extrapolated in the outer half cells) is
    multilinear on each piece, so its supremum is its largest value on the nodes: the cell
    centres and the box's faces between them."""
    if parking.size == 0:
        return None
    ext = [np.concatenate([[lo], c, [hi]]) for lo, c, hi
           in zip(grid.box.lo_array, grid.axes(), grid.box.hi_array, strict=True)]
    nodes = np.stack(np.meshgrid(*ext, indexing="ij"), axis=-1).reshape(-1, grid.n_dims)
    sup = max(float(np.max(grid.interpolate(values, part)))
              for part in np.array_split(nodes, max(1, nodes.shape[0] // 65536)))
    at = grid.interpolate(values, parking)
    k = int(np.argmax(at))
    return parking[k].copy() if at[k] >= sup else None


def blocked_clearance(grid: CellGrid, blocked: np.ndarray) -> np.ndarray:
    """(N,) chessboard distance, in cells, from each cell to the nearest blocked cell (inf
    where there is none; 0 on blocked cells)."""
    if not np.any(blocked):
        return np.full(grid.n_cells, np.inf)
    free = ~np.asarray(blocked, dtype=bool).reshape(grid.shape)
    return distance_transform_cdt(free, metric="chessboard").ravel().astype(float)


def lookahead_zone(grid: CellGrid, targets: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """(N,) cells whose box grown by ``reach`` (n,) contains a cell of ``targets`` (N,) bool
    (a box dilation of the target mask by ``ceil(reach / h)`` cells per axis)."""
    k = np.ceil(np.asarray(reach) / grid.h).astype(int)
    size = tuple(int(2 * kk + 1) for kk in k)
    return maximum_filter(targets.reshape(grid.shape).astype(np.uint8), size=size,
                          mode="constant").ravel().astype(bool)
