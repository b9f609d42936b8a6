"""Benchmark: how to apply a current w(x) to the MuJoCo boat, measured against the ODE.

The built-in ``flow`` robot (velocity servos kv = 1e4 on the water-relative velocity) in a
current: the force ``c w(q)`` goes through ``qfrc_applied``. Four ways to set it are compared,
each against the analytic ODE ``x' = u + w(x)`` (inputs held over each period, DOP853 to 1e-12)
and against the servo ODE ``x' = v, v' = (u + w(x) - v) / tau`` (Radau), which differs from the
first only by the servo lag:

* ``period/start``: once per control period, the field at the period's start (held);
* ``period/midpoint``: once per control period, at ``q + dt/2 (u + w(q))``;
* ``step/start``: before every physics step h, at q;
* ``step/midpoint``: before every physics step, at ``q + h/2 (u + w(q))`` (densnav's choice).

Columns: max position error over all episodes and periods (m), and the RMS of qvel at the sample
instants against u + w(x) relative to the RMS of |w| (the derivative data the fit regresses).

Usage: python tests/benchmarks/bench_flow.py [--flow vortex] [--episodes 20] [--periods 40]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

from sim.flow import FlowForcing  # noqa: E402
from sim.robots import load_robot  # noqa: E402


def ode_reference(field, X0, U, dt, tau=None):
    """Positions at the period ends; ``tau`` set: the servo ODE with the lag."""
    E, K, _ = U.shape
    out = np.empty((E, K + 1, 2))
    out[:, 0] = X0
    for e in range(E):
        y = np.concatenate([X0[e], U[e, 0] + field.velocity(X0[e][None])[0]]) if tau else X0[e]
        for k in range(K):
            u = U[e, k]
            if tau:
                def rhs(t, z, u=u):
                    return np.concatenate([z[2:], (u + field.velocity(z[None, :2])[0] - z[2:])
                                           / tau])
                sol = solve_ivp(rhs, (0, dt), y, method="Radau", rtol=1e-10, atol=1e-12)
            else:
                def rhs(t, z, u=u):
                    return u + field.velocity(z[None])[0]
                sol = solve_ivp(rhs, (0, dt), y, method="DOP853", rtol=1e-12, atol=1e-13)
            y = sol.y[:, -1]
            out[e, k + 1] = y[:2]
    return out


def mujoco_run(robot, forcing, X0, U, dt, rate):
    model = mujoco.MjModel.from_xml_string(robot.xml)
    data = mujoco.MjData(model)
    h = model.opt.timestep
    S = int(round(dt / h))
    E, K, _ = U.shape
    pos, vel = np.empty((E, K + 1, 2)), np.empty((E, K, 2))
    for e in range(E):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = X0[e]
        data.qvel[:] = U[e, 0] + forcing.field.velocity(X0[e][None])[0]
        mujoco.mj_forward(model, data)
        pos[e, 0] = data.qpos
        for k in range(K):
            data.ctrl[:] = U[e, k]
            if rate == "period":
                data.qfrc_applied[:] = forcing.qfrc(data.qpos[None], U[e, k][None], dt)[0]
                mujoco.mj_step(model, data, nstep=S)
            else:
                for _ in range(S):
                    data.qfrc_applied[:] = forcing.qfrc(data.qpos[None], U[e, k][None], h)[0]
                    mujoco.mj_step(model, data)
            pos[e, k + 1], vel[e, k] = data.qpos, data.qvel
    return pos, vel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flow", default="vortex")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--periods", type=int, default=40)
    ap.add_argument("--control-dt", type=float, default=0.05)
    ap.add_argument("--input-scale", type=float, default=0.5)
    args = ap.parse_args()
    robot = load_robot("flow", flow=args.flow)
    rng = np.random.default_rng(0)
    E, K, dt = args.episodes, args.periods, args.control_dt
    X0 = rng.uniform(-0.6, 0.6, (E, 2))
    U = rng.uniform(-1, 1, (E, K, 2)) * args.input_scale
    ideal = ode_reference(robot.flow, X0, U, dt)
    servo = ode_reference(robot.flow, X0, U, dt, tau=robot.time_constant)
    print(f"flow {robot.flow.spec}, {E} episodes x {K} periods of {dt:g} s, physics timestep "
          f"{robot.timestep:g} s, inputs uniform in +-{args.input_scale:g}")
    print(f"servo lag alone (servo ODE vs x' = u + w): {np.abs(servo - ideal).max():.2e} m")
    print(f"{'rate/evaluation point':<22} {'pos err vs ODE':>15} {'vs servo ODE':>13} "
          f"{'qvel rel rms':>13}")
    w_rms = None
    for rate in ("period", "step"):
        for scheme in ("start", "midpoint"):
            forcing = FlowForcing.for_robot(robot, scheme=scheme)
            pos, vel = mujoco_run(robot, forcing, X0, U, dt, rate)
            w = robot.flow.velocity(pos[:, 1:].reshape(-1, 2)).reshape(E, K, 2)
            w_rms = np.sqrt(np.mean(np.sum(w**2, axis=2))) if w_rms is None else w_rms
            dv = vel - U - w
            rel = np.sqrt(np.mean(np.sum(dv**2, axis=2))) / w_rms
            print(f"{rate + '/' + scheme:<22} {np.abs(pos - ideal).max():>15.2e} "
                  f"{np.abs(pos - servo).max():>13.2e} {rel:>13.2%}")


if __name__ == "__main__":
    main()
