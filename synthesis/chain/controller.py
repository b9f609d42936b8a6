"""The chain program's feedback u(x): a control per cell, read in the continuum by interpolation.

The controller holds the grid, the control of every cell (the mean of its atoms under the
optimal policy: ``u = sum_k y_k u_k / rho`` where the optimal occupancy visits the cell, the
greedy policy of the value function elsewhere, an escape towards admissible cells on blocked
cells), the value function V and the occupancy rho. In the continuum the control is read

* ``"cell"``: piecewise constant, the control of the cell holding x;
* ``"multilinear"``: interpolated multilinearly between the cell centres, except on the cells
  marked ``exact`` (those where one held control could reach a hard set: their admissible
  controls were checked for the cell, not for blends), which read their own control;

and saturated at u_max. A sampled controller (``hold`` > 0, the control period it was
synthesised for) holds, near hard sets and parking cells, the control whose end point after
one period is best for V (:mod:`synthesis.chain.lookahead`); for a robot with inertia, a held
control that would leave the braking-admissible cells is replaced by the brakes, and a robot
held at rest below V's peak is moved (:class:`synthesis.chain.braking_filter.BrakingFilter`).
The artifact kind is ``"chain_controller"``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from densnav_data.artifact import Artifact, write_artifact
from densnav_data.errors import DensnavError
from synthesis.actuation import saturate
from synthesis.chain.braking_filter import BrakingFilter
from synthesis.chain.grid import CellGrid
from synthesis.chain.lookahead import Lookahead
from synthesis.feedback import FeedbackRecord

KIND = "chain_controller"
INTERPOLATIONS = ("cell", "multilinear")


class ChainController(FeedbackRecord):
    """Feedback ``u(x)`` read from per-cell controls (see the module docstring).

    Parameters
    ----------
    grid
        The cells.
    controls
        (N, m) control per cell.
    u_max
        (m,) saturation bound.
    value, occupancy
        (N,) value function and optimal occupancy (NaN on blocked cells).
    interpolation
        ``"cell"`` or ``"multilinear"``.
    problem, objective_predicted, provenance, info
        What the controller was synthesised for and how (recorded in the artifact).
    """

    artifact_kind = KIND

    def __init__(self, grid: CellGrid, controls: np.ndarray, u_max: np.ndarray, *,
                 value: np.ndarray | None = None, occupancy: np.ndarray | None = None,
                 interpolation: str = "multilinear", exact: np.ndarray | None = None,
                 lookahead: Lookahead | None = None, brakes: BrakingFilter | None = None,
                 problem: dict[str, Any] | None = None,
                 objective_predicted: float | None = None,
                 provenance: dict[str, Any] | None = None,
                 info: dict[str, Any] | None = None) -> None:
        self.grid = grid
        U = np.asarray(controls, dtype=float)
        if U.ndim != 2 or U.shape[0] != grid.n_cells:
            raise DensnavError(f"chain controller: controls of shape {U.shape} do not fit a grid "
                               f"of {grid.n_cells} cells")
        if not np.all(np.isfinite(U)):
            raise DensnavError("chain controller: controls hold NaN or Inf")
        self.controls = U
        self._set_record("chain controller", U.shape[1], u_max, problem, objective_predicted,
                         provenance, info)
        if interpolation not in INTERPOLATIONS:
            raise DensnavError(f"chain controller: interpolation must be one of "
                               f"{INTERPOLATIONS}, got {interpolation!r}")
        self.interpolation = interpolation
        N = grid.n_cells
        self.value = np.full(N, np.nan) if value is None else np.asarray(value, dtype=float)
        self.occupancy = (np.full(N, np.nan) if occupancy is None
                          else np.asarray(occupancy, dtype=float))
        self.exact = (np.zeros(N, dtype=bool) if exact is None
                      else np.asarray(exact, dtype=bool).reshape(N))
        self.lookahead = lookahead
        self.brakes = brakes

    @property
    def n_dims(self) -> int:
        return self.grid.n_dims

    def __call__(self, X: np.ndarray, t: float | None = None) -> np.ndarray:
        """u at the rows of X (N, n) -> (N, m); ``t`` is ignored (time-invariant feedback)."""
        X, single = self._states(X, "chain controller")
        cell = self.grid.cell_of(X)
        U = self.controls[cell]
        if self.interpolation == "multilinear":
            blend = ~self.exact[cell]
            lo, hi = self.grid.lo, self.grid.hi
            U[blend] = self.grid.interpolate(self.controls, np.clip(X[blend], lo, hi))
        if self.lookahead is not None:
            rows = np.flatnonzero(self.lookahead.zone[cell])
            if rows.size:
                U[rows] = self.lookahead.controls(X[rows], saturate(U[rows], self.u_max_vector),
                                                  self.u_max_vector)
        U = saturate(U, self.u_max_vector)
        if self.brakes is not None:
            U = self.brakes.filter(X, U)
        return U[0] if single else U

    def with_interpolation(self, interpolation: str) -> ChainController:
        """The same controller read with another interpolation."""
        return ChainController(self.grid, self.controls, self.u_max_vector, value=self.value,
                               occupancy=self.occupancy, interpolation=interpolation,
                               exact=self.exact, lookahead=self.lookahead,
                               brakes=self.brakes, problem=self.problem,
                               objective_predicted=self.objective_predicted,
                               provenance=self.provenance, info=self.info)

    # ------------------------------------------------------------------ artifact
    def save(self, path: str | os.PathLike, overwrite: bool = True) -> Path:
        """Write the controller artifact (kind ``"chain_controller"``)."""
        header = {
            "grid": self.grid.to_dict(),
            "interpolation": self.interpolation,
            "hold": None if self.lookahead is None else self.lookahead.hold,
        } | self._record_header()
        arrays = {"controls": self.controls, "value": self.value, "occupancy": self.occupancy,
                  "exact": self.exact.astype(np.uint8)}
        if self.lookahead is not None:
            arrays |= self.lookahead.to_arrays()
        if self.brakes is not None:
            arrays |= self.brakes.to_arrays()
        return write_artifact(path, KIND, header, arrays, overwrite=overwrite)


    @classmethod
    def from_artifact(cls, art: Artifact) -> ChainController:
        """The controller held by an artifact of kind ``"chain_controller"``."""
        h = art.header
        try:
            grid = CellGrid.from_dict(h["grid"])
            return cls(grid, art.array("controls"), np.asarray(h["u_max"], dtype=float),
                       value=art.array("value"), occupancy=art.array("occupancy"),
                       interpolation=str(h["interpolation"]), exact=art.array("exact"),
                       lookahead=Lookahead.from_arrays(grid, art.arrays, h.get("hold") or 0.0),
                       brakes=BrakingFilter.from_arrays(grid, art.arrays, h.get("problem")),
                       problem=h.get("problem"),
                       objective_predicted=h.get("objective_predicted"),
                       provenance=h.get("provenance"), info=h.get("info"))
        except (KeyError, TypeError, ValueError) as exc:
            raise DensnavError(f"{art.path}: chain controller header is invalid ({exc})") from exc

    def __repr__(self) -> str:
        return (f"ChainController({'x'.join(map(str, self.grid.shape))} cells, "
                f"m={self.n_inputs}, {self.interpolation}, J_pred={self.objective_predicted})")
