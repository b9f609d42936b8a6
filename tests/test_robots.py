"""Robots: built-in models, user MJCF validation, state mapping, velocity tracking (real MuJoCo)."""

from __future__ import annotations

import mujoco
import mujoco.rollout
import numpy as np
import pytest

import sim
import sim.robots
from densnav_data.errors import DensnavError
from sim.robots import FULL_SPEC, load_robot, state_component_slice

USER_OK = """
<mujoco model="mine">
  <option timestep="0.01"/>
  <worldbody><body name="b">
    <joint name="px" type="slide" axis="1 0 0" damping="2"/>
    <joint name="py" type="slide" axis="0 1 0" damping="2"/>
    <geom type="sphere" size="0.05" mass="2" contype="0" conaffinity="0"/>
  </body></worldbody>
  <actuator>
    <motor name="a" joint="px" ctrlrange="-3 3"/>
    <motor name="b" joint="py" ctrlrange="-3 3"/>
  </actuator>
</mujoco>
"""


def test_builtin_velocity_robot():
    r = load_robot()
    assert r.name == "velocity" and r.state_kind == "position"
    assert (r.n_state, r.n_inputs) == (2, 2)
    assert r.state_names == ["x", "y"] and r.control_names == ["ux", "uy"]
    np.testing.assert_array_equal(r.u_max, [1.0, 1.0])
    np.testing.assert_array_equal(r.u_min, [-1.0, -1.0])
    assert r.box.lo == (-1.0, -1.0) and r.box.hi == (1.0, 1.0)
    assert r.model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    # time constant mass / kv well under the default control period 0.05 s
    assert r.time_constant == pytest.approx(1.0 / 10000.0)
    assert r.time_constant < 0.05 / 100
    assert len(r.model_hash) == 64 and r.model_hash == load_robot("velocity").model_hash


def test_builtin_force_robot():
    r = load_robot("force")
    assert r.state_kind == "full" and r.n_state == 4 and r.time_constant is None
    assert r.state_names == ["x", "y", "vx", "vy"]
    assert r.box.lo == (-1.0, -1.0, -2.0, -2.0) and r.box.hi == (1.0, 1.0, 2.0, 2.0)
    assert r.model_hash != load_robot("velocity").model_hash


def test_state_slices_match_mujoco_layout():
    """Slices from mj_stateSize agree with mj_getState on a data with known qpos/qvel/time."""
    r = load_robot("force")
    d = mujoco.MjData(r.model)
    d.qpos[:] = [0.3, -0.4]
    d.qvel[:] = [1.5, -0.5]
    d.time = 2.5
    row = np.empty(r.n_full)
    mujoco.mj_getState(r.model, d, row, FULL_SPEC)
    np.testing.assert_array_equal(row[r.slices["qpos"]], d.qpos)
    np.testing.assert_array_equal(row[r.slices["qvel"]], d.qvel)
    assert row[r.slices["time"]][0] == 2.5
    np.testing.assert_array_equal(r.state_from_mj(row[None])[0], [0.3, -0.4, 1.5, -0.5])
    sl = state_component_slice(r.model, mujoco.mjtState.mjSTATE_QVEL)
    assert sl.stop - sl.start == r.model.nv
    with pytest.raises(ValueError):
        state_component_slice(r.model, 6)  # two bits


@pytest.mark.parametrize("name", ["velocity", "force"])
def test_state_round_trip(name):
    r = load_robot(name)
    X = r.box.sample(np.random.default_rng(1), 7)
    S = r.mj_from_state(X)
    assert S.shape == (7, r.n_full)
    np.testing.assert_array_equal(r.state_from_mj(S), X)
    # the rows are valid rollout initial states
    state, _ = mujoco.rollout.rollout(r.model, mujoco.MjData(r.model), S, np.zeros((7, 3, 2)))
    assert state.shape == (7, 3, r.n_full)


def test_user_mjcf_accepted(tmp_path):
    p = tmp_path / "mine.xml"
    p.write_text(USER_OK)
    r = load_robot(p)
    assert r.path == p and r.state_kind == "full" and r.n_state == 4
    assert r.control_names == ["a", "b"] and r.state_names == ["px", "py", "vpx", "vpy"]
    np.testing.assert_array_equal(r.u_max, [3.0, 3.0])
    assert r.spec().compile().nq == 2
    assert load_robot(p, state_kind="position").n_state == 2


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda s: s.replace('name="py" type="slide"', 'name="py" type="hinge"'),
            "two slide joints, found 1 slide, 1 hinge",
        ),
        (
            lambda s: s.replace(
                '<joint name="py" type="slide" axis="0 1 0" damping="2"/>', ""
            ).replace('<motor name="b" joint="py" ctrlrange="-3 3"/>', ""),
            "two slide joints, found 1 slide",
        ),
        (
            lambda s: s.replace('<motor name="b" joint="py" ctrlrange="-3 3"/>', ""),
            "two actuators, found 1",
        ),
        (
            lambda s: s.replace('joint="py" ctrlrange', 'joint="px" ctrlrange'),
            "two different slide joints",
        ),
        (lambda s: s.replace("</mujoco>", ""), "MJCF does not compile"),
    ],
)
def test_user_mjcf_rejected(tmp_path, edit, message):
    p = tmp_path / "bad.xml"
    p.write_text(edit(USER_OK))
    with pytest.raises(DensnavError, match=message) as info:
        load_robot(p)
    assert str(p) in str(info.value) and "\n" not in str(info.value)


def test_unknown_robot():
    with pytest.raises(DensnavError, match="neither a built-in robot"):
        load_robot("no-such-robot")


def test_velocity_robot_tracks_its_command():
    """qvel follows u with the actuator time constant tau = mass / kv.

    Linear servo m v' = kv (u - v) under implicit Euler (implicitfast is exact implicit Euler
    for this linear damping) with step h: the error e = v - u contracts by r = 1 / (1 + h / tau)
    per physics step, so after the S = dt / h steps of a control period
        |qvel(t_k) - u_k| = r^S |qvel(t_{k-1}) - u_k|,
    and the displacement over the period is dt u_k + tau e_0 (1 - r^S), so the backward
    difference of the sampled positions obeys |(x_k - x_{k-1}) / dt - u_k| <= (tau / dt) |e_0|.
    (The continuous servo would give exp(-dt / tau) <= r^S.)
    """
    r = load_robot("velocity")
    tau, h, dt = r.time_constant, r.timestep, 0.05
    S = round(dt / h)
    rng = np.random.default_rng(3)
    n_ep, K = 4, 30
    U = rng.uniform(-1, 1, (n_ep, K, 2))
    S0 = r.mj_from_state(rng.uniform(-0.2, 0.2, (n_ep, 2)))
    state, _ = mujoco.rollout.rollout(r.model, mujoco.MjData(r.model), S0, np.repeat(U, S, axis=1))
    v = r.qvel_from_mj(state)  # every physics step
    q = r.state_from_mj(state)
    v_prev = np.concatenate([np.zeros((n_ep, 1, 2)), v[:, S - 1 :: S][:, :-1]], axis=1)
    q_prev = np.concatenate([r.state_from_mj(S0)[:, None], q[:, S - 1 :: S][:, :-1]], axis=1)
    e0 = np.abs(v_prev - U)
    contraction = (1.0 + h / tau) ** -S
    err = np.abs(v[:, S - 1 :: S] - U)
    assert np.all(err <= contraction * e0 * (1 + 1e-9) + 1e-14)
    # first physics step of each period: exact implicit-Euler factor (tolerance: roundoff)
    e1 = np.abs(v[:, 0::S] - U)
    np.testing.assert_allclose(e1, e0 / (1 + h / tau), rtol=1e-9, atol=1e-14)
    # backward difference of positions vs the held input
    fd = (q[:, S - 1 :: S] - q_prev) / dt
    assert np.all(np.abs(fd - U) <= (tau / dt) * e0 * (1 + 1e-6) + 1e-12)
    # and the lag is actually there (bound not vacuous): the largest jumps show ~tau/dt * e0
    big = e0 > 1.0
    np.testing.assert_allclose(np.abs(fd - U)[big], (tau / dt) * e0[big], rtol=1e-3)


def test_package_exports_resolve():
    for name in sim.__all__:
        assert getattr(sim, name) is not None, name
    assert sim.load_robot is sim.robots.load_robot
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        sim.nope  # noqa: B018
