"""The current of a robot in a flow, applied through MuJoCo's ``qfrc_applied``.

Physics. The boat's velocity servos regulate its velocity relative to the water: the servo
force is ``kv (u - (qvel - w(q)))`` instead of ``kv (u - qvel)``, i.e. the water adds the
generalized force ``c w(q)`` with ``c = gear^2 kv + joint damping`` per slide joint (the total
velocity feedback of the joint), and the ground velocity settles to ``u + w(q)`` within the
servo time constant: ``x' = w(x) + u``. MuJoCo's own fluid model has only a uniform wind, and
an actuator bias can only depend on its own joint, so the position-dependent force goes through
``qfrc_applied``, the generalized force MuJoCo adds on every step (``mujoco.rollout`` takes it
as a per-step control with ``control_spec = CTRL | QFRC_APPLIED``).

Rate and evaluation point (measured by ``tests/benchmarks/bench_flow.py``; vortex strength 2,
core 0.5; 20 episodes of 40 holds of 0.05 s, inputs uniform in [-0.5, 0.5]^2; errors against the
ODE ``x' = u + w(x)`` integrated to 1e-12, then against the servo ODE with its 1e-4 s lag, and
the RMS of qvel against ``u + w(x)`` at the samples relative to the RMS of |w|):

===========================================  =========  ==========  ==========
force set ...                                 vs ODE     vs servo    qvel
===========================================  =========  ==========  ==========
once per control period, w at its start       5.9e-2 m   5.9e-2 m    7.5 %
once per control period, w at its midpoint    9.3e-4 m   8.8e-4 m    3.8 %
every physics step (5 ms), w at its start     6.2e-3 m   5.9e-3 m    0.78 %
every physics step, w at its midpoint         3.1e-4 m   8.6e-6 m    0.40 %
===========================================  =========  ==========  ==========

The last is what densnav does (:meth:`FlowForcing.qfrc`): MuJoCo then follows the servo ODE to
9e-6 m, and the ODE to the servo lag (the velocity trails ``u + w(x(t))`` by tau times its rate
of change: 3e-4 m over 2 s). The per-period choices are
refused by the derivative data (qvel errs by 4-8 % of |w|, more than the 2 % the field must be
recovered to); qvel is the mean velocity over the last physics step, so even the per-step
midpoint leaves ``h/2 dw/dx (u + w)`` in it (0.4 %).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.flows import FlowField

#: ``mujoco.rollout`` control layout for a robot in a flow: ctrl then qfrc_applied.
FLOW_CONTROL_SPEC = int(mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_QFRC_APPLIED)
SCHEMES = ("midpoint", "start")


@dataclass(frozen=True)
class FlowForcing:
    """The generalized force of a current on a velocity-servo robot.

    Parameters
    ----------
    field
        The current w(x).
    gain
        (nv,) velocity feedback per joint ``c = gear^2 kv + damping`` (:meth:`for_robot`).
    u_min, u_max
        (m,) control range MuJoCo clamps the inputs to (the prediction uses clamped inputs).
    scheme
        ``"midpoint"`` (default: the field at ``q + h/2 (u + w(q))``) or ``"start"`` (at q).
    """

    field: FlowField
    gain: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    scheme: str = "midpoint"

    def __post_init__(self) -> None:
        if self.scheme not in SCHEMES:
            raise DensnavError(
                f"flow forcing: scheme must be one of {SCHEMES}, got {self.scheme!r}"
            )

    @classmethod
    def for_robot(cls, robot, scheme: str = "midpoint") -> FlowForcing:
        """The forcing of ``robot.flow`` on ``robot`` (a :class:`sim.robots.Robot`)."""
        if robot.flow is None:
            raise DensnavError(f"robot {robot.name}: has no current (flow) to apply")
        m = robot.model
        gain = np.array(m.dof_damping, dtype=float)
        for a in range(m.nu):
            j = int(m.actuator_trnid[a, 0])
            gear = float(m.actuator_gear[a, 0])
            gain[int(m.jnt_dofadr[j])] += -float(m.actuator_biasprm[a, 2]) * gear * gear
        return cls(robot.flow, gain, np.asarray(robot.u_min), np.asarray(robot.u_max), scheme)

    def qfrc(self, Q: np.ndarray, U: np.ndarray, h: float) -> np.ndarray:
        """Force rows (N, nv) for positions ``Q (N, 2)`` under inputs ``U (N, m)`` over a step h.

        ``midpoint``: ``c w(q + h/2 (u + w(q)))`` with u clamped to the control range;
        ``start``: ``c w(q)``.
        """
        Q = np.asarray(Q, dtype=float)
        w = self.field.velocity(Q)
        if self.scheme == "midpoint":
            u = np.clip(U, self.u_min, self.u_max)
            w = self.field.velocity(Q + 0.5 * h * (u + w))
        return w * self.gain
