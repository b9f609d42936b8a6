"""Physics resolution of the closed loop: how many physics steps per control period, and why.

Unless told otherwise the loop runs at the robot's own MJCF timestep; one physics step per
control period is used only where a probe measures it exact: 8 open-loop rollouts of 10 periods
(inputs uniform in the ctrlrange) at one step per period and at the robot's timestep are
compared with a 4x finer reference, and one step per period is exact when its deviation is at
most max(1e-6, 2 x the robot timestep's) relative to the domain width. Measured at the 0.1 s
control period: velocity robot 9.6e-8 (its own timestep 6.2e-15): exact, 1 step; force robot
1.9e-2 (7.7e-4): 20 steps; flow robot (vortex) 1.1e-3 (2.8e-6): 20 steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from densnav_data.errors import DensnavError
from sim.batched_robot import BatchedRobot
from sim.flow import FlowForcing


def resolve_substeps(control_dt: float, timestep: float) -> tuple[int, float]:
    """Physics steps per control period and the timestep that makes them fit it exactly."""
    if not (control_dt > 0 and math.isfinite(control_dt)):
        raise DensnavError(f"control_dt must be a positive number, got {control_dt}")
    if not (timestep > 0 and math.isfinite(timestep)):
        raise DensnavError(f"physics timestep must be a positive number, got {timestep}")
    substeps = max(1, round(control_dt / timestep))
    return substeps, control_dt / substeps


EXACT_TOLERANCE = 1e-6  # deviation (relative to the domain width) that counts as exact
_PROBE = {"rollouts": 8, "periods": 10, "refine": 4, "seed": 0}
_RESOLUTIONS: dict[tuple, PhysicsResolution] = {}


@dataclass(frozen=True)
class PhysicsResolution:
    """How the closed loop resolves the physics, and why (recorded in metrics.json).

    Attributes
    ----------
    substeps, timestep
        Physics steps per control period and the timestep they make.
    exact_at_control_dt
        Whether one physics step per control period was measured exact (None: not measured,
        the caller chose the resolution).
    error_at_control_dt, error_at_robot_timestep
        Probe deviations from the refined reference, relative to the domain width.
    reason
        One line saying why.
    """

    substeps: int
    timestep: float
    exact_at_control_dt: bool | None
    error_at_control_dt: float | None
    error_at_robot_timestep: float | None
    reason: str

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _probe(robot, control_dt: float, substeps: list[int]) -> list[np.ndarray]:
    """Open-loop probe rollouts (R, K + 1, n) at each physics resolution in ``substeps``."""
    rng = np.random.default_rng(_PROBE["seed"])
    R, K = _PROBE["rollouts"], _PROBE["periods"]
    X0 = robot.box.sample(rng, R)
    lo, hi = robot.u_min, robot.u_max
    lo, hi = np.where(np.isfinite(lo), lo, -1.0), np.where(np.isfinite(hi), hi, 1.0)
    U = lo + rng.random((K, R, robot.n_inputs)) * (hi - lo)
    forcing = FlowForcing.for_robot(robot) if robot.flow is not None else None
    out = []
    for s in substeps:
        batch = BatchedRobot(robot, R, timestep=control_dt / s)
        batch.set_states(X0)
        X = [batch.states()]
        for k in range(K):
            batch.advance(U[k], s, forcing)
            X.append(batch.states())
        out.append(np.stack(X, axis=1))
    return out


def physics_resolution(robot, control_dt: float) -> PhysicsResolution:
    """The robot's own timestep, unless one physics step per control period is measured exact
    (see the module docstring; the probe runs once per robot model, current and period)."""
    own, dt_own = resolve_substeps(control_dt, robot.timestep)
    key = (robot.model_hash, getattr(robot.flow, "spec", None), robot.state_kind,
           float(control_dt))
    if key in _RESOLUTIONS:
        return _RESOLUTIONS[key]
    if own == 1:
        res = PhysicsResolution(1, dt_own, True, 0.0, 0.0,
                                "the control period is the robot's own timestep")
    else:
        one, mine, fine = _probe(robot, control_dt, [1, own, _PROBE["refine"] * own])
        width = robot.box.widths
        e1 = float(np.max(np.abs(one - fine) / width))
        e_own = float(np.max(np.abs(mine - fine) / width))
        exact = e1 <= max(EXACT_TOLERANCE, 2.0 * e_own)
        if exact:
            res = PhysicsResolution(
                1, float(control_dt), True, e1, e_own,
                f"one step per control period measured exact (deviation {e1:.1e} of the "
                f"domain width, robot timestep {e_own:.1e})",
            )
        else:
            res = PhysicsResolution(
                own, dt_own, False, e1, e_own,
                f"robot's own timestep: one step per control period deviates by {e1:.1e} of "
                f"the domain width (robot timestep {e_own:.1e})",
            )
    _RESOLUTIONS[key] = res
    return res


def auto_substeps(robot, control_dt: float) -> int:
    """Physics steps per control period: 1 where measured exact, else the robot's timestep
    (:func:`physics_resolution`)."""
    return physics_resolution(robot, control_dt).substeps


def physics_steps(robot, control_dt: float, substeps: int | None, timestep: float | None
                  ) -> PhysicsResolution:
    """The physics resolution of a closed loop, for the batched and the reference loop alike:
    ``substeps`` if given, else from ``timestep``, else :func:`physics_resolution` (measured)."""
    if substeps is not None:
        if int(substeps) < 1:
            raise DensnavError(f"substeps must be >= 1, got {substeps}")
        dt_phys = control_dt / int(substeps)
        resolve_substeps(control_dt, dt_phys)
        return PhysicsResolution(int(substeps), dt_phys, None, None, None,
                                 f"{int(substeps)} substeps given by the caller")
    if timestep is not None:
        s, dt_phys = resolve_substeps(control_dt, float(timestep))
        return PhysicsResolution(s, dt_phys, None, None, None,
                                 f"timestep {float(timestep):g} s given by the caller")
    resolve_substeps(control_dt, robot.timestep)
    return physics_resolution(robot, control_dt)
