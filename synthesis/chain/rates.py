"""Upwind transition rates of the controlled chain, from vector fields at the cell faces.

For ``x' = f_0(x) + sum_j f_j(x) u_j`` the mass of cell i leaves through its face ``(d, side)``
at the rate of the outward normal velocity's positive part, averaged over the face and divided
by the cell width: ``r = (1 / h_d) avg_face (side * x'_d)^+`` (upwind finite volumes; Ulam's
method for the generator). The velocity along axis d is split into

* the **principal part** ``f_0d + f_Jd u_J``, J the input that moves axis d most (the drift is
  upwinded together with it, so the control can cancel the drift at a face), and
* the **minor parts** ``f_jd u_j`` of the other inputs, each upwinded on its own
  (``c+ u_j^+ + c- u_j^-``): monotone and consistent, with numerical diffusion only where
  minor fields are not zero (a fitted model's small cross terms).

Axes no input moves get fixed drift rates (and the inputs' minor rates along them) from the
fields at the cell centre (Kushner and Dupuis's upwind rule, ``r = (side * f_0d(centre))^+ /
h_d``) rather than its face average: for a mechanical system (``q' = v``) the face average of
``v^+`` over a cell around ``v = 0`` is ``h_v / 8 > 0``, so a robot at rest would leak out of
its cell at ``h_v / (8 h_q)`` per second and the chain could never park (measured on ``force-
example2`` at 18^2 x 19^2 cells: the chain's value 6 % below the achieved one, the parked mass
spread over the neighbours); at the centre the rate is exactly 0 in the cell centred on ``v =
0``. On a face where the drift (or the principal input field) changes sign, the face is split
at its Gauss points so each part is upwinded on its own; elsewhere the face average is used.
The rates are then separable in the inputs and piecewise linear in each u_j, with kinks at 0
and where a principal part vanishes: these values, with ``+-u_max``, are each input's
**atoms**. Mixtures of atoms per input reach every rate vector any control in the box reaches
(and their convex hull), so the occupancy LP over atom weights is exact for the chain.
See ``docs/markov-chain.md``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from densnav_data.errors import DensnavError
from synthesis.chain.grid import CellGrid, slot

FieldsFn = Callable[[np.ndarray], np.ndarray]

#: relative size under which a field component, a rate or a breakpoint gap counts as zero
RATE_TOL = 1e-12
#: an input is principal for an axis only if its field component there (RMS) is at least this
#: fraction of the largest input component; weaker components are upwinded as minor parts
PRINCIPAL_FRACTION = 0.1


@dataclass
class InputRates:
    """Out-rates input j adds in every cell, per atom.

    Attributes
    ----------
    atoms
        (N, K) control values u_j of the atoms, ascending; padding repeats the last atom.
    valid
        (N, K) False on padding.
    slots
        (S,) face slots (:func:`synthesis.chain.grid.slot`) this input moves mass through.
    rates
        (N, K, S) out-rates through those faces under each atom (>= 0).
    """

    atoms: np.ndarray
    valid: np.ndarray
    slots: np.ndarray
    rates: np.ndarray

    @property
    def n_atoms(self) -> int:
        return self.atoms.shape[1]


@dataclass
class UpwindRates:
    """The chain's rates: fixed (drift on axes no input moves) and per input.

    Attributes
    ----------
    grid
        The cells.
    u_max
        (m,) control bounds.
    fixed
        (N, 2n) rates that do not depend on the control.
    inputs
        One :class:`InputRates` per input.
    principal
        Per axis, the input upwinded with the drift (None: no input moves the axis).
    split_faces
        Number of cell faces split because a field changes sign on them.
    """

    grid: CellGrid
    u_max: np.ndarray
    fixed: np.ndarray
    inputs: list[InputRates]
    principal: list[int | None]
    split_faces: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def n_inputs(self) -> int:
        return len(self.inputs)

    def max_rate(self) -> float:
        """The largest total out-rate of any cell under any atoms (1 / shortest holding time)."""
        total = self.fixed.sum(axis=1)
        for inp in self.inputs:
            total = total + inp.rates.sum(axis=2).max(axis=1)
        return float(total.max())


def _principal_inputs(fields: FieldsFn, grid: CellGrid, m: int) -> list[int | None]:
    """Per axis d the input j whose field component f_jd is largest (RMS over the cell
    centres); None when no input's component reaches :data:`PRINCIPAL_FRACTION` of the
    largest component of any input on any axis (a fitted force robot's input fields have
    noise-level components along the positions: taken as principal there, they would carry
    the positions' drift ``v`` through the box faces under every control)."""
    X = grid.centres(np.linspace(0, grid.n_cells - 1, min(grid.n_cells, 4096)).astype(int))
    F = np.asarray(fields(X), dtype=float)
    rms = np.sqrt(np.mean(F[:, 1:, :] ** 2, axis=0))  # (m, n)
    scale = float(rms.max()) if rms.size else 0.0
    out: list[int | None] = []
    for d in range(grid.n_dims):
        j = int(np.argmax(rms[:, d])) if m else 0
        out.append(j if m and rms[j, d] > PRINCIPAL_FRACTION * scale else None)
    return out


def _face_fields(fields: FieldsFn, grid: CellGrid, d: int, side: int, nodes: int, m: int,
                 n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Outward normal components on the (d, side) faces of every cell at the face's Gauss
    points: drift (N, Q), inputs (N, Q, m), rule weights (Q,)."""
    offsets, w = grid.face_rule(d, nodes)
    A = np.empty((grid.n_cells, w.size))
    B = np.empty((grid.n_cells, w.size, m))
    for cells in grid.chunks(w.size):
        P = grid.face_points(cells, d, side, offsets).reshape(-1, n)
        F = np.asarray(fields(P), dtype=float)
        if F.shape != (P.shape[0], m + 1, n):
            raise DensnavError(f"vector fields: expected shape ({P.shape[0]}, {m + 1}, {n}) "
                               f"at the cell faces, got {F.shape}")
        if not np.all(np.isfinite(F)):
            raise DensnavError("vector fields: NaN or Inf at the cell faces")
        F = side * F[:, :, d].reshape(cells.size, w.size, m + 1)
        A[cells] = F[:, :, 0]
        B[cells] = F[:, :, 1:]
    return A, B, w


def _centre_fields(fields: FieldsFn, grid: CellGrid, m: int, n: int) -> np.ndarray:
    """(N, m + 1, n) the fields at the cell centres."""
    out = np.empty((grid.n_cells, m + 1, n))
    for cells in grid.chunks(1):
        F = np.asarray(fields(grid.centres(cells)), dtype=float)
        if F.shape != (cells.size, m + 1, n):
            raise DensnavError(f"vector fields: expected shape ({cells.size}, {m + 1}, {n}) at "
                               f"the cell centres, got {F.shape}")
        if not np.all(np.isfinite(F)):
            raise DensnavError("vector fields: NaN or Inf at the cell centres")
        out[cells] = F
    return out


def _collapse_uniform_faces(A: np.ndarray, b: np.ndarray | None, w: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, int]:
    """Per face, average the points where neither the drift A nor the principal field b
    changes sign (then the average is exact); keep the points where one does. Returns
    (A, b, weights per face (N, Q), number of split faces)."""
    scale = max(float(np.abs(A).max()), 1.0 if b is None else float(np.abs(b).max()), 1e-300)
    tol = RATE_TOL * scale

    def mixed(V: np.ndarray) -> np.ndarray:
        return (V.max(axis=1) > tol) & (V.min(axis=1) < -tol)

    split = mixed(A) if b is None else mixed(A) | mixed(b)
    W = np.broadcast_to(w, A.shape).copy()
    A, b = A.copy(), None if b is None else b.copy()
    keep = ~split
    A[keep, 0] = A[keep] @ w
    A[keep, 1:] = 0.0
    if b is not None:
        b[keep, 0] = b[keep] @ w
        b[keep, 1:] = 0.0
    W[keep, 0] = 1.0
    W[keep, 1:] = 0.0
    return A, b, W, int(split.sum())


def _positive_part_rate(A: np.ndarray, b: np.ndarray, W: np.ndarray, u: np.ndarray,
                        h: float) -> np.ndarray:
    """``(1/h) sum_q W_q (A_q + b_q u)^+`` for each cell and atom: A, b, W (N, Q); u (N, K)."""
    v = A[:, None, :] + b[:, None, :] * u[:, :, None]  # (N, K, Q)
    return np.einsum("nkq,nq->nk", np.maximum(v, 0.0), W) / h


def _atoms(u_max: float, breakpoints: list[np.ndarray], N: int) -> tuple[np.ndarray, np.ndarray]:
    """Per cell the sorted unique values of {-u_max, 0, u_max} and the breakpoints inside
    (-u_max, u_max); padded to a common count by repeating the last value."""
    cand = [np.full((N, 1), -u_max), np.zeros((N, 1)), np.full((N, 1), u_max)]
    for bp in breakpoints:
        inside = np.where(np.isfinite(bp) & (np.abs(bp) < u_max), bp, u_max)
        cand.append(inside.reshape(N, 1))
    C = np.sort(np.concatenate(cand, axis=1), axis=1)
    new = np.ones_like(C, dtype=bool)
    new[:, 1:] = np.diff(C, axis=1) > RATE_TOL * max(u_max, 1.0)
    K = int(new.sum(axis=1).max())
    atoms = np.full((N, K), u_max)
    rank = np.cumsum(new, axis=1) - 1
    rows = np.broadcast_to(np.arange(N)[:, None], C.shape)
    atoms[rows[new], rank[new]] = C[new]
    valid = np.arange(K)[None, :] < new.sum(axis=1)[:, None]
    return atoms, valid


def upwind_rates(fields: FieldsFn, grid: CellGrid, u_max: np.ndarray, *, n_inputs: int,
                 face_nodes: int = 2) -> UpwindRates:
    """The chain's rates on ``grid`` for the vector fields ``fields(X) -> (P, m + 1, n)``.

    Parameters
    ----------
    fields
        f_0 (drift) and f_1..f_m at the rows of X.
    grid
        The cells.
    u_max
        (m,) bounds |u_j| <= u_max_j.
    n_inputs
        m.
    face_nodes
        Gauss points per face axis used where a field changes sign on a face.
    """
    n, m, N = grid.n_dims, int(n_inputs), grid.n_cells
    u_max = np.asarray(u_max, dtype=float).reshape(-1)
    if u_max.shape != (m,):
        raise DensnavError(f"chain: u_max has {u_max.size} entries for {m} inputs")
    principal = _principal_inputs(fields, grid, m)
    fixed = np.zeros((N, 2 * n))
    minor = np.zeros((m, 2, N, 2 * n))  # [j, 0 for u+ / 1 for u-, cell, slot]
    princ: dict[int, list[tuple[int, np.ndarray, np.ndarray, np.ndarray, float]]] = {
        j: [] for j in range(m)}
    n_split = 0
    centre = _centre_fields(fields, grid, m, n) if None in principal else None
    for d in range(n):
        J = principal[d]
        h = float(grid.h[d])
        for side in (1, -1):
            s = slot(d, side)
            if J is None:  # every rate along d from the fields at the cell centre
                assert centre is not None
                fixed[:, s] = np.maximum(side * centre[:, 0, d], 0.0) / h
                minor[:, 0, :, s] = np.maximum(side * centre[:, 1:, d], 0.0).T / h
                minor[:, 1, :, s] = np.maximum(-side * centre[:, 1:, d], 0.0).T / h
                continue
            A, B, w = _face_fields(fields, grid, d, side, face_nodes, m, n)
            for j in range(m):
                if j == J:
                    continue
                minor[j, 0, :, s] = np.maximum(B[:, :, j], 0.0) @ w / h
                minor[j, 1, :, s] = np.maximum(-B[:, :, j], 0.0) @ w / h
            Ac, bc, W, k = _collapse_uniform_faces(A, B[:, :, J], w)
            n_split += k
            princ[J].append((s, Ac, bc, W, h))
    inputs = []
    for j in range(m):
        breakpoints = []
        for _, Ac, bc, W, _ in princ[j]:
            with np.errstate(divide="ignore", invalid="ignore"):
                bp = np.where((np.abs(bc) > 0) & (W > 0), -Ac / bc, np.nan)
            breakpoints.extend(bp.T)
        atoms, valid = _atoms(float(u_max[j]), breakpoints, N)
        slots, rates = [], []
        for s, Ac, bc, W, h in princ[j]:
            slots.append(s)
            rates.append(_positive_part_rate(Ac, bc, W, atoms, h))
        scale = max(float(np.abs(minor[j]).max(initial=0.0)), 0.0)
        for s in range(2 * n):
            cp, cm = minor[j, 0, :, s], minor[j, 1, :, s]
            if scale == 0.0 or max(cp.max(), cm.max()) <= RATE_TOL * scale:
                continue
            slots.append(s)
            rates.append(cp[:, None] * np.maximum(atoms, 0.0)
                         + cm[:, None] * np.maximum(-atoms, 0.0))
        R = np.stack(rates, axis=2) if rates else np.zeros((N, atoms.shape[1], 0))
        inputs.append(InputRates(atoms, valid, np.asarray(slots, dtype=np.int64), R))
    return UpwindRates(grid, u_max, fixed, inputs, principal, n_split)
