"""The paper's finite-dimensional navigation program in weak form, as sparse matrices.

For rho = c . Psi and rho_bar_j = u_j rho = cbar_j . Psi, testing A rho = -div(rho f_0) -
sum_j div(rho_bar_j f_j) against every psi_i (zero boundary flux) gives the weak generator
``[A rho]_i = (W_0 c + sum_j W_j cbar_j)_i`` with ``W_j = operators.weak_form(...)``.

Objective groups (terms with the same weight are merged, b_g = sum of their bases):

* K = 1 (w = w0 exp(a_0 t)): one positive density r with ``[A r] + a_0 M r = -d``
  (Theorem 1 with C = A - lambda; ``d_i = int psi_i delta_0``), objective ``w0 beta_g . r``.
* K > 1: Proposition 1's chain rho_k = int w^(k) P_t delta_0 dt, k = 0..K-1, each with its own
  rho_bar (the paper's Remark: one u shared by several densities is relaxed to one u per
  density, so the optimum is an upper bound), ``M rho_{k+1} = -[A rho_k] - w^(k)(0) d`` and
  ``sum_k a_k M rho_k = -[A rho_{K-1}] - w^(K-1)(0) d``. The chain densities are signed; they
  are tied to a positive envelope density r_sigma (``[A r] - sigma M r = -d``, sigma the decay
  rate of w) by ``|rho_k| <= C_k r`` and ``|rho_bar_kj| <= u_max C_k r`` on the grid, which hold
  for any single feedback (``|w^(k)(t)| <= C_k e^{-sigma t}``). The feedback is recovered from
  the positive densities.

Constraints on every positive density (on a tensor grid / boundary points): rho >= 0,
``|rho_bar_j| <= u_max_j rho``, no outflow ``rho f_0.n + sum_j rho_bar_j f_j.n <= 0`` on the
faces (``boundary_flux="zero"``: = 0), and safety (9): ``int_{X_a} rho <= gamma``, ``rho = 0``
on points of X_a if gamma = 0.

The stability certificate rho' of the paper (``A rho' = -delta_0`` on X minus the equilibrium,
Lemma 1) is added when the problem's ``[stabilization] kind = "certificate"`` (or
``certificate=True``): its weak form uses test functions psi_i - psi_i(x_e) (mass reaching the
equilibrium is absorbed there), with its own rho_bar (relaxation: it does not bind the
objective's feedback). Neither the control bound nor the pointwise no-outflow condition is
imposed on rho' (a bounded-speed flow cannot carry mass into a point with a bounded density,
rho' ~ 1 / |x - x_e|; measured: both make it infeasible for legendre:4 and legendre:8).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from densnav_data.errors import DensnavError
from estimation.dictionaries import Dictionary
from estimation.operators import GeneratorOperators
from estimation.quadrature import Quadrature, box_quadrature, gram_matrix
from synthesis.densities import SampleDensity
from synthesis.problem import NavigationProblem

DEFAULT_QUADRATURE = {1: 96, 2: 48, 3: 20, 4: 12}


# ----------------------------------------------------------------------------- LP container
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


# ----------------------------------------------------------------------------- densities
@dataclass
class DensityBlock:
    """A density with its own rho_bar blocks: ``name`` (D) and ``name.bar<j>`` (D each)."""

    name: str
    role: str  # "objective" | "envelope" | "certificate" | "chain"
    rate: float = 0.0
    positive: bool = True

    def bar(self, j: int) -> str:
        return f"{self.name}.bar{j}"


@dataclass
class NavigationProgram:
    """The assembled program plus everything needed to interpret its solution."""

    lp: LinearProgram
    problem: NavigationProblem
    dictionary: Dictionary
    quad: Quadrature
    W: np.ndarray
    M: np.ndarray
    d: np.ndarray
    grid: np.ndarray
    boundary_points: np.ndarray
    boundary_normals: np.ndarray
    u_max: np.ndarray
    densities: list[DensityBlock]
    controller_densities: list[str]
    relaxation: bool
    notes: list[str] = field(default_factory=list)
    build_seconds: float = 0.0

    @property
    def n_inputs(self) -> int:
        return self.W.shape[0] - 1

    def coefficient_arrays(self, z: np.ndarray) -> dict[str, np.ndarray]:
        """Solution z split into named coefficient vectors (one per variable block)."""
        return {name: np.asarray(z[s]) for name, s in self.lp.blocks.items()}

    def controller_coefficients(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rho (D,), rho_bar (m, D)) of the feedback: the sum over the controller densities."""
        D, m = self.dictionary.n_features, self.n_inputs
        rho, bar = np.zeros(D), np.zeros((m, D))
        blocks = {b.name: b for b in self.densities}
        for name in self.controller_densities:
            rho += z[self.lp.blocks[name]]
            for j in range(m):
                bar[j] += z[self.lp.blocks[blocks[name].bar(j)]]
        return rho, bar


# ----------------------------------------------------------------------------- helpers
def _check_fit(problem: NavigationProblem, operators: GeneratorOperators,
               dictionary: Dictionary) -> None:
    n = problem.n_dims
    name = getattr(operators, "name", type(operators).__name__)
    if int(operators.n_dims) != n:
        raise DensnavError(f"model {name}: state dimension {operators.n_dims} does not fit the "
                           f"problem {problem.name!r} (dimension {n})")
    if dictionary.n_dims != n:
        raise DensnavError(f"dictionary {dictionary.spec}: dimension {dictionary.n_dims} does not "
                           f"fit the problem {problem.name!r} (dimension {n})")
    if not (np.allclose(dictionary.box.lo, problem.box.lo)
            and np.allclose(dictionary.box.hi, problem.box.hi)):
        raise DensnavError(f"dictionary {dictionary.spec}: box {dictionary.box.to_dict()} differs "
                           f"from the problem domain {problem.box.to_dict()}")


def boundary_points(box, per_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Points on every face of the box (tensor grid of the face) and their outward normals."""
    n = box.n
    pts, nrm = [], []
    for k in range(n):
        for side, val in ((-1.0, box.lo[k]), (1.0, box.hi[k])):
            if n == 1:
                face = np.array([[val]])
            else:
                axes = [np.linspace(box.lo[i], box.hi[i], per_dim) for i in range(n) if i != k]
                mesh = np.meshgrid(*axes, indexing="ij")
                other = np.stack([m_.ravel() for m_ in mesh], axis=1)
                face = np.insert(other, k, val, axis=1)
            normal = np.zeros((face.shape[0], n))
            normal[:, k] = side
            pts.append(face)
            nrm.append(normal)
    return np.concatenate(pts), np.concatenate(nrm)


def _fields_at(operators: GeneratorOperators, X: np.ndarray, dictionary: Dictionary,
               quad: Quadrature, W: np.ndarray, M: np.ndarray) -> np.ndarray:
    """f_0..f_m at X (N, m+1, n): exact when the operators carry ``fields``, else projected.

    The fallback reads the fields off the weak form: for the coordinate function x_k =
    a_k . Psi, ``a_k^T W_j = int (f_j)_k Psi``, so ``(f_j)_k ~ Psi M^{-1} W_j^T a_k``.
    """
    fields = getattr(operators, "fields", None)
    if callable(fields):
        return np.asarray(fields(X))
    P = dictionary.eval(quad.points)
    A = np.linalg.lstsq(P, quad.points, rcond=None)[0]  # (D, n): x_k ~ P @ A[:, k]
    coef = np.linalg.solve(M, np.einsum("jik,in->jkn", W, A))  # (m+1, D, n)
    return np.einsum("qd,jdn->qjn", dictionary.eval(X), coef)


def default_grid_size(n: int, D: int) -> int:
    """Points per axis of the positivity / control-bound grid."""
    base = {1: 100, 2: 16, 3: 10, 4: 7}.get(n, 5)
    return int(max(base, np.ceil(2.4 * D ** (1.0 / n))))


def _weight_key(term) -> str:
    return json.dumps(term.weight.to_dict(), sort_keys=True)


# ----------------------------------------------------------------------------- builder
def build_program(
    problem: NavigationProblem,
    operators: GeneratorOperators,
    dictionary: Dictionary,
    *,
    grid: int | None = None,
    boundary: int | None = None,
    quadrature_nodes: int | None = None,
    certificate: bool | None = None,
    boundary_constraint: bool = True,
    split_bounds: bool = False,
    boundary_flux: str = "outflow",
) -> NavigationProgram:
    """Assemble the weak-form LP (see the module docstring).

    Parameters
    ----------
    problem
        The navigation problem.
    operators
        Weak-form generator source (``weak_form(dictionary, quad) -> (m+1, D, D)``).
    dictionary
        Dictionary on the problem's box (orthonormal ones condition the LP best).
    grid
        Points per axis of the positivity / control-bound grid (default
        :func:`default_grid_size`).
    boundary
        Points per axis on each face for the no-outflow constraint (default 2 x grid in 2-D).
    quadrature_nodes
        Gauss-Legendre nodes per axis for all integrals.
    certificate
        Add the paper's stability certificate rho' (default: stabilization kind "certificate").
    boundary_constraint
        Impose pointwise no-outflow on the faces (DESIGN section 5: without it densities leak).
    boundary_flux
        ``"outflow"`` (default, DESIGN's no-outflow): rho f.n <= 0 at the face points;
        ``"zero"``: rho f.n = 0 (nothing enters from outside either). "outflow" lets the program
        inject mass through the faces (legendre:13: predicted 202.4 vs Monte-Carlo 180, with
        "zero" 200.3 vs 187; legendre:8 unchanged), but "zero" makes the equality rows nearly
        dependent for RBFs (HiGHS fails on ortho:rbf:grid=10), hence the default.
    split_bounds
        Write the control bound through auxiliary densities s_j^+- = u_max_j rho +- rho_bar_j
        (coefficient identities) with s_j^+- >= 0 on the grid: the same feasible set, half the
        nonzeros, and a KKT system that interior-point solvers factor faster (Clarabel ~5x).
    """
    import time

    t0 = time.perf_counter()
    if boundary_flux not in ("zero", "outflow"):
        raise DensnavError(f"boundary_flux must be 'zero' or 'outflow', got {boundary_flux!r}")
    _check_fit(problem, operators, dictionary)
    box, n, D = problem.box, problem.n_dims, dictionary.n_features
    q = int(quadrature_nodes or DEFAULT_QUADRATURE.get(n, 8))
    quad = box_quadrature(box, q)
    W = np.asarray(operators.weak_form(dictionary, quad), dtype=float)
    m = int(operators.n_inputs)
    if W.shape != (m + 1, D, D):
        raise DensnavError(f"model: weak form has shape {W.shape}, expected {(m + 1, D, D)} for "
                           f"dictionary {dictionary.spec}")
    if not np.all(np.isfinite(W)):
        raise DensnavError(f"model: weak form on {dictionary.spec} holds NaN or Inf")
    u_max = problem.u_max_vector(m)
    M = gram_matrix(dictionary.eval, quad)
    if isinstance(problem.initial, SampleDensity):
        d = problem.initial.moments(dictionary.eval)
    else:
        d = quad.integrate(dictionary.eval(quad.points) * problem.initial.pdf(quad.points)[:, None])
    fine = box_quadrature(box, min(4 * q, 200)) if n <= 2 else quad
    P_quad, P_fine = dictionary.eval(quad.points), None

    lp = LinearProgram()
    notes: list[str] = []
    densities: list[DensityBlock] = []

    def add_density(name: str, role: str, rate: float, positive: bool = True) -> DensityBlock:
        blk = DensityBlock(name, role, rate, positive)
        lp.add_variables(name, D)
        for j in range(m):
            lp.add_variables(blk.bar(j), D)
        densities.append(blk)
        return blk

    def generator_terms(blk: DensityBlock, shift: float = 0.0) -> dict[str, np.ndarray]:
        terms = {blk.name: W[0] + shift * M}
        for j in range(m):
            terms[blk.bar(j)] = W[j + 1]
        return terms

    # ---- objective groups
    groups: dict[str, list] = {}
    for term in problem.terms:
        groups.setdefault(_weight_key(term), []).append(term)
    envelopes: dict[float, DensityBlock] = {}
    chains: list[tuple[DensityBlock, float, DensityBlock]] = []  # (chain density, C_k, envelope)

    def envelope(rate: float) -> DensityBlock:
        key = round(float(rate), 12)
        if key not in envelopes:
            blk = add_density(f"rho[rate={key:g}]", "objective", key)
            lp.add_rows("eq", f"weak form {blk.name}", generator_terms(blk, -key), -d,
                        hint=f"(A - {key:g}) rho = -delta_0")
            envelopes[key] = blk
        return envelopes[key]

    relaxation = False
    for g, terms in enumerate(groups.values()):
        weight = terms[0].weight
        b_fun = terms[0].basis if len(terms) == 1 else (
            lambda X, ts=terms: np.sum([t.basis(X) for t in ts], axis=0))
        smooth = all(t.basis.smooth for t in terms)
        if smooth:
            beta = quad.integrate(P_quad * b_fun(quad.points)[:, None])
        else:
            if P_fine is None:
                P_fine = dictionary.eval(fine.points)
            beta = fine.integrate(P_fine * b_fun(fine.points)[:, None])
        K = weight.order
        if K == 1:
            a0 = float(weight.coefficients[0])
            w0 = float(weight.derivatives_at_zero()[0])
            if a0 >= 0:
                raise DensnavError(f"objective weight {weight.to_dict()}: rate must be > 0")
            blk = envelope(-a0)
            lp.set_objective(blk.name, w0 * beta)
            continue
        sigma = weight.decay_rate
        if sigma <= 1e-12:
            raise DensnavError(
                f"objective weight {weight.to_dict()}: does not decay; the LP needs decaying "
                "weights (exp_cos, exp_sin, ...). Non-decaying sin/cos weights are solved in the "
                "paper's linear-feedback form (synthesis.examples.example1)")
        relaxation = True
        env = envelope(sigma)
        C = weight.envelope_constants()
        wk = weight.derivatives_at_zero()
        a = weight.coefficients
        chain = [add_density(f"chain[{g}].rho{k}", "chain", 0.0, positive=False) for k in range(K)]
        for k in range(K):
            terms_k = generator_terms(chain[k])
            if k < K - 1:
                terms_k[chain[k + 1].name] = terms_k.get(chain[k + 1].name, 0) + M
            else:
                for kk in range(K):
                    terms_k[chain[kk].name] = terms_k.get(chain[kk].name, 0) + a[kk] * M
            lp.add_rows("eq", f"recurrence chain[{g}] k={k}", terms_k, -wk[k] * d,
                        hint="Proposition 1 recurrence")
            chains.append((chain[k], float(C[k]), env))
        lp.set_objective(chain[0].name, beta)
        notes.append(
            f"objective group {g} (weight {weight.to_dict()}, K = {K}) uses Proposition 1's "
            f"recurrence with one rho_bar per density: the paper's relaxation (upper bound on "
            f"what one feedback achieves); chain tied to the positive envelope {env.name}")
    controller_densities = [b.name for b in densities if b.role == "objective"]

    # ---- stability certificate (paper: A rho' = -delta_0 on X minus x_e)
    if certificate is None:
        certificate = problem.stabilization.get("kind", "none") == "certificate" or bool(
            problem.synthesis.get("certificate", False))
    if certificate:
        cert = add_density("certificate", "certificate", 0.0)
        psi_e = dictionary.eval(problem.equilibrium[None, :])[0]
        lp.add_rows("eq", "weak form certificate", generator_terms(cert),
                    -(d - psi_e * problem.initial.mass),
                    hint="A rho' = -delta_0 (stability certificate)")
        notes.append("stability certificate rho' included with its own rho_bar (relaxation: "
                     "it certifies a stabilising feedback but does not bind the objective's; no "
                     "control bound and only the weak zero-flux condition on it: with either "
                     "pointwise constraint it is infeasible for legendre:4/8 (measured))")

    # ---- pointwise constraints on the positive densities
    P = int(grid or problem.synthesis.get("grid") or default_grid_size(n, D))
    G = box.grid(P)
    # hard regions: rho = 0 on the grid points inside (grown by the region's margin); a region
    # too small to hold any grid point gets a few points of its own
    extra = [r.points(box, 3) for r in problem.unsafe
             if r.gamma == 0 and not np.any(r.contains(G, r.margin))]
    if extra:
        G = np.concatenate([G] + extra)
    Phi = sp.csr_matrix(dictionary.eval(G))
    nb = int(boundary or problem.synthesis.get("boundary_points") or (2 * P if n == 2 else P))
    Xb, Nb = boundary_points(box, nb)
    if boundary_constraint:
        Fb = _fields_at(operators, Xb, dictionary, quad, W, M)
        flux = np.einsum("bjn,bn->bj", Fb, Nb)  # (B, m+1): f_j . n
        keep = np.any(np.abs(flux) > 1e-12, axis=1)
        Xb, Nb, flux = Xb[keep], Nb[keep], flux[keep]
        Phib = dictionary.eval(Xb)
        if not callable(getattr(operators, "fields", None)):
            notes.append("boundary no-outflow uses fields read off the weak form (projection)")
    for blk in densities:
        if not blk.positive:
            continue
        if m == 0:  # with inputs, |rho_bar_j| <= u_max rho already implies rho >= 0
            lp.add_rows("ub", f"positivity {blk.name}", {blk.name: -Phi}, np.zeros(G.shape[0]),
                        hint="rho >= 0 on the grid")
        if blk.role == "certificate":
            # no control bound: a bounded-speed flow cannot carry the mass into the point x_e
            # with a bounded density (rho' ~ 1/|x - x_e| there); with the bound the certificate
            # is infeasible in every finite dictionary (measured). Positivity instead.
            lp.add_rows("ub", f"positivity {blk.name}", {blk.name: -Phi}, np.zeros(G.shape[0]),
                        hint="rho' >= 0 on the grid")
        for j in range(m if blk.role != "certificate" else 0):
            hint = f"|u_{j}| <= u_max"
            if split_bounds:
                eye = sp.identity(D, format="csr")
                for sign, tag in ((1.0, "+"), (-1.0, "-")):
                    aux = f"{blk.name}.s{j}{tag}"  # u_max rho +/- rho_bar_j, >= 0 on the grid
                    lp.add_definition(aux, D, {blk.name: u_max[j] * eye, blk.bar(j): sign * eye},
                                      group=f"control bound {blk.name} u{j}{tag} split",
                                      hint=hint)
                    lp.add_rows("ub", f"control bound {blk.name} u{j}{tag}", {aux: -Phi},
                                np.zeros(G.shape[0]), hint=hint)
                continue
            lp.add_rows("ub", f"control bound {blk.name} u{j}",
                        {blk.bar(j): Phi, blk.name: -u_max[j] * Phi}, np.zeros(G.shape[0]),
                        hint=hint)
            lp.add_rows("ub", f"control bound {blk.name} u{j}-",
                        {blk.bar(j): -Phi, blk.name: -u_max[j] * Phi}, np.zeros(G.shape[0]),
                        hint=hint)
        if boundary_constraint and Xb.shape[0] and blk.role != "certificate":
            terms = {blk.name: Phib * flux[:, :1]}
            for j in range(m):
                terms[blk.bar(j)] = Phib * flux[:, j + 1: j + 2]
            if boundary_flux == "zero":
                lp.add_rows("eq", f"no outflow {blk.name}", terms, np.zeros(Xb.shape[0]),
                            hint="pointwise zero normal flux on the faces of the domain")
            else:
                lp.add_rows("ub", f"no outflow {blk.name}", terms, np.zeros(Xb.shape[0]),
                            hint="pointwise no-outflow on the faces of the domain")
    for chain_blk, Ck, env in chains:
        for sign in (1.0, -1.0):
            lp.add_rows("ub", f"envelope {chain_blk.name} {sign:+g}",
                        {chain_blk.name: sign * Phi, env.name: -Ck * Phi}, np.zeros(G.shape[0]),
                        hint="|rho_k| <= C_k r_sigma")
            for j in range(m):
                lp.add_rows("ub", f"envelope {chain_blk.bar(j)} {sign:+g}",
                            {chain_blk.bar(j): sign * Phi, env.name: -Ck * u_max[j] * Phi},
                            np.zeros(G.shape[0]), hint="|rho_bar_k| <= u_max C_k r_sigma")

    # ---- safety (9)
    for reg in problem.unsafe:
        rq = reg.quadrature(box)
        s_a = rq.integrate(dictionary.eval(rq.points)) if rq.points.shape[0] else np.zeros(D)
        hint = (f"safety of {reg.name!r}: gamma = {reg.gamma:g} may be too small for the "
                f"obstacle (or delta_0 overlaps it)")
        for blk in densities:
            if not blk.positive:
                continue
            lp.add_rows("ub", f"safety {reg.name}", {blk.name: s_a[None, :]}, [reg.gamma],
                        hint=hint)
            if reg.gamma == 0:
                inside = G[reg.contains(G, reg.margin)]
                if inside.shape[0]:
                    lp.add_rows("eq", f"safety {reg.name}", {blk.name: dictionary.eval(inside)},
                                np.zeros(inside.shape[0]), hint=hint)
    return NavigationProgram(
        lp=lp, problem=problem, dictionary=dictionary, quad=quad, W=W, M=M, d=d, grid=G,
        boundary_points=Xb, boundary_normals=Nb, u_max=u_max, densities=densities,
        controller_densities=controller_densities, relaxation=relaxation, notes=notes,
        build_seconds=time.perf_counter() - t0)
