"""How a robot's inputs act: the robot kind, the input bound u_max and saturation.

Three kinds (``docs/architecture.md``, problem files: ``robot`` and ``robot_kind``):

* ``velocity``: the state is the position q (n = p) and the input moves it, x' ~ u (m = p);
* ``force``: the state is x = (q, q') (n = 2 p) and the input is a force on q (m = p);
* ``flow``: the velocity robot carried by a position-dependent current w (the built-in
  ``flow`` / ``flow:SPEC``, :mod:`densnav_data.flows`): x' = w(x) + u (n = m = p = 2).

A problem states its kind (built-in robots imply theirs); the kind gives the number of position
coordinates and of inputs, so u_max is normalised once, on the problem, to an (m,) array
(:func:`u_max_array`), and every policy saturates with :func:`saturate`. The kind also gives
the robot's analytic model: :func:`analytic_operators` for a problem, :func:`analytic_for_robot`
for a robot's description (a dataset's ``robot`` attribute); a recorded description's kind is
:func:`kind_of_description`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.flows import flow_from_dict, parse_flow
from estimation.operators import (
    VectorFieldOperators,
    double_integrator,
    flow_operators,
    single_integrator,
)
from sim.robots import builtin_name, load_robot


@dataclass(frozen=True)
class RobotKind:
    """A robot kind: ``order`` = how many derivatives of the position the state holds;
    ``current``: the robot moves with a current, x' = w(x) + u, rather than x' = u."""

    name: str
    order: int
    current: bool = False

    @property
    def single_integrator(self) -> bool:
        """Whether the kind's model is x' = u (the velocity robot; not in a current)."""
        return self.order == 1 and not self.current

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
                                     "force": RobotKind("force", 2),
                                     "flow": RobotKind("flow", 1, current=True)}
#: the kind of each built-in robot (``sim/models``; ``flow:SPEC`` is the built-in ``flow``)
BUILTIN_ROBOTS: dict[str, str] = {"velocity": "velocity", "force": "force", "flow": "flow"}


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
    builtin = BUILTIN_ROBOTS.get(builtin_name(robot) or "")
    if builtin == "flow" and robot != "flow":
        try:
            parse_flow(robot.partition(":")[2])
        except DensnavError as exc:
            raise DensnavError(f"{where}: robot {robot!r}: {exc}") from None
    if declared is None:
        if builtin is None:
            plain = sorted(name for name, k in ROBOT_KINDS.items() if not k.current)
            raise DensnavError(f"{where}: robot {robot!r} is not built in; state its robot_kind "
                               f"({' or '.join(plain)})")
        return ROBOT_KINDS[builtin]
    kind = robot_kind(declared)
    if builtin is None and kind.current:
        raise DensnavError(f"{where}: robot_kind {declared!r} is the built-in robot in a current "
                           f"(robot = \"flow\" or \"flow:SPEC\"), not {robot!r}")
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
    velocity robot; x' = w(x) + u with the current of its name for a robot in a flow
    (``flow:SPEC``); for a force robot the double integrator with the damping and mass of its
    MJCF (``dof_damping[0]``, ``body_mass[1]``)."""
    kind = problem.robot_kind
    if kind.current:
        return flow_operators(load_robot(problem.robot).flow)
    if kind.order == 1:
        return single_integrator(problem.box.n)
    robot = load_robot(problem.robot)
    damping, mass = float(robot.model.dof_damping[0]), float(robot.model.body_mass[1])
    ops = double_integrator(kind.n_positions(problem.box.n), damping=damping, mass=mass)
    ops.name = damped_name(damping, mass)
    return ops


def damped_name(damping: float, mass: float) -> str:
    """The ``--model`` spelling of the damped double integrator (``analytic_model`` reads it)."""
    return f"analytic:double-integrator:damping={damping:g},mass={mass:g}"


def kind_of_description(robot: dict | None) -> RobotKind | None:
    """The kind of a robot from its description (``Robot.describe()``, as recorded in a
    dataset's ``robot`` attribute), or None when it is none of the kinds: a current makes it a
    ``flow`` robot, a velocity servo with position state a ``velocity`` robot, a full state a
    ``force`` robot; a bare built-in name (no ``state_kind``) is that robot's kind."""
    if not robot:
        return None
    if robot.get("flow"):
        return ROBOT_KINDS["flow"]
    if "state_kind" not in robot:
        builtin = BUILTIN_ROBOTS.get(builtin_name(str(robot.get("name", ""))) or "")
        return ROBOT_KINDS[builtin] if builtin in ("velocity", "force") else None
    if robot["state_kind"] == "position":
        return ROBOT_KINDS["velocity"] if robot.get("time_constant") is not None else None
    return ROBOT_KINDS["force"] if robot["state_kind"] == "full" else None


def analytic_for_robot(robot: dict | None) -> VectorFieldOperators | None:
    """The analytic model of a robot from its description (:func:`kind_of_description`), or
    None when there is none (non-unit gears, or a force robot without equal damping and inertia
    on both axes or without its mass):

    * ``velocity``: the single integrator;
    * ``flow``: :func:`~estimation.operators.flow_operators` of the recorded current;
    * ``force``: the damped double integrator ``q'' = (u - d q') / (mass + armature)``.
    """
    kind = kind_of_description(robot)
    if kind is None or np.any(np.asarray(robot.get("actuator_gear") or [1.0]) != 1.0):
        return None
    if kind.current:
        return flow_operators(flow_from_dict(robot["flow"]))
    if kind.single_integrator:
        return single_integrator(2)
    if robot.get("mass") is None:
        return None
    damping = np.asarray(robot.get("dof_damping") or [], dtype=float)
    armature = np.asarray(robot.get("dof_armature") or [0.0] * damping.size, dtype=float)
    if damping.size == 0 or np.ptp(damping) > 0 or np.ptp(armature) > 0:
        return None
    inertia = float(robot["mass"]) + float(armature[0])
    ops = double_integrator(damping.size, damping=float(damping[0]), mass=inertia)
    ops.name = damped_name(float(damping[0]), inertia)
    return ops
