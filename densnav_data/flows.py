"""Position-dependent currents w(x) in the plane: the flow fields of the robot in a flow.

A flow field is pure data plus a closed form, shared by the simulation (``sim.flow`` pushes the
MuJoCo robot with it) and the estimation (``estimation.operators.flow_operators``, the analytic
model ``x' = w(x) + u``), which must not import each other. Fields act on the first two state
columns (the planar position) and return velocities (m/s) as rows ``(N, 2)``.

Kinds (spec strings ``KIND`` or ``KIND:name=value,...``):

* ``vortex``: solid-body rotation with a Gaussian core,
  ``w(x) = strength exp(-r^2 / (2 core^2)) (-(y - cy), x - cx)``, r = |x - c|; rotation rate
  ``strength`` (rad/s) at the centre, peak speed ``strength core e^{-1/2}`` at r = core
  (defaults strength 2, core 0.5, centre (0, 0): 0.61 m/s). Not a polynomial.
* ``river``: a channel with a parabolic (Poiseuille) profile along x,
  ``w(x) = (speed (1 - ((y - y0) / half_width)^2)_+, 0)`` (defaults speed 0.6, half_width 1,
  y0 = 0): a quadratic in the channel.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, ClassVar

import numpy as np

from densnav_data.errors import DensnavError


def _positions(X: np.ndarray, who: str) -> tuple[np.ndarray, np.ndarray]:
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] < 2:
        raise DensnavError(f"{who}: states must be rows (N, >= 2), got shape {X.shape}")
    return X[:, 0], X[:, 1]


#: the flow fields by kind (each registers itself when it is defined)
FLOWS: dict[str, type[FlowField]] = {}


@dataclass(frozen=True)
class FlowField:
    """Base of the flow fields: ``velocity(X) -> (N, 2)``, ``jacobian(X) -> (N, 2, 2)``.

    A field is a frozen dataclass of its parameters, defined as
    ``class Kind(FlowField, kind="name", positive="parameter")``: ``kind`` names it in a spec
    and in :data:`FLOWS`, ``positive`` is the parameter that must be > 0 (a length scale);
    every parameter must be finite.
    """

    kind: ClassVar[str] = ""
    positive: ClassVar[str] = ""

    def __init_subclass__(cls, kind: str, positive: str, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.kind, cls.positive = kind, positive
        FLOWS[kind] = cls

    def __post_init__(self) -> None:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        if not all(np.isfinite(v) for k, v in values.items() if k != self.positive):
            raise DensnavError(f"{self.kind}: parameters must be finite, got {self}")
        scale = values.get(self.positive)
        if scale is not None and not (np.isfinite(scale) and scale > 0):
            raise DensnavError(f"{self.kind}: {self.positive} must be a finite number > 0, "
                               f"got {scale!r}")

    def velocity(self, X: np.ndarray) -> np.ndarray:
        """Current w at the rows of X (positions in the first two columns), (N, 2)."""
        raise NotImplementedError

    def jacobian(self, X: np.ndarray) -> np.ndarray:
        """Jacobian ``J[k, a, b] = d w_a / d x_b`` at the rows of X, (N, 2, 2)."""
        raise NotImplementedError

    def __call__(self, X: np.ndarray) -> np.ndarray:
        return self.velocity(X)

    @property
    def spec(self) -> str:
        """Spec string that :func:`parse_flow` turns back into this field."""
        args = ",".join(f"{f.name}={getattr(self, f.name):g}" for f in fields(self))
        return f"{self.kind}:{args}"

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (inverse :func:`flow_from_dict`)."""
        return {"kind": self.kind} | asdict(self)


@dataclass(frozen=True)
class Vortex(FlowField, kind="vortex", positive="core"):
    """Gaussian-core vortex (see the module docstring)."""

    strength: float = 2.0
    core: float = 0.5
    cx: float = 0.0
    cy: float = 0.0

    def _parts(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x, y = _positions(X, "vortex")
        dx, dy = x - self.cx, y - self.cy
        g = self.strength * np.exp(-(dx * dx + dy * dy) / (2.0 * self.core**2))
        return dx, dy, g

    def velocity(self, X: np.ndarray) -> np.ndarray:
        dx, dy, g = self._parts(X)
        return np.stack([-g * dy, g * dx], axis=1)

    def jacobian(self, X: np.ndarray) -> np.ndarray:
        dx, dy, g = self._parts(X)
        s = 1.0 / self.core**2  # d g / d x_b = -g s dx_b
        J = np.empty((dx.size, 2, 2))
        J[:, 0, 0] = g * s * dy * dx
        J[:, 0, 1] = -g + g * s * dy * dy
        J[:, 1, 0] = g - g * s * dx * dx
        J[:, 1, 1] = -g * s * dx * dy
        return J

    @property
    def peak_speed(self) -> float:
        """Largest |w| (at r = core)."""
        return float(abs(self.strength) * self.core * np.exp(-0.5))


@dataclass(frozen=True)
class River(FlowField, kind="river", positive="half_width"):
    """Parabolic channel flow along x (see the module docstring)."""

    speed: float = 0.6
    half_width: float = 1.0
    y0: float = 0.0

    def velocity(self, X: np.ndarray) -> np.ndarray:
        _, y = _positions(X, "river")
        s = (y - self.y0) / self.half_width
        return np.stack([self.speed * np.maximum(1.0 - s * s, 0.0), np.zeros_like(y)], axis=1)

    def jacobian(self, X: np.ndarray) -> np.ndarray:
        _, y = _positions(X, "river")
        s = (y - self.y0) / self.half_width
        J = np.zeros((y.size, 2, 2))
        J[:, 0, 1] = np.where(np.abs(s) < 1.0, -2.0 * self.speed * s / self.half_width, 0.0)
        return J

    @property
    def peak_speed(self) -> float:
        """Largest |w| (on the centre line)."""
        return float(abs(self.speed))


def parse_flow(spec: str) -> FlowField:
    """A field from ``KIND`` or ``KIND:name=value,...`` (e.g. ``vortex:strength=1.5,core=0.4``).

    Raises
    ------
    DensnavError
        Unknown kind or parameter, or a value that is not a number.
    """
    kind, _, rest = str(spec).strip().partition(":")
    cls = FLOWS.get(kind)
    if cls is None:
        raise DensnavError(f"flow {spec!r}: kind must be one of {', '.join(FLOWS)}, got {kind!r}")
    names = [f.name for f in fields(cls)]
    values: dict[str, float] = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, val = item.partition("=")
        if not eq or key.strip() not in names:
            raise DensnavError(
                f"flow {spec!r}: expected name=value with name in {', '.join(names)}, got {item!r}"
            )
        try:
            values[key.strip()] = float(val)
        except ValueError as exc:
            raise DensnavError(
                f"flow {spec!r}: {key.strip()} must be a number, got {val!r}"
            ) from exc
    return cls(**values)


def flow_from_dict(d: dict[str, Any]) -> FlowField:
    """Inverse of :meth:`FlowField.to_dict`."""
    if not isinstance(d, dict) or d.get("kind") not in FLOWS:
        raise DensnavError(f"flow: expected a dict with kind in {', '.join(FLOWS)}, got {d!r}")
    cls = FLOWS[d["kind"]]
    names = {f.name for f in fields(cls)}
    return cls(**{k: float(v) for k, v in d.items() if k in names})
