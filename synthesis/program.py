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
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from densnav_data.errors import DensnavError
from estimation.dictionaries import Dictionary
from estimation.operators import GeneratorOperators
from estimation.quadrature import Quadrature, box_quadrature, gram_matrix
from synthesis.densities import SampleDensity
from synthesis.lp import LinearProgram
from synthesis.problem import NavigationProblem

DEFAULT_QUADRATURE = {1: 96, 2: 48, 3: 20, 4: 12}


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
class _Builder:
    """The program under construction: its LP, densities and the matrices they share.

    One method per row family, called by :func:`build_program` in a fixed order (the order of
    the variable blocks and row groups is part of the LP).
    """

    def __init__(self, problem: NavigationProblem, operators: GeneratorOperators,
                 dictionary: Dictionary, quadrature_nodes: int | None) -> None:
        box, n = problem.box, problem.n_dims
        self.problem, self.operators, self.dictionary = problem, operators, dictionary
        self.D = D = dictionary.n_features
        q = int(quadrature_nodes or DEFAULT_QUADRATURE.get(n, 8))
        self.quad = quad = box_quadrature(box, q)
        W = np.asarray(operators.weak_form(dictionary, quad), dtype=float)
        self.m = m = int(operators.n_inputs)
        if W.shape != (m + 1, D, D):
            raise DensnavError(f"model: weak form has shape {W.shape}, expected {(m + 1, D, D)} "
                               f"for dictionary {dictionary.spec}")
        if not np.all(np.isfinite(W)):
            raise DensnavError(f"model: weak form on {dictionary.spec} holds NaN or Inf")
        self.W = W
        self.u_max = problem.u_max_vector(m)
        self.M = gram_matrix(dictionary.eval, quad)
        if isinstance(problem.initial, SampleDensity):
            self.d = problem.initial.moments(dictionary.eval)
        else:
            self.d = quad.integrate(dictionary.eval(quad.points)
                                    * problem.initial.pdf(quad.points)[:, None])
        self.fine = box_quadrature(box, min(4 * q, 200)) if n <= 2 else quad
        self.P_quad, self.P_fine = dictionary.eval(quad.points), None
        self.lp = LinearProgram()
        self.notes: list[str] = []
        self.densities: list[DensityBlock] = []
        self.envelopes: dict[float, DensityBlock] = {}
        # (chain density, C_k, envelope)
        self.chains: list[tuple[DensityBlock, float, DensityBlock]] = []
        self.relaxation = False

    # --- blocks
    def add_density(self, name: str, role: str, rate: float, positive: bool = True
                    ) -> DensityBlock:
        blk = DensityBlock(name, role, rate, positive)
        self.lp.add_variables(name, self.D)
        for j in range(self.m):
            self.lp.add_variables(blk.bar(j), self.D)
        self.densities.append(blk)
        return blk

    def generator_terms(self, blk: DensityBlock, shift: float = 0.0) -> dict[str, np.ndarray]:
        """The weak generator ``[A rho]`` of ``blk`` (plus ``shift M rho``) as row terms."""
        terms = {blk.name: self.W[0] + shift * self.M}
        for j in range(self.m):
            terms[blk.bar(j)] = self.W[j + 1]
        return terms

    def envelope(self, rate: float) -> DensityBlock:
        """The positive density r with ``(A - rate) r = -delta_0`` (one per rate)."""
        key = round(float(rate), 12)
        if key not in self.envelopes:
            blk = self.add_density(f"rho[rate={key:g}]", "objective", key)
            self.lp.add_rows("eq", f"weak form {blk.name}", self.generator_terms(blk, -key),
                             -self.d, hint=f"(A - {key:g}) rho = -delta_0")
            self.envelopes[key] = blk
        return self.envelopes[key]

    # --- objective
    def basis_moments(self, terms: list) -> np.ndarray:
        """``beta_i = int psi_i b`` for the group's summed basis (fine rule for indicators)."""
        b_fun = terms[0].basis if len(terms) == 1 else (
            lambda X, ts=terms: np.sum([t.basis(X) for t in ts], axis=0))
        if all(t.basis.smooth for t in terms):
            return self.quad.integrate(self.P_quad * b_fun(self.quad.points)[:, None])
        if self.P_fine is None:
            self.P_fine = self.dictionary.eval(self.fine.points)
        return self.fine.integrate(self.P_fine * b_fun(self.fine.points)[:, None])

    def objective(self) -> None:
        """One group per distinct weight: K = 1 on its envelope, K > 1 by Proposition 1."""
        groups: dict[str, list] = {}
        for term in self.problem.terms:
            groups.setdefault(_weight_key(term), []).append(term)
        for g, terms in enumerate(groups.values()):
            weight = terms[0].weight
            beta = self.basis_moments(terms)
            if weight.order == 1:
                a0 = float(weight.coefficients[0])
                w0 = float(weight.derivatives_at_zero()[0])
                if a0 >= 0:
                    raise DensnavError(f"objective weight {weight.to_dict()}: rate must be > 0")
                self.lp.set_objective(self.envelope(-a0).name, w0 * beta)
            else:
                self.chain(g, weight, beta)

    def chain(self, g: int, weight, beta: np.ndarray) -> None:
        """Proposition 1's recurrence for a K > 1 weight, tied to a positive envelope."""
        K, sigma = weight.order, weight.decay_rate
        if sigma <= 1e-12:
            raise DensnavError(
                f"objective weight {weight.to_dict()}: does not decay; the LP needs decaying "
                "weights (exp_cos, exp_sin, ...). Non-decaying sin/cos weights are solved in the "
                "paper's linear-feedback form (synthesis.examples.example1)")
        self.relaxation = True
        env = self.envelope(sigma)
        C = weight.envelope_constants()
        wk = weight.derivatives_at_zero()
        a = weight.coefficients
        chain = [self.add_density(f"chain[{g}].rho{k}", "chain", 0.0, positive=False)
                 for k in range(K)]
        for k in range(K):
            terms_k = self.generator_terms(chain[k])
            if k < K - 1:
                terms_k[chain[k + 1].name] = terms_k.get(chain[k + 1].name, 0) + self.M
            else:
                for kk in range(K):
                    terms_k[chain[kk].name] = terms_k.get(chain[kk].name, 0) + a[kk] * self.M
            self.lp.add_rows("eq", f"recurrence chain[{g}] k={k}", terms_k, -wk[k] * self.d,
                             hint="Proposition 1 recurrence")
            self.chains.append((chain[k], float(C[k]), env))
        self.lp.set_objective(chain[0].name, beta)
        self.notes.append(
            f"objective group {g} (weight {weight.to_dict()}, K = {K}) uses Proposition 1's "
            f"recurrence with one rho_bar per density: the paper's relaxation (upper bound on "
            f"what one feedback achieves); chain tied to the positive envelope {env.name}")

    def certificate(self) -> None:
        """The paper's stability certificate rho' (``A rho' = -delta_0`` on X minus x_e)."""
        cert = self.add_density("certificate", "certificate", 0.0)
        psi_e = self.dictionary.eval(self.problem.equilibrium[None, :])[0]
        self.lp.add_rows("eq", "weak form certificate", self.generator_terms(cert),
                         -(self.d - psi_e * self.problem.initial.mass),
                         hint="A rho' = -delta_0 (stability certificate)")
        self.notes.append(
            "stability certificate rho' included with its own rho_bar (relaxation: it "
            "certifies a stabilising feedback but does not bind the objective's; no control "
            "bound and only the weak zero-flux condition on it: with either pointwise "
            "constraint it is infeasible for legendre:4/8 (measured))")

    # --- pointwise rows
    def collocation(self, grid: int | None) -> np.ndarray:
        """The positivity / control-bound grid; a hard region too small to hold any grid point
        gets a few points of its own."""
        problem = self.problem
        P = int(grid or problem.synthesis.get("grid")
                or default_grid_size(problem.n_dims, self.D))
        G = problem.box.grid(P)
        extra = [r.points(problem.box, 3) for r in problem.unsafe
                 if r.gamma == 0 and not np.any(r.contains(G, r.margin))]
        self.grid_per_axis = P
        return np.concatenate([G] + extra) if extra else G

    def face_points(self, boundary: int | None, enabled: bool
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Face points, normals and, when the no-outflow rows are imposed, the fluxes
        ``f_j . n`` (B, m+1) at the points where some field crosses the face, and Psi there."""
        problem, P = self.problem, self.grid_per_axis
        n = problem.n_dims
        nb = int(boundary or problem.synthesis.get("boundary_points") or (2 * P if n == 2 else P))
        Xb, Nb = boundary_points(problem.box, nb)
        if not enabled:
            return Xb, Nb, None, None
        Fb = _fields_at(self.operators, Xb, self.dictionary, self.quad, self.W, self.M)
        flux = np.einsum("bjn,bn->bj", Fb, Nb)  # (B, m+1): f_j . n
        keep = np.any(np.abs(flux) > 1e-12, axis=1)
        Xb, Nb, flux = Xb[keep], Nb[keep], flux[keep]
        if not callable(getattr(self.operators, "fields", None)):
            self.notes.append("boundary no-outflow uses fields read off the weak form "
                              "(projection)")
        return Xb, Nb, flux, self.dictionary.eval(Xb)

    def control_bound(self, blk: DensityBlock, Phi: sp.csr_matrix, split: bool) -> None:
        """``|rho_bar_j| <= u_max_j rho`` on the grid (split: through s_j^+- >= 0)."""
        zero = np.zeros(Phi.shape[0])
        for j in range(self.m):
            hint = f"|u_{j}| <= u_max"
            if split:
                eye = sp.identity(self.D, format="csr")
                for sign, tag in ((1.0, "+"), (-1.0, "-")):
                    aux = f"{blk.name}.s{j}{tag}"  # u_max rho +/- rho_bar_j, >= 0 on the grid
                    self.lp.add_definition(aux, self.D,
                                           {blk.name: self.u_max[j] * eye, blk.bar(j): sign * eye},
                                           group=f"control bound {blk.name} u{j}{tag} split",
                                           hint=hint)
                    self.lp.add_rows("ub", f"control bound {blk.name} u{j}{tag}", {aux: -Phi},
                                     zero, hint=hint)
                continue
            self.lp.add_rows("ub", f"control bound {blk.name} u{j}",
                             {blk.bar(j): Phi, blk.name: -self.u_max[j] * Phi}, zero, hint=hint)
            self.lp.add_rows("ub", f"control bound {blk.name} u{j}-",
                             {blk.bar(j): -Phi, blk.name: -self.u_max[j] * Phi}, zero, hint=hint)

    def pointwise(self, G: np.ndarray, faces: tuple, split: bool, boundary_flux: str) -> None:
        """Positivity, control bound and no-outflow on every positive density; the chains'
        envelope bounds."""
        Phi = sp.csr_matrix(self.dictionary.eval(G))
        zero = np.zeros(G.shape[0])
        Xb, _, flux, Phib = faces
        for blk in self.densities:
            if not blk.positive:
                continue
            if self.m == 0:  # with inputs, |rho_bar_j| <= u_max rho already implies rho >= 0
                self.lp.add_rows("ub", f"positivity {blk.name}", {blk.name: -Phi}, zero,
                                 hint="rho >= 0 on the grid")
            if blk.role == "certificate":
                # no control bound: a bounded-speed flow cannot carry the mass into the point
                # x_e with a bounded density (rho' ~ 1/|x - x_e| there); with the bound the
                # certificate is infeasible in every finite dictionary (measured). Positivity.
                self.lp.add_rows("ub", f"positivity {blk.name}", {blk.name: -Phi}, zero,
                                 hint="rho' >= 0 on the grid")
                continue
            self.control_bound(blk, Phi, split)
            if flux is not None and Xb.shape[0]:
                terms = {blk.name: Phib * flux[:, :1]}
                for j in range(self.m):
                    terms[blk.bar(j)] = Phib * flux[:, j + 1: j + 2]
                kind, what = (("eq", "zero normal flux") if boundary_flux == "zero"
                              else ("ub", "no-outflow"))
                self.lp.add_rows(kind, f"no outflow {blk.name}", terms, np.zeros(Xb.shape[0]),
                                 hint=f"pointwise {what} on the faces of the domain")
        for chain_blk, Ck, env in self.chains:
            for sign in (1.0, -1.0):
                self.lp.add_rows("ub", f"envelope {chain_blk.name} {sign:+g}",
                                 {chain_blk.name: sign * Phi, env.name: -Ck * Phi}, zero,
                                 hint="|rho_k| <= C_k r_sigma")
                for j in range(self.m):
                    self.lp.add_rows("ub", f"envelope {chain_blk.bar(j)} {sign:+g}",
                                     {chain_blk.bar(j): sign * Phi,
                                      env.name: -Ck * self.u_max[j] * Phi},
                                     zero, hint="|rho_bar_k| <= u_max C_k r_sigma")

    def safety(self, G: np.ndarray) -> None:
        """Eq. (9): ``int_{X_a} rho <= gamma``, and rho = 0 on grid points of X_a if gamma = 0."""
        box = self.problem.box
        for reg in self.problem.unsafe:
            rq = reg.quadrature(box)
            s_a = (rq.integrate(self.dictionary.eval(rq.points)) if rq.points.shape[0]
                   else np.zeros(self.D))
            hint = (f"safety of {reg.name!r}: gamma = {reg.gamma:g} may be too small for the "
                    f"obstacle (or delta_0 overlaps it)")
            for blk in self.densities:
                if not blk.positive:
                    continue
                self.lp.add_rows("ub", f"safety {reg.name}", {blk.name: s_a[None, :]},
                                 [reg.gamma], hint=hint)
                if reg.gamma == 0:
                    inside = G[reg.contains(G, reg.margin)]
                    if inside.shape[0]:
                        self.lp.add_rows("eq", f"safety {reg.name}",
                                         {blk.name: self.dictionary.eval(inside)},
                                         np.zeros(inside.shape[0]), hint=hint)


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
    """Assemble the weak-form LP (see the module docstring and ``docs/program.md``).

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
        Impose pointwise no-outflow on the faces (without it densities leak).
    boundary_flux
        ``"outflow"`` (default, no outflow): rho f.n <= 0 at the face points; ``"zero"``:
        rho f.n = 0 (nothing enters from outside either; tighter for high-degree polynomials,
        nearly dependent equality rows for RBFs: ``docs/program.md``).
    split_bounds
        Write the control bound through auxiliary densities s_j^+- = u_max_j rho +- rho_bar_j
        (coefficient identities) with s_j^+- >= 0 on the grid: the same feasible set, half the
        nonzeros, and a KKT system that interior-point solvers factor faster (Clarabel).
    """
    t0 = time.perf_counter()
    if boundary_flux not in ("zero", "outflow"):
        raise DensnavError(f"boundary_flux must be 'zero' or 'outflow', got {boundary_flux!r}")
    _check_fit(problem, operators, dictionary)
    b = _Builder(problem, operators, dictionary, quadrature_nodes)
    b.objective()
    controller_densities = [blk.name for blk in b.densities if blk.role == "objective"]
    if certificate is None:
        certificate = problem.stabilization.get("kind", "none") == "certificate" or bool(
            problem.synthesis.get("certificate", False))
    if certificate:
        b.certificate()
    G = b.collocation(grid)
    faces = b.face_points(boundary, boundary_constraint)
    b.pointwise(G, faces, split_bounds, boundary_flux)
    b.safety(G)
    return NavigationProgram(
        lp=b.lp, problem=problem, dictionary=dictionary, quad=b.quad, W=b.W, M=b.M, d=b.d,
        grid=G, boundary_points=faces[0], boundary_normals=faces[1], u_max=b.u_max,
        densities=b.densities, controller_densities=controller_densities,
        relaxation=b.relaxation, notes=b.notes, build_seconds=time.perf_counter() - t0)
