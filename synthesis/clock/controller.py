"""The clock program's feedback u(x, t): per-cell controls that change at recorded times.

The controller holds the grid, every cell's control in the first step (``base``), the policy's
change events (from step ``event_steps[e]`` on, cell ``event_cells[e]`` holds
``event_controls[e]``), the step ``delta`` and the number of steps, and what follows the
program's horizon T: the stationary tail's controls (``tail``), or, with a deadline at T, the
local stabiliser ``u = sat(-gain (x - x_e))`` that keeps the state in the ball. At (x, t) the
control of a cell is its last event at or before step ``floor(t / delta)``; in the continuum the
controls are read multilinearly between the cell centres (cells marked ``exact``, those near a
hard set where one held control could reach it, read their own), and saturated at u_max.

**Landing** (single integrators held for ``hold`` > 0 s): where the cell holding x parks (its
control at t is zero), the controller commands ``(centre - x) / hold``, which puts the held
robot on the cell's centre in one period. Without it the multilinear reading near a parking
cell is a proportional law of gain ``u_max / h``, which a held loop overshoots when
``u_max hold / h > 2``: the robot chatters around the cell with amplitude up to
``u_max hold``. Where the period would end in a parking cell, the control lands on that
cell's centre (clipped to the box). Where one held period would carry the robot across a
switching surface of an axis's control (the control read at the period's end points back:
two cells the chain cycles between, or the two sides of a ridge of V), that component is
shortened so that the robot stops where it reverses (bisection along the period's chord).
The last two rules change the direction of the held control, so they are not applied on the
``exact`` cells near a hard set, whose actions were checked for their own sweeps; elsewhere
no control in the box reaches a hard set within one period.

The artifact kind is ``"clock_chain_controller"``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from densnav_data.artifact import Artifact, write_artifact
from densnav_data.errors import DensnavError
from synthesis.actuation import saturate
from synthesis.chain.grid import CellGrid
from synthesis.feedback import FeedbackRecord

KIND = "clock_chain_controller"
#: bisections locating where a reversing control changes sign along one held period
LANDING_BISECTIONS = 6


class ClockChainController(FeedbackRecord):
    """Feedback ``u(x, t)`` (see the module docstring).

    Parameters
    ----------
    grid
        The cells.
    base
        (N, m) controls in the first step.
    event_steps, event_cells, event_controls
        (E,), (E,), (E, m): the policy's changes.
    delta, n_steps
        Step length and count: the program covers ``[0, delta n_steps]``.
    u_max
        (m,) saturation bound.
    tail
        (N, m) controls after the horizon (None with a deadline).
    deadline
        ``{"time", "radius", "gain", "equilibrium"}`` or None.
    exact
        (N,) cells read piecewise constant.
    landing
        The hold of a single integrator's landing on parking cells (0: none).
    problem, objective_predicted, provenance, info
        What it was synthesised for and how.
    """

    artifact_kind = KIND

    def __init__(self, grid: CellGrid, base: np.ndarray, event_steps: np.ndarray,
                 event_cells: np.ndarray, event_controls: np.ndarray, delta: float,
                 n_steps: int, u_max: np.ndarray, *, tail: np.ndarray | None = None,
                 deadline: dict[str, Any] | None = None, exact: np.ndarray | None = None,
                 landing: float = 0.0, problem: dict[str, Any] | None = None,
                 objective_predicted: float | None = None,
                 provenance: dict[str, Any] | None = None,
                 info: dict[str, Any] | None = None) -> None:
        self.grid = grid
        self.base = np.asarray(base, dtype=float)
        if self.base.ndim != 2 or self.base.shape[0] != grid.n_cells:
            raise DensnavError(f"clock controller: base controls of shape {self.base.shape} do "
                               f"not fit a grid of {grid.n_cells} cells")
        self.n_inputs = self.base.shape[1]
        steps = np.asarray(event_steps, dtype=np.int64)
        cells = np.asarray(event_cells, dtype=np.int64)
        self.delta, self.n_steps = float(delta), int(n_steps)
        keys = cells * (self.n_steps + 1) + steps
        order = np.argsort(keys, kind="stable")
        self.event_steps, self.event_cells = steps[order], cells[order]
        self.event_controls = np.asarray(event_controls, dtype=float).reshape(
            -1, self.n_inputs)[order]
        self._keys = keys[order]
        if deadline is None and tail is None:
            raise DensnavError("clock controller: needs tail controls or a deadline")
        self.tail = None if tail is None else np.asarray(tail, dtype=float)
        self.deadline = None if deadline is None else dict(deadline)
        self._set_record("clock controller", self.n_inputs, u_max, problem,
                         objective_predicted, provenance, info)
        self.exact = (np.zeros(grid.n_cells, dtype=bool) if exact is None
                      else np.asarray(exact, dtype=bool).reshape(grid.n_cells))
        self.landing = float(landing)

    @property
    def n_dims(self) -> int:
        return self.grid.n_dims

    @property
    def horizon(self) -> float:
        return self.delta * self.n_steps

    def cell_controls(self, cells: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(N, m) control of ``cells`` (N,) at times ``t`` (N,) within the horizon."""
        k = np.clip(np.floor(t / self.delta + 1e-9).astype(np.int64), 0, self.n_steps - 1)
        out = self.base[cells].copy()
        if self._keys.size:
            pos = np.searchsorted(self._keys, cells * (self.n_steps + 1) + k, side="right") - 1
            ok = (pos >= 0) & (self.event_cells[np.maximum(pos, 0)] == cells)
            out[ok] = self.event_controls[pos[ok]]
        return out

    def _read(self, X: np.ndarray, t: np.ndarray, table: np.ndarray | None, *,
              land: bool = True) -> np.ndarray:
        """Controls at the rows of X, multilinear between cell centres (``table`` (N, m) if
        given, else the clocked controls at t)."""
        g = self.grid

        def at(cells: np.ndarray, times: np.ndarray) -> np.ndarray:
            return table[cells] if table is not None else self.cell_controls(cells, times)

        own = g.cell_of(X)
        cells, w = g.stencil(X, extrapolate=False)
        corners = at(cells.ravel(), np.repeat(t, cells.shape[1]))
        U = np.einsum("rc,rcm->rm", w, corners.reshape(*cells.shape, -1))
        ex = self.exact[own]
        if ex.any():
            U[ex] = at(own[ex], t[ex])
        if self.landing > 0 and table is None and land:
            U = self._land(X, t, U, own, at)
        return U

    def _land(self, X: np.ndarray, t: np.ndarray, U: np.ndarray, own: np.ndarray,
              at: Any) -> np.ndarray:
        """The landing rules of the module docstring (single integrator held ``landing`` s);
        rows in ``exact`` cells (near a hard set) take only the first."""
        hold, g = self.landing, self.grid
        park = np.all(at(own, t) == 0.0, axis=1)
        U[park] = (g.centres(own[park]) - X[park]) / hold
        rows = np.flatnonzero(~park & ~self.exact[own])
        if not rows.size:
            return U
        # the period ends in a parking cell: land on its centre
        end = g.cell_of(X[rows] + U[rows] * hold)
        lands = np.all(at(end, t[rows]) == 0.0, axis=1)
        r = rows[lands]
        U[r] = np.clip((g.centres(end[lands]) - X[r]) / hold, -self.u_max_vector,
                       self.u_max_vector)
        rows = rows[~lands]
        if not rows.size:
            return U
        # an axis whose control reverses within one period: stop where it changes sign
        ahead = self._read(X[rows] + U[rows] * hold, t[rows], None, land=False)
        flip = U[rows] * ahead < 0.0
        keep = flip.any(axis=1)
        if not keep.any():
            return U
        r, flip = rows[keep], flip[keep]
        lo, hi = np.zeros((r.size, self.n_dims)), np.ones((r.size, self.n_dims))
        sign = np.sign(U[r])
        for _ in range(LANDING_BISECTIONS):
            mid = 0.5 * (lo + hi)
            u_mid = self._read(X[r] + U[r] * hold * mid, t[r], None, land=False)
            same = u_mid * sign >= 0.0
            lo, hi = np.where(same, mid, lo), np.where(same, hi, mid)
        U[r] = U[r] * np.where(flip, lo, 1.0)
        return U

    def __call__(self, X: np.ndarray, t: float | np.ndarray | None = None) -> np.ndarray:
        """u at the rows of X (N, n) at time t (a number or (N,)) -> (N, m)."""
        X, single = self._states(X, "clock controller")
        T = np.broadcast_to(np.asarray(0.0 if t is None else t, dtype=float),
                            (X.shape[0],)).copy()
        U = np.zeros((X.shape[0], self.n_inputs))
        inside = T < self.horizon
        if inside.any():
            U[inside] = self._read(X[inside], T[inside], None)
        after = ~inside
        if after.any():
            if self.deadline is not None:
                e = np.asarray(self.deadline["equilibrium"], dtype=float)
                U[after] = -float(self.deadline["gain"]) * (X[after] - e)[:, :self.n_inputs]
            else:
                U[after] = self._read(X[after], T[after], self.tail)
        U = saturate(U, self.u_max_vector)
        return U[0] if single else U

    # ------------------------------------------------------------------ artifact
    def save(self, path: str | os.PathLike, overwrite: bool = True) -> Path:
        """Write the controller artifact (kind ``"clock_chain_controller"``)."""
        header = {"grid": self.grid.to_dict(), "delta": self.delta, "n_steps": self.n_steps,
                  "deadline": self.deadline, "landing": self.landing} | self._record_header()
        arrays = {"base": self.base, "event_steps": self.event_steps,
                  "event_cells": self.event_cells, "event_controls": self.event_controls,
                  "exact": self.exact.astype(np.uint8)}
        if self.tail is not None:
            arrays["tail"] = self.tail
        return write_artifact(path, KIND, header, arrays, overwrite=overwrite)


    @classmethod
    def from_artifact(cls, art: Artifact) -> ClockChainController:
        """The controller held by an artifact of kind ``"clock_chain_controller"``."""
        h = art.header
        try:
            tail = art.array("tail") if "tail" in art.arrays else None
            return cls(CellGrid.from_dict(h["grid"]), art.array("base"),
                       art.array("event_steps"), art.array("event_cells"),
                       art.array("event_controls"), float(h["delta"]), int(h["n_steps"]),
                       np.asarray(h["u_max"], dtype=float), tail=tail,
                       deadline=h.get("deadline"), exact=art.array("exact"),
                       landing=float(h.get("landing", 0.0)),
                       problem=h.get("problem"), objective_predicted=h.get("objective_predicted"),
                       provenance=h.get("provenance"), info=h.get("info"))
        except (KeyError, TypeError, ValueError) as exc:
            raise DensnavError(f"{art.path}: clock controller header is invalid ({exc})") from exc

    def __repr__(self) -> str:
        return (f"ClockChainController({'x'.join(map(str, self.grid.shape))} cells, "
                f"{self.n_steps} steps of {self.delta:.4g} s, {self.event_steps.size} events, "
                f"J_pred={self.objective_predicted})")
