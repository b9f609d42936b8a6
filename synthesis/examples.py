"""The paper's Example 1 in its linear-feedback form u = H x, solved by coefficient matching.

Example 1: x' = u on D = [-1, 1]^2, delta_0 = (1 - ||x||^2 / 2)^4, objective
``int_0^inf int_D [x1 x2 sin(omega_1 t) + (1 - ||x||^2) cos(omega_2 t)](phi_t(x)) delta_0 dx dt``
(b = [x1 x2, 1 - ||x||^2] as the paper writes b; its printed integrand is garbled).

With u = H x the closed loop is linear and A rho = -div(rho H x) = -tr(H) rho - grad rho . H x
maps polynomials of degree <= 8 to themselves, so Theorem 1's equalities hold exactly in
monomial coefficients (the paper's "coefficient matching"). Proposition 1's recurrence for
w'' = -omega^2 w gives

    sin(omega t):  (A^2 + omega^2) rho_1 = omega delta_0
    cos(omega t):  (A^2 + omega^2) rho_2 = -A delta_0

(the paper prints v = [omega_1; A] delta_0; the sign of the second entry follows from
w(0) = 1, w'(0) = 0 in (12): check with the scalar decay A = -a, rho = a / (a^2 + omega^2)).
The certificate A rho' = -delta_0 is solvable for every Hurwitz H. The objective is
J(H) = int_D b_1 rho_1 + b_2 rho_2, searched over the 4 entries of H (Nelder-Mead from several
starts, |H_ij| <= h_max, and the symmetric part of H <= -margin: a contraction, hence
Hurwitz; see :func:`example1` for why plain Hurwitz is not enough).

omega_1 and omega_2 are not given in the paper; we use omega_1 = omega_2 = 100 rad/s
(OMEGA_DEFAULT), the time scale at which the paper's H (entries ~ 100) acts; see
:func:`example1` to vary them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.optimize

from estimation.dictionaries import total_degree_indices

PAPER_H = np.array([[-93.25, -278.88], [74.69, -146.77]])
OMEGA_DEFAULT = (1.0, 2.0)
MARGIN_DEFAULT = 1.0
DEGREE = 8


def _index_map(idx: np.ndarray) -> dict[tuple[int, ...], int]:
    return {tuple(int(v) for v in a): k for k, a in enumerate(idx)}


def generator_matrix(H: np.ndarray, degree: int = DEGREE) -> np.ndarray:
    """A (D, D) on monomial coefficients of degree <= ``degree`` for the field f(x) = H x."""
    H = np.asarray(H, dtype=float)
    n = H.shape[0]
    idx = total_degree_indices(n, degree)
    pos = _index_map(idx)
    D = idx.shape[0]
    A = -np.trace(H) * np.eye(D)
    for col, a in enumerate(idx):
        for k in range(n):
            if a[k] == 0:
                continue
            for l in range(n):
                b = a.copy()
                b[k] -= 1
                b[l] += 1
                A[pos[tuple(int(v) for v in b)], col] -= H[k, l] * a[k]
    return A


def monomial_coefficients(fun, n: int = 2, degree: int = DEGREE, seed: int = 0) -> np.ndarray:
    """Coefficients of a polynomial of degree <= ``degree`` by exact interpolation (lstsq)."""
    idx = total_degree_indices(n, degree)
    X = np.random.default_rng(seed).uniform(-1, 1, (3 * idx.shape[0], n))
    V = np.prod(X[:, None, :] ** idx[None, :, :], axis=2)
    return np.linalg.lstsq(V, fun(X), rcond=None)[0]


def box_moments(n: int = 2, degree: int = DEGREE + 2) -> tuple[np.ndarray, np.ndarray]:
    """Multi-indices and int_{[-1,1]^n} x^a dx for total degree <= ``degree``."""
    idx = total_degree_indices(n, degree)
    mom = np.prod(np.where(idx % 2 == 0, 2.0 / (idx + 1.0), 0.0), axis=1)
    return idx, mom


def _delta0(X: np.ndarray) -> np.ndarray:
    return (1.0 - np.sum(X**2, axis=1) / 2.0) ** 4


@dataclass
class Example1Result:
    """Outcome of :func:`example1`."""

    H: np.ndarray
    objective: float
    hurwitz: bool
    eigenvalues: np.ndarray
    objective_paper_H: float
    paper_H_hurwitz: bool
    omega: tuple[float, float]
    residual: float
    history: list[tuple[float, list[list[float]]]] = field(default_factory=list)

    def summary(self) -> dict:
        return {"H": self.H.round(3).tolist(), "objective": self.objective,
                "hurwitz": self.hurwitz, "eigenvalues": [complex(e) for e in self.eigenvalues],
                "objective_paper_H": self.objective_paper_H,
                "paper_H_hurwitz": self.paper_H_hurwitz, "omega": list(self.omega),
                "residual": self.residual}


class Example1:
    """J(H) for the paper's Example 1 by exact coefficient matching (see the module docstring)."""

    def __init__(self, omega: tuple[float, float] = OMEGA_DEFAULT, degree: int = DEGREE) -> None:
        self.omega = (float(omega[0]), float(omega[1]))
        self.degree = degree
        self.idx = total_degree_indices(2, degree)
        self.d0 = monomial_coefficients(_delta0, 2, degree)
        midx, mom = box_moments(2, degree + 2)
        mpos = _index_map(midx)

        def weights_of(b_terms):
            # int_D b(x) x^a dx for every monomial a of rho
            out = np.zeros(self.idx.shape[0])
            for coef, p in b_terms:
                for k, a in enumerate(self.idx):
                    out[k] += coef * mom[mpos[tuple(int(v) for v in a + np.asarray(p))]]
            return out

        self.beta1 = weights_of([(1.0, (1, 1))])
        self.beta2 = weights_of([(1.0, (0, 0)), (-1.0, (2, 0)), (-1.0, (0, 2))])

    def densities(self, H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rho_1, rho_2, rho') monomial coefficients for u = H x."""
        A = generator_matrix(H, self.degree)
        I = np.eye(A.shape[0])
        w1, w2 = self.omega
        A2 = A @ A
        rho1 = np.linalg.solve(A2 + w1**2 * I, w1 * self.d0)
        rho2 = np.linalg.solve(A2 + w2**2 * I, -A @ self.d0)
        cert = np.linalg.solve(A, -self.d0)
        return rho1, rho2, cert

    def objective(self, H: np.ndarray) -> float:
        """J(H) = int_D b_1 rho_1 + b_2 rho_2."""
        rho1, rho2, _ = self.densities(np.asarray(H, dtype=float).reshape(2, 2))
        return float(self.beta1 @ rho1 + self.beta2 @ rho2)

    def residual(self, H: np.ndarray) -> float:
        """max |C^T rho - v| over the coefficients (exactness of the matching)."""
        A = generator_matrix(H, self.degree)
        rho1, rho2, cert = self.densities(H)
        w1, w2 = self.omega
        r = [A @ A @ rho1 + w1**2 * rho1 - w1 * self.d0,
             A @ A @ rho2 + w2**2 * rho2 + A @ self.d0, A @ cert + self.d0]
        return float(max(np.max(np.abs(v)) for v in r))


def is_hurwitz(H: np.ndarray) -> bool:
    return bool(np.max(np.linalg.eigvals(np.asarray(H, dtype=float)).real) < 0)


def example1(omega: tuple[float, float] = OMEGA_DEFAULT, *, h_max: float = 300.0,
             margin: float = MARGIN_DEFAULT, n_starts: int = 8, seed: int = 0) -> Example1Result:
    """Search u = H x for Example 1 (Hurwitz, |H_ij| <= h_max) maximising J(H).

    Parameters
    ----------
    omega
        (omega_1, omega_2); the paper omits them.
    h_max
        Bound on the entries of H (the paper's H has entries up to ~279).
    margin
        Required contraction: the largest eigenvalue of (H + H^T) / 2 is <= -margin, so
        ||x(t)|| decreases (V = ||x||^2 is a Lyapunov function, H is Hurwitz). Hurwitz alone
        is not enough: the supremum is then infinite (lightly damped or highly non-normal H
        make A^2 + omega^2 nearly singular / transiently huge; measured J ~ 1e12 with a
        meaningless residual). The paper's H satisfies it (eigenvalues of its symmetric part
        are about -29 and -451).
    n_starts
        Nelder-Mead starts: the paper's H plus random Hurwitz matrices.
    seed
        Seed of the random starts.
    """
    ex = Example1(omega)

    def loss(h: np.ndarray) -> float:
        H = h.reshape(2, 2)
        if np.max(np.abs(h)) > h_max:
            return 1e6 + float(np.max(np.abs(h)))
        contraction = np.max(np.linalg.eigvalsh(0.5 * (H + H.T)))
        if contraction > -margin:
            return 1e6 + float(contraction)
        return -ex.objective(H)

    rng = np.random.default_rng(seed)
    starts = [PAPER_H.ravel()]
    while len(starts) < n_starts:
        h = rng.uniform(-h_max, h_max, 4) * rng.uniform(0.05, 1.0)
        if np.max(np.linalg.eigvalsh(0.5 * (h.reshape(2, 2) + h.reshape(2, 2).T))) < -margin:
            starts.append(h)
    best, history = None, []
    for h0 in starts:
        res = scipy.optimize.minimize(loss, h0, method="Nelder-Mead",
                                      options={"xatol": 1e-4, "fatol": 1e-10, "maxiter": 4000})
        history.append((float(-res.fun), res.x.reshape(2, 2).round(3).tolist()))
        if best is None or res.fun < best.fun:
            best = res
    H = best.x.reshape(2, 2)
    return Example1Result(
        H=H, objective=ex.objective(H), hurwitz=is_hurwitz(H), eigenvalues=np.linalg.eigvals(H),
        objective_paper_H=ex.objective(PAPER_H), paper_H_hurwitz=is_hurwitz(PAPER_H),
        omega=ex.omega, residual=ex.residual(H), history=history)


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(example1().summary(), default=str, indent=1))
