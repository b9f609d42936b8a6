"""R copies of a robot in one MuJoCo model: the batched model of the closed loop.

The R copies are generated from the robot's own MJCF through ``MjSpec`` (its options, defaults,
world geoms and assets are kept; its bodies, with the actuators that drive them, are attached R
times under prefixed names) with every copy's geoms made non-colliding, so the copies never
interact. ``Attach`` cost in MuJoCo grows with the size of the parent spec, so the copies are
attached in two levels (groups of about sqrt(R) copies, then the groups), which builds 1,000
copies in well under a second.

A robot in a flow advances one physics step at a time, the current's force on every copy
recomputed in between (:class:`sim.flow.FlowForcing`, vectorised over the R copies;
:meth:`BatchedRobot.advance`).
"""

from __future__ import annotations

import math
import time as _time

import mujoco
import numpy as np

from densnav_data.errors import DensnavError
from sim.flow import FlowForcing

_GROUP_BODY = "densnav_copies"
_JOINT_QPOS = {int(mujoco.mjtJoint.mjJNT_FREE): 7, int(mujoco.mjtJoint.mjJNT_BALL): 4}
_JOINT_DOF = {int(mujoco.mjtJoint.mjJNT_FREE): 6, int(mujoco.mjtJoint.mjJNT_BALL): 3}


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
