"""A generic linear program built block-wise: ``maximise c . z`` s.t. ``A_eq z = b_eq``,
``A_ub z <= b_ub``.

Variables come in named blocks, constraint rows in named groups (used to explain
infeasibility), defined blocks (``z[name] = sum_b T_b z[b]``) can be substituted away, and
:meth:`LinearProgram.matrices` stacks everything into sparse CSR matrices once. The paper's
navigation program (:mod:`synthesis.program`) and the stabilised programs are built on it;
:func:`synthesis.solve.solve` solves one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from densnav_data.errors import DensnavError

__all__ = ["OK_STATUSES", "LinearProgram", "RowGroup", "Solution"]

#: statuses whose point is a solution (the solver's own word for it)
OK_STATUSES = ("optimal", "optimal_inaccurate")


@dataclass
class RowGroup:
    """A named block of constraint rows (used to explain infeasibility)."""

    name: str
    kind: str  # "eq" | "ub"
    start: int
    stop: int
    hint: str = ""


class LinearProgram:
    """``maximise c . z`` subject to ``A_eq z = b_eq`` and ``A_ub z <= b_ub``, built block-wise.

    Variables come in named blocks (``add_variables``); constraint rows are added with a dict
    ``{block name: (rows, block size) matrix}``. ``matrices()`` stacks everything into scipy
    CSR matrices once.
    """

    def __init__(self) -> None:
        self.blocks: dict[str, slice] = {}
        self.n_variables = 0
        self._rows: dict[str, list[tuple[sp.csr_matrix, np.ndarray]]] = {"eq": [], "ub": []}
        self._counts = {"eq": 0, "ub": 0}
        self.groups: list[RowGroup] = []
        self._objective: dict[str, np.ndarray] = {}
        self._definitions: dict[str, dict[str, sp.csr_matrix]] = {}
        self._definition_rows: list[RowGroup] = []

    def add_variables(self, name: str, size: int) -> slice:
        """Register a block of ``size`` variables; returns its slice in z."""
        if name in self.blocks:
            raise DensnavError(f"program: variable block {name!r} exists")
        s = slice(self.n_variables, self.n_variables + int(size))
        self.blocks[name] = s
        self.n_variables += int(size)
        return s

    def add_rows(self, kind: str, name: str, terms: dict[str, Any], rhs: np.ndarray,
                 hint: str = "") -> None:
        """Add rows ``sum_b terms[b] @ z[b] (== or <=) rhs`` under the group ``name``."""
        rhs = np.asarray(rhs, dtype=float).reshape(-1)
        r = rhs.shape[0]
        if r == 0:
            return
        parts = []
        for b, Mb in terms.items():
            Mb = sp.csr_matrix(Mb)
            s = self.blocks[b]
            if Mb.shape != (r, s.stop - s.start):
                raise DensnavError(f"program: rows {name!r} block {b!r} has shape {Mb.shape}, "
                                   f"expected {(r, s.stop - s.start)}")
            parts.append((s, Mb))
        self._rows[kind].append((parts, rhs))  # type: ignore[arg-type]
        start = self._counts[kind]
        self._counts[kind] += r
        self.groups.append(RowGroup(name, kind, start, start + r, hint))

    def add_definition(self, name: str, size: int, terms: dict[str, Any], group: str,
                       hint: str = "") -> slice:
        """Register variables defined by others: ``z[name] = sum_b terms[b] @ z[b]``.

        They enter :meth:`matrices` as the equality rows ``z[name] - sum_b terms[b] z[b] = 0``
        (group ``group``): an auxiliary form some solvers factor faster (Clarabel, the split
        control bounds). :meth:`without_definitions` substitutes them away again.
        """
        for b in terms:
            if b in self._definitions:
                raise DensnavError(f"program: definition {name!r} refers to the defined block "
                                   f"{b!r}")
        s = self.add_variables(name, size)
        eye = sp.identity(int(size), format="csr")
        self.add_rows("eq", group, {name: eye, **{b: -sp.csr_matrix(T) for b, T in terms.items()}},
                      np.zeros(int(size)), hint=hint)
        self._definitions[name] = {b: sp.csr_matrix(T) for b, T in terms.items()}
        self._definition_rows.append(self.groups[-1])
        return s

    @property
    def definitions(self) -> dict[str, dict[str, sp.csr_matrix]]:
        """Defined blocks (see :meth:`add_definition`): name -> {block: coefficient matrix}."""
        return self._definitions

    def row_groups(self, kind: str) -> list[tuple[RowGroup, list[tuple[slice, sp.csr_matrix]],
                                                  np.ndarray]]:
        """The ``kind`` ("eq" / "ub") row groups in order: (group, [(block slice, matrix)], rhs)."""
        groups = [g for g in self.groups if g.kind == kind]
        return [(g, parts, b) for g, (parts, b) in zip(groups, self._rows[kind], strict=True)]

    def without_definitions(self) -> tuple[LinearProgram, Callable[[np.ndarray], np.ndarray]]:
        """The same LP with every defined block substituted away, and the map back.

        Returns ``(reduced, lift)``: ``reduced`` has the free blocks only (same names, same
        order), every row and objective term on a defined block replaced by its definition,
        and the definitions' own equality rows gone; ``lift(z_reduced)`` is the full z (the
        defined blocks evaluated). Both LPs have the same feasible set and optimum up to this
        map, so an optimality certificate of one is one for the other.
        """
        if not self._definitions:
            return self, lambda z: np.asarray(z, dtype=float)
        red = LinearProgram()
        for name, s in self.blocks.items():
            if name not in self._definitions:
                red.add_variables(name, s.stop - s.start)
        by_start = {s.start: name for name, s in self.blocks.items()}

        def expanded(name: str) -> list[tuple[str, sp.csr_matrix | None]]:
            """(free block, coefficient; None = itself) that block ``name`` stands for."""
            return list(self._definitions[name].items()) if name in self._definitions \
                else [(name, None)]

        def substituted(parts: list[tuple[slice, sp.csr_matrix]]) -> dict[str, sp.csr_matrix]:
            terms: dict[str, sp.csr_matrix] = {}
            for s, Mb in parts:
                for b, T in expanded(by_start[s.start]):
                    add = Mb if T is None else sp.csr_matrix(Mb @ T)
                    terms[b] = add if b not in terms else terms[b] + add
            return terms

        for kind in ("eq", "ub"):
            for g, parts, b in self.row_groups(kind):
                if any(g is d for d in self._definition_rows):
                    continue
                red.add_rows(kind, g.name, substituted(parts), b, hint=g.hint)
        for name, v in self._objective.items():
            for b, T in expanded(name):
                red.set_objective(b, v if T is None else T.T @ v)
        order = [(name, s, red.blocks.get(name)) for name, s in self.blocks.items()]
        n_full = self.n_variables
        defs = self._definitions

        def lift(z: np.ndarray) -> np.ndarray:
            z = np.asarray(z, dtype=float)
            full = np.zeros(n_full)
            for _, s, rs in order:
                if rs is not None:
                    full[s] = z[rs]
            for name, terms in defs.items():
                s = self.blocks[name]
                full[s] = sum(T @ z[red.blocks[b]] for b, T in terms.items())
            return full

        return red, lift

    def set_objective(self, name: str, coefficients: np.ndarray) -> None:
        """Add ``coefficients . z[name]`` to the (maximised) objective."""
        self._objective[name] = self._objective.get(name, 0) + np.asarray(coefficients, float)

    @property
    def n_constraints(self) -> int:
        return self._counts["eq"] + self._counts["ub"]

    def matrices(self, drop: set[str] | None = None) -> dict[str, Any]:
        """``c, A_eq, b_eq, A_ub, b_ub`` (CSR) with the row groups in ``drop`` removed."""
        drop = drop or set()
        c = np.zeros(self.n_variables)
        for b, v in self._objective.items():
            c[self.blocks[b]] += v
        out: dict[str, Any] = {"c": c}
        for kind in ("eq", "ub"):
            mats, rhs = [], []
            for g, parts, b in self.row_groups(kind):
                if g.name in drop:
                    continue
                r = b.shape[0]
                coo_r, coo_c, coo_v = [], [], []
                for s, Mb in parts:
                    Mc = Mb.tocoo()
                    coo_r.append(Mc.row)
                    coo_c.append(Mc.col + s.start)
                    coo_v.append(Mc.data)
                mats.append(sp.csr_matrix(
                    (np.concatenate(coo_v), (np.concatenate(coo_r), np.concatenate(coo_c))),
                    shape=(r, self.n_variables)))
                rhs.append(b)
            out[f"A_{kind}"] = sp.vstack(mats, format="csr") if mats else None
            out[f"b_{kind}"] = np.concatenate(rhs) if rhs else None
        return out


@dataclass
class Solution:
    """The outcome of solving a :class:`LinearProgram` (:func:`synthesis.solve.solve`).

    ``status`` is "optimal", "optimal_inaccurate", "infeasible", "unbounded",
    "infeasible_or_unbounded", "user_limit" or "solver_error: <message>"; ``z`` the point
    (None without one); ``method`` the path that answered ("dense-ipm (verified)",
    "dense-ipm + crossover (verified)", "dense-ipm (verified ray)", "cutting", "full", "full
    (<why the fast path did not answer>)"); ``certificate`` the residuals of a verified point.
    """

    status: str
    z: np.ndarray | None
    objective: float | None
    compile_seconds: float
    solve_seconds: float
    solver: str
    method: str = "full"
    rounds: int = 1
    working_rows: int | None = None
    max_violation: float | None = None
    predictor_iterations: int | None = None
    predictor_status: str | None = None
    certificate: str | None = None
