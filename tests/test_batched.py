"""Batched closed loop (sim.batched): R copies in one MjModel against closed forms and a loop."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from densnav_data.errors import DensnavError
from sim.batched import simulate_closed_loop, simulate_loop_reference
from sim.batched_robot import BatchedRobot
from sim.physics import _PROBE, EXACT_TOLERANCE, physics_resolution
from sim.robots import load_robot


@pytest.fixture(scope="module")
def velocity():
    return load_robot("velocity")


def test_model_holds_r_noncolliding_copies(velocity):
    R = 37  # not a square: exercises the partial last group
    batch = BatchedRobot(velocity, R)
    m = batch.model
    assert m.nu == R * velocity.n_inputs and m.nq == R * velocity.model.nq
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    # every copy owns distinct joints and actuators
    assert len(np.unique(batch.qpos_idx)) == R * velocity.model.nq
    assert len(np.unique(batch.ctrl_idx)) == R * velocity.n_inputs
    # actuators drive their own copy's joints
    jnt_of_act = m.actuator_trnid[batch.ctrl_idx.ravel(), 0]
    assert np.array_equal(m.jnt_qposadr[jnt_of_act], batch.qpos_idx.ravel())
    assert m.opt.integrator == velocity.model.opt.integrator


@pytest.mark.parametrize("substeps", [1, None])
def test_constant_policy_matches_single_integrator(velocity, substeps):
    # x' = u with a velocity servo of time constant tau: x(T) = x0 + u T - tau u (1 - e^{-T/tau})
    rng = np.random.default_rng(1)
    X0 = rng.uniform(-0.5, 0.5, (25, 2))
    u = np.array([0.3, -0.7])
    T, dt = 1.0, 0.05
    res = simulate_closed_loop(velocity, lambda X, t: np.tile(u, (X.shape[0], 1)), X0, T, dt,
                               progress=False, substeps=substeps)
    tau = velocity.time_constant
    assert res.X.shape == (25, 21, 2) and res.U.shape == (25, 20, 2)
    exact = X0 + u * T
    # the only deviation from x0 + u t is the servo lag, bounded by tau |u|
    assert np.max(np.abs(res.X[:, -1] - exact)) <= 1.01 * tau * np.max(np.abs(u))
    assert np.allclose(res.t, np.arange(21) * dt)


def test_linear_policy_matches_zero_order_hold_solution(velocity):
    # u = -k x held over each period: x_{j+1} = (1 - k dt) x_j for the single integrator
    k, dt, T = 2.0, 0.05, 2.0
    rng = np.random.default_rng(2)
    X0 = rng.uniform(-0.4, 0.4, (30, 2))  # |k x| <= 0.8 < u_max: no saturation
    res = simulate_closed_loop(velocity, lambda X, t: -k * X, X0, T, dt, progress=False)
    steps = np.arange(res.t.size)
    exact = X0[:, None, :] * (1 - k * dt) ** steps[None, :, None]
    tau = velocity.time_constant
    # lag error per period tau |u_j - u_{j-1}|; summed over a monotone decay <= tau (|u0| + k|x0|)
    bound = 1.5 * tau * 2 * k * np.max(np.abs(X0))
    assert np.max(np.abs(res.X - exact)) <= bound


def test_batched_equals_independent_single_robot_models(velocity):
    c = np.array([0.5, -0.5])

    def policy(X, t):
        return np.clip(5.0 * (c - X) + 0.3 * np.sin(t), -1.0, 1.0)

    X0 = np.random.default_rng(3).uniform(-1, 1, (6, 2))
    res = simulate_closed_loop(velocity, policy, X0, 3.0, 0.1, progress=False)
    ref = simulate_loop_reference(velocity, policy, X0, 3.0, 0.1)
    assert np.max(np.abs(res.X - ref)) <= 1e-12


def test_force_robot_full_state(velocity):
    force = load_robot("force")
    X0 = np.hstack([np.random.default_rng(4).uniform(-0.5, 0.5, (5, 2)), np.zeros((5, 2))])

    def pd(X, t):
        return np.clip(-2.0 * X[:, :2] - 1.0 * X[:, 2:], -1, 1)

    res = simulate_closed_loop(force, pd, X0, 1.0, 0.05, progress=False)
    assert res.substeps == round(0.05 / force.timestep)
    ref = simulate_loop_reference(force, pd, X0, 1.0, 0.05)
    assert res.X.shape == (5, 21, 4)
    assert np.max(np.abs(res.X - ref)) <= 1e-12
    # velocity is the derivative of position: mean velocity over the run ~ displacement / T
    disp = res.X[:, -1, :2] - res.X[:, 0, :2]
    mean_v = np.trapezoid(res.X[:, :, 2:], res.t, axis=1)
    assert np.allclose(disp, mean_v, atol=0.05 * np.max(np.abs(disp)) + 1e-6)


def test_bad_policy_and_states_give_clear_errors(velocity):
    X0 = np.zeros((3, 2))
    with pytest.raises(DensnavError, match="shape"):
        simulate_closed_loop(velocity, lambda X, t: np.zeros((3, 3)), X0, 0.2, 0.1,
                             progress=False)
    with pytest.raises(DensnavError, match="NaN"):
        simulate_closed_loop(velocity, lambda X, t: np.full((3, 2), np.nan), X0, 0.2, 0.1,
                             progress=False)
    with pytest.raises(DensnavError, match="X0"):
        simulate_closed_loop(velocity, lambda X, t: X, np.zeros((3, 4)), 0.2, 0.1,
                             progress=False)
    with pytest.raises(DensnavError, match="control_dt"):
        simulate_closed_loop(velocity, lambda X, t: X, X0, 0.2, 0.0, progress=False)


def test_copy_count_and_timestep_recorded(velocity):
    res = simulate_closed_loop(velocity, lambda X, t: -X, np.zeros((2, 2)), 0.5, 0.1,
                               progress=False, timestep=0.02)
    assert res.substeps == 5 and res.timestep == pytest.approx(0.02)
    assert res.settings["n_rollouts"] == 2
    assert mujoco.mj_stateSize(velocity.model, mujoco.mjtState.mjSTATE_QPOS) == 2


def test_physics_resolution_is_measured_per_robot():
    """One physics step per control period only where measured exact. For the velocity servo
    (implicitfast) one step per period offsets each period's displacement by
    tau^2 / (tau + dt) |v_prev - u| <= 2 tau^2 / dt against the refined steps, at most K of them
    over the probe's K periods; the force robot's implicit damping and the flow robot's
    current are first-order in the step and are not exact."""
    dt = 0.1
    vel = physics_resolution(load_robot("velocity"), dt)
    tau = load_robot("velocity").time_constant
    assert vel.substeps == 1 and vel.exact_at_control_dt is True
    assert vel.error_at_control_dt <= _PROBE["periods"] * 2 * tau**2 / dt / 2.0  # width 2
    for name in ("force", "flow", "flow:river"):
        res = physics_resolution(load_robot(name), dt)
        assert res.substeps == 20 and res.exact_at_control_dt is False, name
        assert res.error_at_control_dt >= 10 * max(EXACT_TOLERANCE,
                                                   2 * res.error_at_robot_timestep), name
        assert "robot's own timestep" in res.reason
    given = simulate_closed_loop(load_robot("force"), lambda X, t: np.zeros((2, 2)),
                                 np.zeros((2, 4)), 0.2, dt, progress=False, substeps=1)
    assert given.settings["physics"]["exact_at_control_dt"] is None
    assert "given by the caller" in given.settings["physics"]["reason"]
