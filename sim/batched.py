"""Batched closed loop in MuJoCo: one ``MjModel`` holding R copies of a robot.

The R copies live in one model (:mod:`sim.batched_robot`). Each control period the policy is
evaluated once, vectorised on all R states, its output is held (zero-order hold) and the single
big model advances ``substeps`` physics steps in one ``mj_step(..., nstep=substeps)`` call.
Per control period the Python work is: gather the R states, call the policy, scatter the R
controls.

A robot in a flow advances one physics step at a time, the current's force on every copy
recomputed in between (:class:`sim.flow.FlowForcing`). The physics resolution (steps per control
period) is :func:`sim.physics.physics_steps`: the caller's, else the robot's own timestep unless
one step per period is measured exact (:func:`sim.physics.physics_resolution`).
"""

from __future__ import annotations

import math
import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.progress import progress_bar
from sim.batched_robot import BatchedRobot
from sim.flow import FlowForcing
from sim.physics import physics_steps

Policy = Callable[[np.ndarray, float], np.ndarray]


@dataclass
class ClosedLoopResult:
    """Closed-loop rollouts sampled at the control instants.

    Attributes
    ----------
    t
        (T + 1,) control instants ``k * control_dt``.
    X
        (R, T + 1, n) robot states at the control instants (``X[:, 0]`` are the initial states).
    U
        (R, T, m) controls as returned by the policy, held over ``[t_k, t_{k+1})``. MuJoCo clamps
        them to the actuators' ctrlrange; ``U`` is what the policy asked for.
    control_dt, timestep, substeps
        Control period, physics timestep and physics steps per control period.
    wall_seconds
        Wall time of the closed loop (model build excluded, see ``build_seconds``).
    build_seconds
        Wall time to generate and compile the R-copy model.
    """

    t: np.ndarray
    X: np.ndarray
    U: np.ndarray
    control_dt: float
    timestep: float
    substeps: int
    wall_seconds: float = 0.0
    build_seconds: float = 0.0
    settings: dict = field(default_factory=dict)

    @property
    def n_rollouts(self) -> int:
        return int(self.X.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.U.shape[1])


def _check_controls(U, R: int, m: int, t: float) -> np.ndarray:
    U = np.asarray(U, dtype=float)
    if U.shape != (R, m):
        raise DensnavError(f"policy: returned U of shape {U.shape} at t = {t:g}, expected {(R, m)}")
    if not np.isfinite(U).all():
        row = int(np.flatnonzero(~np.isfinite(U).all(axis=1))[0])
        raise DensnavError(f"policy: returned NaN or Inf at t = {t:g} (rollout {row})")
    return U


def simulate_closed_loop(
    robot,
    policy: Policy,
    X0: np.ndarray,
    horizon: float,
    control_dt: float,
    progress: bool = True,
    *,
    timestep: float | None = None,
    substeps: int | None = None,
) -> ClosedLoopResult:
    """Run ``U = policy(X, t)`` in closed loop on R copies of ``robot`` in one MuJoCo model.

    Parameters
    ----------
    robot
        A :class:`sim.robots.Robot`.
    policy
        Any callable ``policy(X (R, n), t: float) -> U (R, m)``; called once per control period on
        all R states at once; the result is held for the period (zero-order hold).
    X0
        (R, n) initial robot states (e.g. samples of delta_0).
    horizon
        Simulated time T (s); the number of control periods is ``round(T / control_dt)``.
    control_dt
        Control period (s).
    progress
        Show a tqdm progress bar.
    timestep
        Physics timestep (s). It is adjusted down so that an integer number of physics steps
        fills a control period.
    substeps
        Physics steps per control period (overrides ``timestep``: timestep = control_dt/substeps).
        With neither given, :func:`sim.physics.physics_resolution` decides (the robot's own
        timestep unless one step per period is measured exact); ``settings["physics"]`` records
        it and why.

    Returns
    -------
    ClosedLoopResult
    """
    X0 = np.atleast_2d(np.asarray(X0, dtype=float))
    if X0.ndim != 2 or X0.shape[1] != robot.n_state:
        raise DensnavError(
            f"X0: expected shape (R, {robot.n_state}) for robot {robot.name}, got {X0.shape}"
        )
    if not np.isfinite(X0).all():
        raise DensnavError("X0: initial states hold NaN or Inf")
    if not (horizon > 0 and math.isfinite(horizon)):
        raise DensnavError(f"horizon must be a positive number, got {horizon}")
    control_dt = float(control_dt)
    resolution = physics_steps(robot, control_dt, substeps, timestep)
    substeps, dt_phys = resolution.substeps, resolution.timestep
    n_steps = max(1, round(float(horizon) / control_dt))
    R, n, m = X0.shape[0], robot.n_state, robot.n_inputs
    forcing = FlowForcing.for_robot(robot) if robot.flow is not None else None

    batch = BatchedRobot(robot, R, timestep=dt_phys)
    batch.set_states(X0)
    t = np.arange(n_steps + 1) * control_dt
    X = np.empty((R, n_steps + 1, n))
    U = np.empty((R, n_steps, m))
    Xk = batch.states()
    X[:, 0] = Xk
    t0 = _time.perf_counter()
    bar = progress_bar(
        total=n_steps, desc=f"closed loop ({R} robots)", unit="step", enabled=progress,
        leave=False, mininterval=0.5,
    )
    chunk = max(1, n_steps // 200)
    for k in range(n_steps):
        Uk = _check_controls(policy(Xk, float(t[k])), R, m, float(t[k]))
        U[:, k] = Uk
        batch.advance(Uk, substeps, forcing)
        Xk = batch.states()
        if not np.isfinite(Xk).all():
            raise DensnavError(
                f"simulation diverged at t = {t[k + 1]:g} (physics timestep {dt_phys:g}); "
                "use a smaller timestep / more substeps"
            )
        X[:, k + 1] = Xk
        if (k + 1) % chunk == 0:
            bar.update(chunk)
    bar.update(n_steps - bar.n)
    bar.close()
    wall = _time.perf_counter() - t0
    return ClosedLoopResult(
        t=t, X=X, U=U, control_dt=control_dt, timestep=dt_phys, substeps=substeps,
        wall_seconds=wall, build_seconds=batch.build_seconds,
        settings={
            "robot": robot.name, "model_hash": robot.model_hash, "n_rollouts": R,
            "horizon": float(n_steps * control_dt), "control_dt": control_dt,
            "timestep": dt_phys, "substeps": substeps, "physics": resolution.to_dict(),
            "flow": None if robot.flow is None else robot.flow.spec,
        },
    )


def simulate_loop_reference(
    robot,
    policy: Policy,
    X0: np.ndarray,
    horizon: float,
    control_dt: float,
    *,
    timestep: float | None = None,
    substeps: int | None = None,
) -> np.ndarray:
    """The same closed loop, one robot at a time in its own ``MjModel`` (a slow baseline).

    Returns X (R, T + 1, n) at the control instants. Used by the benchmark and tests to check the
    batched model against independent single-robot simulations.
    """
    X0 = np.atleast_2d(np.asarray(X0, dtype=float))
    control_dt = float(control_dt)
    resolution = physics_steps(robot, control_dt, substeps, timestep)
    substeps, dt_phys = resolution.substeps, resolution.timestep
    forcing = FlowForcing.for_robot(robot) if robot.flow is not None else None
    n_steps = max(1, round(float(horizon) / control_dt))
    model = mujoco.MjModel.from_xml_string(robot.xml) if robot.path is None else (
        mujoco.MjModel.from_xml_path(str(robot.path))
    )
    model.opt.timestep = dt_phys
    data = mujoco.MjData(model)
    sl = robot.slices
    out = np.empty((X0.shape[0], n_steps + 1, robot.n_state))
    S0 = robot.mj_from_state(X0)
    row = np.empty(S0.shape[1])
    for r in range(X0.shape[0]):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = S0[r, sl["qpos"]]
        data.qvel[:] = S0[r, sl["qvel"]]
        mujoco.mj_forward(model, data)
        for k in range(n_steps + 1):
            row[:] = S0[r]
            row[sl["qpos"]] = data.qpos
            row[sl["qvel"]] = data.qvel
            x = robot.state_from_mj(row[None])
            out[r, k] = x[0]
            if k == n_steps:
                break
            u = np.asarray(policy(x, k * control_dt), dtype=float)[0]
            data.ctrl[:] = u
            if forcing is None:
                mujoco.mj_step(model, data, nstep=substeps)
                continue
            for _ in range(substeps):
                data.qfrc_applied[:] = forcing.qfrc(data.qpos[None], u[None], dt_phys)[0]
                mujoco.mj_step(model, data)
    return out
