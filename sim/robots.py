"""Robots: the built-in MJCF models and validated user models, with the state mapping.

A :class:`Robot` wraps an ``MjModel`` of a planar robot with two slide joints and two actuators and
knows how its state ``x`` sits inside MuJoCo's full physics state (``mjSTATE_FULLPHYSICS``, the
layout ``mujoco.rollout`` reads and writes). Offsets come from ``mujoco.mj_stateSize`` on the
``mjtState`` component bits, never from hard-coded numbers.

Two state kinds:

* ``"position"`` (velocity-actuated robots, e.g. the built-in ``"velocity"``): ``x = qpos`` (2-D),
  ``xdot = qvel``;
* ``"full"`` (force-actuated robots, e.g. the built-in ``"force"``): ``x = (qpos, qvel)`` (4-D),
  ``xdot = (qvel, qacc)``.

A velocity-servo robot may carry a current (:mod:`densnav_data.flows`): the built-in ``"flow"``
(``"flow:river"``, ``"flow:vortex:strength=1.5"``...) or ``load_robot(..., flow=SPEC)``;
:mod:`sim.flow` applies it in collection and in the closed loop, so that ``x' = w(x) + u``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.flows import FlowField, Vortex, parse_flow
from densnav_data.geometry import Box

#: Spec of the full state rows used by ``mujoco.rollout`` (initial_state and state output).
FULL_SPEC = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)

BUILTIN = {
    "velocity": ("velocity_robot.xml", "position"),
    "force": ("force_robot.xml", "full"),
    "flow": ("flow_robot.xml", "position"),
}
FLOW_PREFIX = "flow:"

#: Default domain half-widths: positions in [-1, 1], velocities (full state) in [-2, 2].
POSITION_HALF_WIDTH = 1.0
VELOCITY_HALF_WIDTH = 2.0


def state_component_slice(model: mujoco.MjModel, component: int, spec: int = FULL_SPEC) -> slice:
    """Columns of ``component`` (one ``mjtState`` bit) inside a state row of layout ``spec``.

    MuJoCo concatenates the components of a spec in increasing bit order, so the offset of a
    component is the size of the components of ``spec`` with lower bits.
    """
    component = int(component)
    if component & (component - 1) or not component & spec:
        raise ValueError(f"component {component} is not a single bit of spec {spec}")
    start = mujoco.mj_stateSize(model, spec & (component - 1))
    return slice(start, start + mujoco.mj_stateSize(model, component))


def _builtin_xml(filename: str) -> str:
    return resources.files("sim").joinpath("models", filename).read_text(encoding="utf-8")


def _describe_joints(model: mujoco.MjModel) -> str:
    names = {0: "free", 1: "ball", 2: "slide", 3: "hinge"}
    kinds = [names.get(int(t), str(int(t))) for t in model.jnt_type]
    if not kinds:
        return "no joints"
    counts = {k: kinds.count(k) for k in dict.fromkeys(kinds)}
    return ", ".join(f"{c} {k}" for k, c in counts.items())


def validate_model(model: mujoco.MjModel, where: str) -> None:
    """Raise :class:`DensnavError` unless ``model`` has exactly two slide joints and two actuators.

    Each actuator must drive one of the slide joints (transmission type joint).
    """
    n_slide = int(np.sum(model.jnt_type == mujoco.mjtJoint.mjJNT_SLIDE))
    if model.njnt != 2 or n_slide != 2:
        raise DensnavError(
            f"{where}: a densnav robot needs exactly two slide joints, found "
            f"{_describe_joints(model)}"
        )
    if model.nu != 2:
        raise DensnavError(
            f"{where}: a densnav robot needs exactly two actuators, found {model.nu}"
        )
    for a in range(model.nu):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"#{a}"
        if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
            raise DensnavError(f"{where}: actuator '{name}' must act on a joint")
    driven = sorted(int(model.actuator_trnid[a, 0]) for a in range(model.nu))
    if driven != [0, 1]:
        raise DensnavError(
            f"{where}: the two actuators must drive the two different slide joints, got joints "
            f"{driven}"
        )


def _is_velocity_servo(model: mujoco.MjModel) -> bool:
    """True when every actuator is a velocity servo (force = kv (u - qvel), no position term)."""
    bias = model.actuator_biasprm
    gain = model.actuator_gainprm
    return bool(
        np.all(model.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE)
        and np.all(bias[:, 1] == 0.0)
        and np.all(bias[:, 2] < 0.0)
        and np.allclose(gain[:, 0], -bias[:, 2])
    )


def _names(model: mujoco.MjModel, obj: int, count: int, fallback: str) -> list[str]:
    return [mujoco.mj_id2name(model, obj, i) or f"{fallback}{i}" for i in range(count)]


@dataclass
class Robot:
    """A planar robot with a MuJoCo model and its state mapping.

    Attributes
    ----------
    name
        ``"velocity"``, ``"force"`` or the user file's path.
    model
        The compiled ``MjModel``.
    xml
        The MJCF text (for a user file, relative asset paths resolve against :attr:`path`).
    path
        The MJCF file (None for built-ins).
    state_kind
        ``"position"`` (x = qpos) or ``"full"`` (x = (qpos, qvel)).
    box
        Default domain of the state.
    """

    name: str
    model: mujoco.MjModel
    xml: str
    state_kind: str
    box: Box
    path: Path | None = None
    flow: FlowField | None = None
    _slices: dict[str, slice] = field(default_factory=dict, init=False, repr=False)
    _template: np.ndarray | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.state_kind not in ("position", "full"):
            raise DensnavError(
                f"robot: state kind must be 'position' or 'full', got {self.state_kind!r}"
            )
        m = self.model
        self._slices = {
            "time": state_component_slice(m, mujoco.mjtState.mjSTATE_TIME),
            "qpos": state_component_slice(m, mujoco.mjtState.mjSTATE_QPOS),
            "qvel": state_component_slice(m, mujoco.mjtState.mjSTATE_QVEL),
        }
        self.box.check_dim(self.n_state, f"robot {self.name} box")
        if self.flow is not None and (
            self.state_kind != "position" or not _is_velocity_servo(self.model)
        ):
            raise DensnavError(
                f"robot {self.name}: a current (flow {self.flow.spec}) needs a velocity-servo "
                "robot with position state (the boat regulates its water-relative velocity)"
            )

    # ----------------------------------------------------------------- description
    @property
    def model_hash(self) -> str:
        """SHA-256 (hex) of the MJCF text, identifying the model a dataset came from."""
        return hashlib.sha256(self.xml.encode("utf-8")).hexdigest()

    @property
    def timestep(self) -> float:
        """Physics timestep (s)."""
        return float(self.model.opt.timestep)

    @property
    def n_inputs(self) -> int:
        return int(self.model.nu)

    @property
    def n_state(self) -> int:
        return int(self.model.nq) * (1 if self.state_kind == "position" else 2)

    @property
    def n_full(self) -> int:
        """Width of a full MuJoCo state row (``mjSTATE_FULLPHYSICS``)."""
        return int(mujoco.mj_stateSize(self.model, FULL_SPEC))

    @property
    def joint_names(self) -> list[str]:
        return _names(self.model, mujoco.mjtObj.mjOBJ_JOINT, self.model.njnt, "q")

    @property
    def state_names(self) -> list[str]:
        q = self.joint_names
        return q if self.state_kind == "position" else q + [f"v{n}" for n in q]

    @property
    def state_units(self) -> list[str]:
        return ["m"] * 2 + ([] if self.state_kind == "position" else ["m/s"] * 2)

    @property
    def control_names(self) -> list[str]:
        return _names(self.model, mujoco.mjtObj.mjOBJ_ACTUATOR, self.model.nu, "u")

    @property
    def control_units(self) -> list[str]:
        return ["m/s"] * 2 if _is_velocity_servo(self.model) else ["N"] * 2

    @property
    def u_min(self) -> np.ndarray:
        """Lower control bounds (ctrlrange; -inf where unlimited)."""
        lim = self.model.actuator_ctrllimited.astype(bool)
        return np.where(lim, self.model.actuator_ctrlrange[:, 0], -np.inf)

    @property
    def u_max(self) -> np.ndarray:
        """Upper control bounds (ctrlrange; +inf where unlimited)."""
        lim = self.model.actuator_ctrllimited.astype(bool)
        return np.where(lim, self.model.actuator_ctrlrange[:, 1], np.inf)

    @property
    def time_constant(self) -> float | None:
        """Actuator time constant mass / kv of a velocity-servo robot (None otherwise)."""
        if not _is_velocity_servo(self.model):
            return None
        mass = float(self.model.body_subtreemass[0])
        kv = float(np.min(self.model.actuator_gainprm[:, 0]))
        return mass / kv

    def spec(self) -> mujoco.MjSpec:
        """A fresh ``MjSpec`` of this robot (to build derived models, e.g. R copies)."""
        if self.path is not None:
            return mujoco.MjSpec.from_file(str(self.path))
        return mujoco.MjSpec.from_string(self.xml)

    def describe(self) -> dict:
        """JSON-able description recorded in dataset attributes."""
        return {
            "name": self.name,
            "model_hash": self.model_hash,
            "source": "builtin" if self.path is None else str(self.path),
            "state_kind": self.state_kind,
            "timestep": self.timestep,
            "integrator": int(self.model.opt.integrator),
            "time_constant": self.time_constant,
            "u_min": self.u_min.tolist(),
            "u_max": self.u_max.tolist(),
            "mass": float(self.model.body_subtreemass[0]),
            "dof_damping": self.model.dof_damping.tolist(),
            "dof_armature": self.model.dof_armature.tolist(),
            "actuator_gear": self.model.actuator_gear[:, 0].tolist(),
            "flow": None if self.flow is None else self.flow.to_dict(),
        }

    # ----------------------------------------------------------------- state mapping
    @property
    def slices(self) -> dict[str, slice]:
        """Column slices of ``time``, ``qpos``, ``qvel`` in a full state row."""
        return dict(self._slices)

    def state_from_mj(self, S_full: np.ndarray) -> np.ndarray:
        """Robot state rows ``X (..., n_state)`` from full MuJoCo state rows ``(..., n_full)``."""
        S = np.asarray(S_full)
        q = S[..., self._slices["qpos"]]
        if self.state_kind == "position":
            return q
        return np.concatenate([q, S[..., self._slices["qvel"]]], axis=-1)

    def qvel_from_mj(self, S_full: np.ndarray) -> np.ndarray:
        """Joint velocities ``(..., nv)`` from full state rows."""
        return np.asarray(S_full)[..., self._slices["qvel"]]

    def mj_from_state(
        self, X: np.ndarray, qvel: np.ndarray | None = None, time: float = 0.0
    ) -> np.ndarray:
        """Full MuJoCo state rows ``(N, n_full)`` for robot states ``X (N, n_state)``.

        Components other than time, qpos and qvel come from the model's default data (``qpos0``,
        zero actuator state...). For a position-state robot, ``qvel`` sets the joint velocities
        (default zero).
        """
        X = np.atleast_2d(np.asarray(X, dtype=float))
        if X.shape[1] != self.n_state:
            raise DensnavError(
                f"robot {self.name}: states must have {self.n_state} columns, got shape {X.shape}"
            )
        if self._template is None:
            row = np.empty(self.n_full)
            mujoco.mj_getState(self.model, mujoco.MjData(self.model), row, FULL_SPEC)
            self._template = row
        S = np.tile(self._template, (X.shape[0], 1))
        S[:, self._slices["time"]] = time
        nq = self.model.nq
        S[:, self._slices["qpos"]] = X[:, :nq]
        if self.state_kind == "full":
            S[:, self._slices["qvel"]] = X[:, nq:]
        elif qvel is not None:
            S[:, self._slices["qvel"]] = np.broadcast_to(qvel, (X.shape[0], self.model.nv))
        return S

    def xdot_from_mj(self, S_full: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Time derivative of the robot state at full state rows ``S_full (N, n_full)``.

        Position state: ``qvel``. Full state: ``(qvel, qacc)`` with ``qacc`` from ``mj_forward``
        at each row with its control ``U (N, nu)`` held.
        """
        S = np.atleast_2d(S_full)
        v = self.qvel_from_mj(S)
        if self.state_kind == "position":
            return v.copy()
        data = mujoco.MjData(self.model)
        acc = np.empty_like(v)
        U = np.atleast_2d(U)
        for i in range(S.shape[0]):
            mujoco.mj_setState(self.model, data, S[i], FULL_SPEC)
            data.ctrl[:] = U[i]
            mujoco.mj_forward(self.model, data)
            acc[i] = data.qacc
        return np.concatenate([v, acc], axis=1)


def _default_box(model: mujoco.MjModel, state_kind: str) -> Box:
    lo, hi = [], []
    for j in range(model.njnt):
        if model.jnt_limited[j]:
            lo.append(float(model.jnt_range[j, 0]))
            hi.append(float(model.jnt_range[j, 1]))
        else:
            lo.append(-POSITION_HALF_WIDTH)
            hi.append(POSITION_HALF_WIDTH)
    if state_kind == "full":
        lo += [-VELOCITY_HALF_WIDTH] * model.nv
        hi += [VELOCITY_HALF_WIDTH] * model.nv
    return Box(tuple(lo), tuple(hi))


def builtin_name(name_or_path: str | Path) -> str | None:
    """The built-in robot a name stands for (``"flow:river"`` is the built-in ``"flow"`` in a
    river), or None for anything else (a path to a user MJCF)."""
    key = str(name_or_path)
    base = "flow" if key.startswith(FLOW_PREFIX) else key
    return base if base in BUILTIN else None


def load_robot(
    name_or_path: str | Path = "velocity",
    state_kind: str | None = None,
    flow: str | FlowField | None = None,
) -> Robot:
    """Load a built-in robot (``"velocity"``, ``"force"``, ``"flow"``) or a user MJCF file.

    Parameters
    ----------
    name_or_path
        Built-in name or path to an MJCF file with two slide joints and two actuators.
        ``"flow:SPEC"`` is the built-in boat in the current ``SPEC`` (:func:`parse_flow`);
        plain ``"flow"`` is in the default vortex.
    state_kind
        ``"position"`` or ``"full"``; by default ``"position"`` for velocity-servo actuators and
        ``"full"`` otherwise.
    flow
        A current for a velocity-servo robot (a spec string or a field); overrides the one in
        a ``"flow:SPEC"`` name.

    Returns
    -------
    Robot

    Raises
    ------
    DensnavError
        Unknown name, missing file, MJCF that does not compile, or a model without two slide
        joints and two actuators.
    """
    key = str(name_or_path)
    path: Path | None = None
    base = builtin_name(key)
    if base == "flow" and flow is None:
        flow = parse_flow(key[len(FLOW_PREFIX):]) if key != "flow" else Vortex()
    if isinstance(flow, str):
        flow = parse_flow(flow)
    if base is not None:
        filename, kind = BUILTIN[base]
        xml = _builtin_xml(filename)
        where = f"built-in robot {key}"
    else:
        path = Path(key)
        if not path.is_file():
            raise DensnavError(
                f"robot: '{key}' is neither a built-in robot ({', '.join(BUILTIN)}) "
                "nor an MJCF file"
            )
        try:
            xml = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise DensnavError(f"{path}: cannot read MJCF ({exc})") from exc
        kind = None
        where = str(path)
    try:
        model = (
            mujoco.MjModel.from_xml_path(str(path)) if path else mujoco.MjModel.from_xml_string(xml)
        )
    except ValueError as exc:
        msg = " ".join(str(exc).split())
        raise DensnavError(f"{where}: MJCF does not compile: {msg}") from exc
    validate_model(model, where)
    if state_kind is not None:
        kind = state_kind
    if kind is None:
        kind = "position" if _is_velocity_servo(model) else "full"
    return Robot(
        name=key, model=model, xml=xml, state_kind=kind, box=_default_box(model, kind), path=path,
        flow=flow,
    )
