"""Batched closed loop in MuJoCo: one ``MjModel`` holding R copies of a robot.

The R copies are generated from the robot's own MJCF through ``MjSpec`` (its options, defaults,
world geoms and assets are kept; its bodies, with the actuators that drive them, are attached R
times under prefixed names) with every copy's geoms made non-colliding, so the copies never
interact. Each control period the policy is evaluated once, vectorised on all R states, its
output is held (zero-order hold) and the single big model advances ``substeps`` physics steps in
one ``mj_step(..., nstep=substeps)`` call. Per control period the Python work is: gather the R
states, call the policy, scatter the R controls.

``Attach`` cost in MuJoCo grows with the size of the parent spec, so the copies are attached in
two levels (groups of about sqrt(R) copies, then the groups), which builds 1,000 copies in well
under a second.

A robot in a flow advances one physics step at a time, the current's force on every copy
recomputed in between (:class:`sim.flow.FlowForcing`, vectorised over the R copies).

Physics resolution (:func:`physics_resolution`). Unless told otherwise the loop runs at the
robot's own MJCF timestep; one physics step per control period is used only where a probe
measures it exact: 8 open-loop rollouts of 10 periods (inputs uniform in the ctrlrange) at one
step per period and at the robot's timestep are compared with a 4x finer reference, and one
step per period is exact when its deviation is at most max(1e-6, 2 x the robot timestep's)
relative to the domain width. Measured at the 0.1 s control period: velocity robot 9.6e-8 (its
own timestep 6.2e-15): exact, 1 step; force robot 1.9e-2 (7.7e-4): 20 steps; flow robot
(vortex) 1.1e-3 (2.8e-6): 20 steps.
"""

from __future__ import annotations

import math
import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np
from tqdm.auto import tqdm

from densnav_data.errors import DensnavError
from sim.flow import FlowForcing

Policy = Callable[[np.ndarray, float], np.ndarray]

_GROUP_BODY = "densnav_copies"
_JOINT_QPOS = {int(mujoco.mjtJoint.mjJNT_FREE): 7, int(mujoco.mjtJoint.mjJNT_BALL): 4}
_JOINT_DOF = {int(mujoco.mjtJoint.mjJNT_FREE): 6, int(mujoco.mjtJoint.mjJNT_BALL): 3}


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


def _strip_collisions(spec: mujoco.MjSpec) -> None:
    for geom in spec.geoms:
        geom.contype = 0
        geom.conaffinity = 0


def _empty_spec(robot) -> mujoco.MjSpec:
    """The robot's spec without bodies and keyframes (options, defaults, world geoms, assets)."""
    spec = robot.spec()
    spec.copy_during_attach = True
    for body in list(spec.worldbody.bodies):
        spec.delete(body)
    for key in list(spec.keys):
        spec.delete(key)
    return spec


def _group_spec(robot, bodies: list, count: int, prefix: str) -> mujoco.MjSpec:
    """A spec with one static body holding ``count`` prefixed copies of ``bodies``.

    Built from the robot's own spec so that attaching raises no option conflicts."""
    spec = _empty_spec(robot)
    for geom in list(spec.worldbody.geoms):
        spec.delete(geom)
    group = spec.worldbody.add_body(name=_GROUP_BODY)
    for i in range(count):
        frame = group.add_frame()
        for body in bodies:
            frame.attach_body(body, f"{prefix}{i}/", "")
    return spec


def batched_spec(robot, n_copies: int) -> tuple[mujoco.MjSpec, list]:
    """``MjSpec`` with ``n_copies`` non-colliding copies of ``robot`` and each copy's name prefix.

    Parameters
    ----------
    robot
        A :class:`sim.robots.Robot` (anything with ``.spec()`` returning a fresh ``MjSpec``).
    n_copies
        Number of copies R >= 1.

    Returns
    -------
    spec, prefixes
        The spec and, for copy r, the prefix of its element names (``name = prefix + original``).
    """
    if int(n_copies) < 1:
        raise DensnavError(f"batched model: number of copies must be >= 1, got {n_copies}")
    n_copies = int(n_copies)
    child = robot.spec()
    _strip_collisions(child)
    bodies = list(child.worldbody.bodies)
    if not bodies:
        raise DensnavError(f"robot {getattr(robot, 'name', '?')}: MJCF has no bodies to copy")
    parent = _empty_spec(robot)
    group_size = max(1, math.isqrt(n_copies))
    n_full, rest = divmod(n_copies, group_size)
    full = _group_spec(robot, bodies, group_size, "a")
    prefixes = []
    for g in range(n_full):
        parent.worldbody.add_frame().attach_body(full.body(_GROUP_BODY), f"g{g}/", "")
        prefixes += [f"g{g}/a{i}/" for i in range(group_size)]
    if rest:
        last = _group_spec(robot, bodies, rest, "a")
        parent.worldbody.add_frame().attach_body(last.body(_GROUP_BODY), f"g{n_full}/", "")
        prefixes += [f"g{n_full}/a{i}/" for i in range(rest)]
    return parent, prefixes


class BatchedRobot:
    """R copies of a robot in one ``MjModel`` / ``MjData`` with per-copy state access.

    Parameters
    ----------
    robot
        A :class:`sim.robots.Robot`.
    n_copies
        R.
    timestep
        Physics timestep (default: the robot's).
    """

    def __init__(self, robot, n_copies: int, timestep: float | None = None) -> None:
        t0 = _time.perf_counter()
        self.robot = robot
        spec, prefixes = batched_spec(robot, n_copies)
        try:
            self.model = spec.compile()
        except ValueError as exc:
            msg = " ".join(str(exc).split())
            raise DensnavError(
                f"robot {robot.name}: batched model does not compile: {msg}"
            ) from exc
        if timestep is not None:
            self.model.opt.timestep = float(timestep)
        self.data = mujoco.MjData(self.model)
        self.n_copies = int(n_copies)
        base = robot.model
        obj = mujoco.mjtObj
        jnt_names = [mujoco.mj_id2name(base, obj.mjOBJ_JOINT, j) for j in range(base.njnt)]
        act_names = [mujoco.mj_id2name(base, obj.mjOBJ_ACTUATOR, a) for a in range(base.nu)]
        if any(n is None for n in jnt_names + act_names):
            raise DensnavError(
                f"robot {robot.name}: every joint and actuator needs a name to be copied"
            )
        qpos, qvel, ctrl = [], [], []
        for prefix in prefixes:
            rq, rv = [], []
            for name in jnt_names:
                j = self.model.joint(prefix + name)
                jt = int(self.model.jnt_type[j.id])
                nq = _JOINT_QPOS.get(jt, 1)
                nv = _JOINT_DOF.get(jt, 1)
                rq += range(int(j.qposadr[0]), int(j.qposadr[0]) + nq)
                rv += range(int(j.dofadr[0]), int(j.dofadr[0]) + nv)
            qpos.append(rq)
            qvel.append(rv)
            ctrl.append([self.model.actuator(prefix + name).id for name in act_names])
        self.qpos_idx = np.asarray(qpos, dtype=np.intp)  # (R, nq)
        self.qvel_idx = np.asarray(qvel, dtype=np.intp)  # (R, nv)
        self.ctrl_idx = np.asarray(ctrl, dtype=np.intp)  # (R, nu)
        if base.na:
            raise DensnavError(
                f"robot {robot.name}: actuators with internal state (na = {base.na}) are not "
                "supported by the batched closed loop"
            )
        sl = robot.slices
        self._sl_time, self._sl_qpos, self._sl_qvel = sl["time"], sl["qpos"], sl["qvel"]
        self._template = robot.mj_from_state(np.zeros((1, robot.n_state)))[0]
        self._rows = np.tile(self._template, (self.n_copies, 1))
        self.build_seconds = _time.perf_counter() - t0

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def set_states(self, X: np.ndarray) -> None:
        """Put the robot states ``X (R, n)`` into the copies (time reset to 0, qvel per robot)."""
        S = self.robot.mj_from_state(X)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.qpos_idx] = S[:, self._sl_qpos]
        self.data.qvel[self.qvel_idx] = S[:, self._sl_qvel]
        mujoco.mj_forward(self.model, self.data)

    def full_states(self) -> np.ndarray:
        """Per-copy full MuJoCo state rows (R, n_full) in the robot's own layout (a fresh array)."""
        return self._fill(np.tile(self._template, (self.n_copies, 1)))

    def _fill(self, S: np.ndarray) -> np.ndarray:
        S[:, self._sl_time] = self.data.time
        S[:, self._sl_qpos] = self.data.qpos[self.qpos_idx]
        S[:, self._sl_qvel] = self.data.qvel[self.qvel_idx]
        return S

    def states(self) -> np.ndarray:
        """Robot states X (R, n) of the copies (through the robot's state mapping), contiguous."""
        return np.ascontiguousarray(self.robot.state_from_mj(self._fill(self._rows)))

    def set_controls(self, U: np.ndarray) -> None:
        """Controls U (R, m) of the copies."""
        self.data.ctrl[self.ctrl_idx] = U

    def positions(self) -> np.ndarray:
        """Joint positions (R, nq) of the copies."""
        return self.data.qpos[self.qpos_idx]

    def set_forces(self, F: np.ndarray) -> None:
        """Applied generalized forces F (R, nv) of the copies (``qfrc_applied``)."""
        self.data.qfrc_applied[self.qvel_idx] = F

    def advance(self, U: np.ndarray, substeps: int, forcing: FlowForcing | None) -> None:
        """One control period: hold U (R, m) for ``substeps`` physics steps; with a current,
        its force is recomputed before every step."""
        self.set_controls(U)
        if forcing is None:
            self.step(substeps)
            return
        for _ in range(int(substeps)):
            self.set_forces(forcing.qfrc(self.positions(), U, self.timestep))
            self.step(1)

    def step(self, nstep: int) -> None:
        """Advance all copies by ``nstep`` physics steps."""
        mujoco.mj_step(self.model, self.data, nstep=int(nstep))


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


def _given_resolution(control_dt: float, substeps: int | None, timestep: float | None,
                      robot) -> PhysicsResolution:
    """The resolution the caller asked for (``substeps`` first), or the measured default."""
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
        With neither given, :func:`physics_resolution` decides (the robot's own timestep unless
        one step per period is measured exact); ``settings["physics"]`` records it and why.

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
    resolution = _given_resolution(control_dt, substeps, timestep, robot)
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
    bar = tqdm(
        total=n_steps, desc=f"closed loop ({R} robots)", unit="step", disable=not progress,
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
    resolution = _given_resolution(control_dt, substeps, timestep, robot)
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
