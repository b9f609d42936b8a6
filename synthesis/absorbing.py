"""The absorbing neighbourhood N of the equilibrium and the controllers that switch to it.

Inside ``N = {|x - x_e| < radius}`` a local stabiliser ``u = sat(-gain (x - x_e))`` takes over
(the velocity robot, x' ~ u). This module holds what the stabilising mechanisms share
(``docs/stabilization.md``): the set itself (:class:`AbsorbingSet`), the model's vector fields
and their divergence at sample points, the discounted value of the local closed loop entered
at a point (:func:`continuation_value`), the density feedback that switches to the local law
inside N (:class:`StabilizedController`), their artifact (kind ``"stabilized_controller"``) and
the result type of a stabilised synthesis (:class:`StabilizationResult`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from densnav_data.artifact import write_artifact
from densnav_data.errors import DensnavError
from densnav_data.geometry import Ball
from densnav_data.jsonable import jsonable
from densnav_data.provenance import provenance as make_provenance
from estimation.dictionaries import Dictionary, dictionary_from_dict
from estimation.operators import GeneratorOperators
from estimation.quadrature import Quadrature
from synthesis.actuation import saturate
from synthesis.problem import NavigationProblem
from synthesis.rollout import integrate_rk4

STABILIZED_KIND = "stabilized_controller"

__all__ = ["AbsorbingSet", "STABILIZED_KIND", "StabilizationResult", "StabilizedController",
           "check_velocity_model", "continuation_value", "model_divergence", "model_fields",
           "save_stabilized"]


@dataclass
class AbsorbingSet:
    """The open ball ``N = {|x - center| < radius}`` with the local stabiliser used inside it.

    ``local(X) = sat(-gain (x - center))`` needs one input per state with identity input fields
    (the velocity robot; checked by :func:`check_velocity_model`).
    """

    center: np.ndarray
    radius: float
    gain: float
    u_max: np.ndarray

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, dtype=float)
        self.ball = Ball(tuple(self.center), float(self.radius))

    def contains(self, X: np.ndarray) -> np.ndarray:
        """Boolean mask (N,) of the rows of X inside the open ball."""
        return self.ball.interior(X)

    def local(self, X: np.ndarray) -> np.ndarray:
        return saturate(-self.gain * (np.asarray(X) - self.center), self.u_max)

    def quadrature(self, nodes: int) -> Quadrature:
        """Polar Gauss rule on the disk (2-D)."""
        return Quadrature(*self.ball.rule(nodes))

    def circle(self, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points on the boundary, arc-length weights and normals pointing into N."""
        points, weights, outward = self.ball.circle(count)
        return points, weights, -outward

    def to_dict(self) -> dict[str, Any]:
        return {"center": self.center.tolist(), "radius": self.radius, "gain": self.gain,
                "u_max": self.u_max.tolist()}


def model_fields(operators: GeneratorOperators, X: np.ndarray) -> np.ndarray:
    """The fields f_0..f_m at the rows of X, (N, m+1, n); the operators must carry them."""
    fields = getattr(operators, "fields", None)
    if not callable(fields):
        raise DensnavError(
            f"stabilization: operators {getattr(operators, 'name', type(operators).__name__)!r} "
            "carry no vector fields; use an operator model in 'fields' mode")
    return np.asarray(fields(X), dtype=float)


def model_divergence(operators: GeneratorOperators, X: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """div f_j at X, (N, m+1), by central differences of the fields."""
    n = X.shape[1]
    out = 0.0
    for k in range(n):
        e = np.zeros(n)
        e[k] = h
        hi, lo = model_fields(operators, X + e), model_fields(operators, X - e)
        out = out + (hi[:, :, k] - lo[:, :, k]) / (2 * h)
    return np.asarray(out)


def continuation_value(problem: NavigationProblem, operators: GeneratorOperators,
                       nset: AbsorbingSet, S: np.ndarray, rate: float, w0: float,
                       horizon: float | None = None) -> np.ndarray:
    """Discounted objective of the local closed loop entered at the rows of S.

    ``V(s) = w0 int_0^inf e^{-rate t} b(x(t)) dt`` with x(0) = s under the local stabiliser
    (RK4 until the state has settled, then the parked tail exactly).
    """
    t_settle = min(40.0 / nset.gain, horizon or np.inf)
    dt = min(0.02, 0.1 / nset.gain)
    steps = int(np.ceil(t_settle / dt))
    X = integrate_rk4(lambda Y: model_fields(operators, Y), lambda Y, t: nset.local(Y), S, dt,
                      steps)  # (L, T+1, n)
    t = dt * np.arange(steps + 1)
    b = np.sum([term.basis(X.reshape(-1, X.shape[2])) for term in problem.terms], axis=0)
    vals = np.exp(-rate * t)[None, :] * b.reshape(X.shape[0], -1)
    head = np.trapezoid(vals, t, axis=1)
    tail = vals[:, -1] / rate
    return w0 * (head + tail)


def check_velocity_model(operators: GeneratorOperators, problem: NavigationProblem) -> None:
    """Raise unless the model is the velocity robot's x' ~ u within 5 % (the local law's
    premise), checked at 16 sample points of the box."""
    F = model_fields(operators, problem.box.sample(np.random.default_rng(0), 16))
    n = problem.n_dims
    if F.shape[1] - 1 != n or np.abs(F[:, 1:, :] - np.eye(n)[None]).max() > 0.05 \
            or np.abs(F[:, 0, :]).max() > 0.05:
        raise DensnavError(
            "stabilization (absorbing): the local stabiliser u = -gain (x - x_e) needs the "
            "velocity robot (x' ~ u); this model's fields differ by more than 5 %")


def save_stabilized(policy: Any, path: str | Path, overwrite: bool = True) -> Path:
    """Write a stabilised policy (its ``to_dict()``) as an artifact of kind
    ``"stabilized_controller"``; :func:`synthesis.policies.load_policy` reads it back."""
    header = {"policy": policy.to_dict(),
              "provenance": getattr(policy, "provenance", None) or make_provenance()}
    # a policy without a prediction keeps it as "nan" (float() reads it back)
    return write_artifact(path, STABILIZED_KIND, jsonable(header, "string"),
                          {"marker": np.zeros(1)}, overwrite=overwrite)


# ----------------------------------------------------------------------------- controller
class StabilizedController:
    """``u = sat(rho_bar / max(rho, floor))`` outside N, the local stabiliser inside N.

    Parameters
    ----------
    dictionary
        The dictionary of rho and rho_bar.
    rho, rho_bar
        (D,) and (m, D) coefficients.
    u_max
        (m,) bound.
    floor
        Lower bound on rho in the division.
    nset
        The absorbing set (None: plain density feedback).
    """

    def __init__(self, dictionary: Dictionary, rho: np.ndarray, rho_bar: np.ndarray,
                 u_max: np.ndarray, floor: float, nset: AbsorbingSet | None,
                 objective_predicted: float = float("nan"),
                 problem: dict[str, Any] | None = None,
                 provenance: dict[str, Any] | None = None) -> None:
        self.dictionary = dictionary
        self.provenance = dict(provenance or {})  # synthesis settings (operators, solver, ...)
        self.rho = np.asarray(rho, float)
        self.rho_bar = np.asarray(rho_bar, float)
        self.u_max = np.asarray(u_max, float)
        self.floor = float(floor)
        self.nset = nset
        self.objective_predicted = float(objective_predicted)
        self.problem = problem or {}

    def __call__(self, X: np.ndarray, t: float | None = None) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, float))
        P = self.dictionary.eval(X)
        r = np.maximum(P @ self.rho, self.floor)
        U = saturate((P @ self.rho_bar.T) / r[:, None], self.u_max)
        if self.nset is not None:
            inside = self.nset.contains(X)
            if np.any(inside):
                U[inside] = self.nset.local(X[inside])
        return U

    def to_dict(self) -> dict[str, Any]:
        """Self-describing form (dictionary, coefficients, floor, bound, absorbing set)."""
        return {"kind": "stabilized_density_feedback", "dictionary": self.dictionary.to_dict(),
                "rho": self.rho.tolist(), "rho_bar": self.rho_bar.tolist(),
                "u_max": self.u_max.tolist(), "floor": self.floor,
                "absorbing": None if self.nset is None else self.nset.to_dict(),
                "objective_predicted": self.objective_predicted, "problem": self.problem}

    def save(self, path: str | Path, overwrite: bool = True) -> Path:
        """Write the policy artifact (kind ``"stabilized_controller"``)."""
        return save_stabilized(self, path, overwrite)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StabilizedController:
        ns = d.get("absorbing")
        nset = None if ns is None else AbsorbingSet(np.asarray(ns["center"]), ns["radius"],
                                                    ns["gain"], np.asarray(ns["u_max"]))
        return cls(dictionary_from_dict(d["dictionary"]), np.asarray(d["rho"]),
                   np.asarray(d["rho_bar"]), np.asarray(d["u_max"]), d["floor"], nset,
                   d.get("objective_predicted", float("nan")), d.get("problem"))


@dataclass
class StabilizationResult:
    """Outcome of a stabilised synthesis (same reporting fields as ``SynthesisResult``)."""

    status: str
    objective_predicted: float
    controller: Any
    n_variables: int
    n_constraints: int
    build_seconds: float
    solve_seconds: float
    coefficients: dict[str, np.ndarray]
    settings: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """JSON-able summary (the run folder's ``pipeline.json``)."""
        return {k: getattr(self, k) for k in ("status", "objective_predicted", "n_variables",
                                              "n_constraints", "build_seconds",
                                              "solve_seconds")}
