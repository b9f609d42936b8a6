"""Landing in the parking cells: the sampled-data end of a chain policy.

The optimal chain policy parks the state in *stationary* cells (every out-rate zero, usually
where the objective peaks) and moves at full speed towards them. Held for a control period
``dt``, a full-speed control jumps over a parking cell narrower than ``u_max dt`` and the
state chatters around it. The landing rule replaces the chain's control, on cells from which a
parking cell can be reached within one period, by the held control that lands on the best
reachable parking cell: for ``x' = f_0 + F u`` held from x, the least-squares solution of
``x + (f_0 + F u) dt = p`` (fields at the parking cell's centre p), kept if it lies in the
control box, its end point falls in p's cell and p's value is at least that of x's cell.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synthesis.chain.grid import CellGrid

#: at most this many parking cells (the best by value) are candidates
MAX_TARGETS = 2048


@dataclass
class Landing:
    """Parking cells and the local model used to land on them.

    Attributes
    ----------
    centres
        (S, n) parking-cell centres.
    values
        (S,) their values V.
    fields
        (S, m + 1, n) f_0..f_m at the centres.
    hold
        The control period dt (> 0).
    """

    centres: np.ndarray
    values: np.ndarray
    fields: np.ndarray
    hold: float

    @classmethod
    def build(cls, grid: CellGrid, parking: np.ndarray, V: np.ndarray, fields, hold: float
              ) -> Landing | None:
        """The landing rule for the ``parking`` cells (indices), None if there are none or
        the controller is not sampled (``hold`` = 0)."""
        if hold <= 0 or parking.size == 0:
            return None
        order = np.argsort(-V[parking], kind="stable")[:MAX_TARGETS]
        cells = parking[order]
        centres = grid.centres(cells)
        return cls(centres, V[cells], np.asarray(fields(centres), dtype=float), float(hold))

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"landing_centres": self.centres, "landing_values": self.values,
                "landing_fields": self.fields}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], hold: float) -> Landing | None:
        if "landing_centres" not in arrays:
            return None
        return cls(arrays["landing_centres"], arrays["landing_values"],
                   arrays["landing_fields"], float(hold))

    def controls(self, X: np.ndarray, V_here: np.ndarray, grid: CellGrid, u_max: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Landing controls (N, m) for the rows of X and which rows land (N,) bool."""
        N, m = X.shape[0], u_max.size
        dt = self.hold
        F0, F = self.fields[:, 0, :], self.fields[:, 1:, :]  # (S, n), (S, m, n)
        # u minimising |x + (f0 + F^T u) dt - p| per (row, target): normal equations per target
        G = np.einsum("smn,skn->smk", F, F)  # (S, m, m)
        Ginv = np.linalg.pinv(G)
        rhs = (self.centres[None] - X[:, None, :]) / dt - F0[None]  # (N, S, n)
        U = np.einsum("smk,skn,psn->psm", Ginv, F, rhs)  # (N, S, m)
        end = X[:, None, :] + (F0[None] + np.einsum("psm,smn->psn", U, F)) * dt
        ok = np.all(np.abs(U) <= u_max * (1 + 1e-9), axis=2)
        ok &= np.all(np.abs(end - self.centres[None]) <= 0.5 * grid.h, axis=2)
        ok &= self.values[None, :] >= V_here[:, None]
        score = np.where(ok, self.values[None, :], -np.inf)
        best = np.argmax(score, axis=1)
        lands = np.isfinite(score[np.arange(N), best])
        out = np.zeros((N, m))
        out[lands] = U[np.flatnonzero(lands), best[lands]]
        return out, lands
