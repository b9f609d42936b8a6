"""How a robot's inputs act: the robot kind, the input bound u_max and saturation.

Two kinds (``docs/architecture.md``, problem files: ``robot`` and ``robot_kind``):

* ``velocity``: the state is the position q (n = p) and the input moves it, x' ~ u (m = p);
* ``force``: the state is x = (q, q') (n = 2 p) and the input is a force on q (m = p).

A problem states its kind (built-in robots imply theirs); the kind gives the number of position
coordinates and of inputs, so u_max is normalised once, on the problem, to an (m,) array
(:func:`u_max_array`), and every policy saturates with :func:`saturate`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from estimation.operators import VectorFieldOperators, double_integrator, single_integrator
from sim.robots import load_robot


@dataclass(frozen=True)
class RobotKind:
    """A robot kind: ``order`` = how many derivatives of the position the state holds."""

    name: str
    order: int

    def n_positions(self, n_state: int) -> int:
        """Position coordinates p of an n-dimensional state (checked: n = order x p)."""
        if n_state % self.order:
            raise DensnavError(f"robot kind {self.name!r}: a state of dimension {n_state} is not "
                               f"{self.order} x the position dimension")
        return n_state // self.order

    def n_inputs(self, n_state: int) -> int:
        """Inputs m: one per position coordinate, for both kinds."""
        return self.n_positions(n_state)

    def n_state(self, n_positions: int) -> int:
        """State dimension for ``n_positions`` position coordinates."""
        return self.order * int(n_positions)


ROBOT_KINDS: dict[str, RobotKind] = {"velocity": RobotKind("velocity", 1),
                                     "force": RobotKind("force", 2)}
#: the kind of each built-in robot (``sim/models``)
BUILTIN_ROBOTS: dict[str, str] = {"velocity": "velocity", "force": "force"}


def robot_kind(kind: str | RobotKind) -> RobotKind:
    """The :class:`RobotKind` named ``kind`` (a kind passes through)."""
    if isinstance(kind, RobotKind):
        return kind
    try:
        return ROBOT_KINDS[str(kind)]
    except KeyError:
        raise DensnavError(f"robot kind {kind!r} is not one of {sorted(ROBOT_KINDS)}") from None


def kind_of_robot(robot: str, declared: str | None, where: str) -> RobotKind:
    """The kind of ``robot``: a built-in robot's own (``declared``, if given, must agree), else
    the ``declared`` one (required for a user MJCF)."""
    builtin = BUILTIN_ROBOTS.get(robot)
    if declared is None:
        if builtin is None:
            raise DensnavError(f"{where}: robot {robot!r} is not built in; state its robot_kind "
                               f"({' or '.join(sorted(ROBOT_KINDS))})")
        return ROBOT_KINDS[builtin]
    kind = robot_kind(declared)
    if builtin is not None and kind.name != builtin:
        raise DensnavError(f"{where}: robot_kind {declared!r} contradicts the built-in robot "
                           f"{robot!r} (a {builtin} robot)")
    return kind


def u_max_array(value: Any, m: int, where: str) -> np.ndarray:
    """u_max as an (m,) array of positive bounds (a number is broadcast)."""
    u = np.asarray(value, dtype=float).reshape(-1)
    if u.size == 1:
        u = np.full(m, float(u[0]))
    if u.size != m:
        raise DensnavError(f"{where}: u_max has {u.size} entries, the robot has {m} inputs")
    if not np.all(np.isfinite(u)) or np.any(u <= 0):
        raise DensnavError(f"{where}: u_max must be finite and > 0, got {value!r}")
    return u


def saturate(U: np.ndarray, u_max: np.ndarray | float) -> np.ndarray:
    """Componentwise saturation ``clip(U, -u_max, u_max)``; NaN inputs become 0.

    The one saturation of every densnav policy (a law undefined at a point commands nothing).
    """
    return np.nan_to_num(np.clip(U, -u_max, u_max), copy=False, nan=0.0)


def analytic_operators(problem: Any) -> VectorFieldOperators:
    """The model-based operators of the problem's robot: the single integrator x' = u for a
    velocity robot; for a force robot the double integrator with the damping and mass of its
    MJCF (``dof_damping[0]``, ``body_mass[1]``)."""
    kind = problem.robot_kind
    if kind.order == 1:
        return single_integrator(problem.box.n)
    robot = load_robot(problem.robot)
    return double_integrator(kind.n_positions(problem.box.n),
                             damping=float(robot.model.dof_damping[0]),
                             mass=float(robot.model.body_mass[1]))
