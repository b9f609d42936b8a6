"""Control-affine generator operators in the weak form synthesis consumes.

Synthesis needs, for a dictionary Psi on the box and every vector field f_j of
``x' = f_0(x) + sum_j f_j(x) u_j``, the weak-form matrix

    W_j[i, k] = int_X (grad psi_i . f_j) psi_k dx        (j = 0 drift, j = 1..m inputs),

so that for rho = c^T Psi with zero boundary flux, int psi_i (A_{f_j} rho) dx = (W_j c)_i.
Anything with a ``weak_form(dictionary, quadrature) -> (m + 1, D, D)`` method and ``n_dims`` /
``n_inputs`` attributes is an operator source (:class:`GeneratorOperators`): analytic vector
fields (model-based mode), vector fields regressed from data, or projected EDMD generators
(``W_j = L_j M``, valid only on the dictionary they were estimated on).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.flows import FlowField, River, Vortex, parse_flow
from estimation.dictionaries import Dictionary
from estimation.quadrature import Quadrature


@runtime_checkable
class GeneratorOperators(Protocol):
    """Source of weak-form generator matrices (see the module docstring)."""

    n_dims: int
    n_inputs: int

    def weak_form(self, dictionary: Dictionary, quad: Quadrature) -> np.ndarray: ...


def weak_form_from_fields(
    fields: np.ndarray, dictionary: Dictionary, quad: Quadrature
) -> np.ndarray:
    """``W_j[i, k] = int (grad psi_i . f_j) psi_k`` from fields sampled at the quadrature nodes.

    Parameters
    ----------
    fields
        (Q, m + 1, n) values of f_0..f_m at ``quad.points``.
    """
    P = dictionary.eval(quad.points)  # (Q, D)
    G = dictionary.grad(quad.points)  # (Q, D, n)
    Lpsi = np.einsum("qin,qjn->jqi", G, fields)  # (m+1, Q, D): (grad psi_i . f_j)(x_q)
    return np.einsum("jqi,q,qk->jik", Lpsi, quad.weights, P, optimize=True)


class VectorFieldOperators:
    """Operators of known (or separately estimated) vector fields ``fields(X) -> (N, m+1, n)``.

    Parameters
    ----------
    fields
        Callable returning f_0..f_m at the rows of X.
    n_dims, n_inputs
        State and input dimensions.
    name
        Label recorded in artifacts (e.g. ``"analytic:single-integrator"``).
    """

    def __init__(
        self,
        fields: Callable[[np.ndarray], np.ndarray],
        n_dims: int,
        n_inputs: int,
        name: str = "vector-fields",
    ) -> None:
        self.fields = fields
        self.n_dims = int(n_dims)
        self.n_inputs = int(n_inputs)
        self.name = name

    def weak_form(self, dictionary: Dictionary, quad: Quadrature) -> np.ndarray:
        if dictionary.n_dims != self.n_dims:
            raise DensnavError(
                f"{self.name}: state dimension {self.n_dims} does not match the dictionary "
                f"{dictionary.spec} (dimension {dictionary.n_dims})"
            )
        F = np.asarray(self.fields(quad.points))
        if F.shape != (quad.points.shape[0], self.n_inputs + 1, self.n_dims):
            raise DensnavError(f"{self.name}: fields returned shape {F.shape}")
        return weak_form_from_fields(F, dictionary, quad)


def single_integrator(n: int = 2) -> VectorFieldOperators:
    """The analytic single integrator ``x' = u``: f_0 = 0, f_j = e_j."""

    def fields(X: np.ndarray) -> np.ndarray:
        F = np.zeros((X.shape[0], n + 1, n))
        F[:, 1:, :] = np.eye(n)
        return F

    return VectorFieldOperators(fields, n, n, name="analytic:single-integrator")


def double_integrator(
    n_pos: int = 2, damping: float = 0.0, mass: float = 1.0
) -> VectorFieldOperators:
    """``q'' = (u - damping q') / mass`` in the state x = (q, q'): 2 n_pos states, n_pos inputs."""

    def fields(X: np.ndarray) -> np.ndarray:
        N = X.shape[0]
        F = np.zeros((N, n_pos + 1, 2 * n_pos))
        F[:, 0, :n_pos] = X[:, n_pos:]
        F[:, 0, n_pos:] = -damping / mass * X[:, n_pos:]
        F[:, 1:, n_pos:] = np.eye(n_pos) / mass
        return F

    return VectorFieldOperators(fields, 2 * n_pos, n_pos, name="analytic:double-integrator")


def flow_operators(field: FlowField) -> VectorFieldOperators:
    """The robot in a flow, ``x' = w(x) + u``: f_0 = w (the current), f_j = e_j (2-D)."""

    def fields(X: np.ndarray) -> np.ndarray:
        F = np.zeros((X.shape[0], 3, 2))
        F[:, 0, :] = field.velocity(X)
        F[:, 1:, :] = np.eye(2)
        return F

    return VectorFieldOperators(fields, 2, 2, name=f"analytic:flow-{field.spec}")


#: ``analytic:double-integrator:damping=D,mass=M``: the damped double integrator
DOUBLE_INTEGRATOR_PREFIX = "analytic:double-integrator:"

ANALYTIC_MODELS: dict[str, Callable[[], VectorFieldOperators]] = {
    "analytic:single-integrator": single_integrator,
    "analytic:double-integrator": double_integrator,
    "analytic:flow-vortex": lambda: flow_operators(Vortex()),
    "analytic:flow-river": lambda: flow_operators(River()),
}


FLOW_PREFIX = "analytic:flow-"


def analytic_model(name: str) -> VectorFieldOperators:
    """An analytic model by name: a key of :data:`ANALYTIC_MODELS`, or
    ``analytic:flow-SPEC`` for any current (``SPEC`` as in :func:`densnav_data.flows.parse_flow`,
    e.g. ``analytic:flow-vortex:strength=1.5,core=0.4``).

    Raises
    ------
    DensnavError
        An unknown name or a bad flow spec.
    """
    if name in ANALYTIC_MODELS:
        return ANALYTIC_MODELS[name]()
    if name.startswith(DOUBLE_INTEGRATOR_PREFIX):
        ops = double_integrator(**_parameters(name, name[len(DOUBLE_INTEGRATOR_PREFIX):],
                                              {"damping", "mass"}))
        ops.name = name
        return ops
    if name.startswith(FLOW_PREFIX):
        return flow_operators(parse_flow(name[len(FLOW_PREFIX):]))
    raise DensnavError(
        f"unknown analytic model {name!r}; known: {sorted(ANALYTIC_MODELS)}, "
        f"{DOUBLE_INTEGRATOR_PREFIX}damping=D,mass=M or {FLOW_PREFIX}SPEC"
    )


def _parameters(name: str, spec: str, keys: set[str]) -> dict[str, float]:
    """``key=value,...`` of an analytic model's name as floats (only ``keys``; mass > 0)."""
    out: dict[str, float] = {}
    for item in filter(None, spec.split(",")):
        key, eq, value = item.partition("=")
        try:
            if not eq or key not in keys:
                raise ValueError
            out[key] = float(value)
            if not np.isfinite(out[key]) or (key == "mass" and out[key] <= 0):
                raise ValueError
        except ValueError:
            raise DensnavError(f"analytic model {name!r}: {item!r} is not one of "
                               f"{', '.join(sorted(k + '=NUMBER' for k in keys))} "
                               "(finite; mass > 0)") from None
    return out
