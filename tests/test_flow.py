"""A robot in a flow: the fields, the forcing through qfrc_applied, collection and closed loop
against the ODE x' = w(x) + u (real MuJoCo)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import central_differences
from scipy.integrate import solve_ivp

from densnav import benchmark as bs
from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.flows import River, Vortex, flow_from_dict, parse_flow
from densnav_data.geometry import Box
from estimation.operators import analytic_model, flow_operators
from sim.batched import simulate_closed_loop, simulate_loop_reference
from sim.collect import collect
from sim.flow import FlowForcing
from sim.robots import load_robot
from synthesis.actuation import (
    ROBOT_KINDS,
    analytic_for_robot,
    analytic_operators,
    kind_of_description,
)
from synthesis.problem import NavigationProblem
from synthesis.safety import BarrierFilter

GRID = Box.cube(2).grid(41)
PROBLEMS = Path(__file__).resolve().parents[1] / "synthesis" / "problems"


@pytest.mark.parametrize("field", [Vortex(), Vortex(1.3, 0.4, 0.2, -0.1), River(),
                                   River(0.8, 0.7, 0.2)])
def test_field_jacobian_divergence_and_round_trip(field):
    X = GRID + 1e-3  # off the river's kinks at |y - y0| = half_width
    J = field.jacobian(X)
    np.testing.assert_allclose(J, central_differences(field.velocity, X, 1e-6), atol=1e-8)
    np.testing.assert_allclose(J[:, 0, 0] + J[:, 1, 1], 0.0, atol=1e-14)  # incompressible
    assert np.max(np.linalg.norm(field.velocity(Box.cube(2, 3).grid(201)), axis=1)) <= (
        field.peak_speed * (1 + 1e-12))
    assert parse_flow(field.spec) == field == flow_from_dict(field.to_dict())


def test_flow_specs_and_robot_names():
    assert parse_flow("vortex") == Vortex() and parse_flow("river:speed=0.3") == River(0.3)
    for spec, msg in [("eddy", "kind must be one of vortex, river"),
                      ("vortex:size=2", "expected name=value with name in strength"),
                      ("vortex:core=abc", "core must be a number, got 'abc'"),
                      ("vortex:core=0", "core must be a finite number > 0")]:
        with pytest.raises(DensnavError, match=msg):
            parse_flow(spec)
    r = load_robot("flow:river:speed=0.5")
    assert r.flow == River(0.5) and r.describe()["flow"]["speed"] == 0.5
    assert load_robot("flow").flow == Vortex() and load_robot("velocity").flow is None
    assert load_robot("flow").model_hash != load_robot("velocity").model_hash
    with pytest.raises(DensnavError, match="needs a velocity-servo robot with position state"):
        load_robot("force", flow="vortex")
    ops = analytic_model("analytic:flow-vortex:strength=1.5")
    assert ops.name == f"analytic:flow-{Vortex(1.5).spec}"
    F = ops.fields(GRID)
    np.testing.assert_array_equal(F[:, 0], Vortex(1.5).velocity(GRID))
    np.testing.assert_array_equal(F[:, 1:], np.broadcast_to(np.eye(2), (len(GRID), 2, 2)))
    assert analytic_for_robot(r.describe()).name == flow_operators(River(0.5)).name
    with pytest.raises(DensnavError, match="unknown analytic model 'analytic:flow'"):
        analytic_model("analytic:flow")


def _jacobian_bound(field) -> float:
    return float(np.max(np.linalg.norm(field.jacobian(Box.cube(2).grid(201)), ord=2, axis=(1, 2))))


def test_collected_qvel_is_the_current_plus_the_input(tmp_path):
    """qvel at a sample is the mean velocity of the last physics step, u + w at the step's
    midpoint: |qvel - u - w(x)| <= h/2 max||dw/dx|| max|u + w| (plus O(h^2))."""
    robot = load_robot("flow")
    r = collect(tmp_path / "f.zarr", robot, n_episodes=12, n_steps=30, seed=4, progress=False)
    ds = TrajectoryDataset.open(r.path)
    assert ds.attrs["robot"]["flow"] == Vortex().to_dict()
    assert "q + h/2 (u + w(q))" in ds.attrs["flow_forcing"]
    err = np.linalg.norm(ds.xdot - ds.u - robot.flow.velocity(ds.x), axis=1)
    speed = np.sqrt(2) + robot.flow.peak_speed
    bound = 0.5 * robot.timestep * _jacobian_bound(robot.flow) * speed
    assert err.max() <= 1.05 * bound, (err.max(), bound)
    assert err.max() >= 0.2 * bound  # the bias is really there (the data is MuJoCo's)
    # bit-identical whatever the threads / batch size
    r2 = collect(tmp_path / "g.zarr", robot, n_episodes=12, n_steps=30, seed=4, progress=False,
                 threads=1, batch=5)
    d2 = TrajectoryDataset.open(r2.path)
    assert np.array_equal(ds.x, d2.x) and np.array_equal(ds.xdot, d2.xdot)


def test_zero_current_is_the_velocity_robot(tmp_path):
    kw = dict(n_episodes=4, n_steps=15, seed=2, progress=False)
    a = collect(tmp_path / "a.zarr", load_robot("velocity", flow=River(0.0)), **kw)
    b = collect(tmp_path / "b.zarr", "velocity", **kw)
    assert np.array_equal(TrajectoryDataset.open(a.path).x, TrajectoryDataset.open(b.path).x)


def test_closed_loop_follows_the_ode():
    """Drifting with the current (u = 0) from rest: MuJoCo against x' = w(x). The deviation is
    the servo lag, tau |w| from the start at rest plus tau |d/dt w(x(t))| <= tau max||J|| |w|
    over T (the servo trails a target that moves along the path), plus the midpoint rule's
    global error T h^2 max||J||^2 max|w| / 6 (local error h^3/6 |w''| per step)."""
    robot = load_robot("flow")
    X0 = np.random.default_rng(0).uniform(-0.7, 0.7, (6, 2))
    T, dt = 2.0, 0.1
    res = simulate_closed_loop(robot, lambda X, t: np.zeros_like(X), X0, T, dt, progress=False)
    assert res.substeps == 20 and res.settings["physics"]["exact_at_control_dt"] is False
    ref = np.stack([solve_ivp(lambda t, y: robot.flow.velocity(y[None])[0], (0, T), x0,
                              t_eval=res.t, method="DOP853", rtol=1e-12, atol=1e-13).y.T
                    for x0 in X0])
    h, J, w = robot.timestep, _jacobian_bound(robot.flow), robot.flow.peak_speed
    bound = robot.time_constant * w * (1 + J * T) + T * h**2 * J**2 * w / 6
    assert np.abs(res.X - ref).max() <= bound, (np.abs(res.X - ref).max(), bound)
    # the batched model equals independent single-robot models, current included
    def policy(X, t):
        return np.clip(2.0 * (np.array([0.5, -0.5]) - X), -1, 1)

    a = simulate_closed_loop(robot, policy, X0, 1.0, dt, progress=False)
    b = simulate_loop_reference(robot, policy, X0, 1.0, dt)
    assert np.abs(a.X - b).max() <= 1e-12


def test_forcing_gain_is_the_servo_feedback():
    f = FlowForcing.for_robot(load_robot("flow"))
    np.testing.assert_array_equal(f.gain, [1e4, 1e4])
    with pytest.raises(DensnavError, match="has no current"):
        FlowForcing.for_robot(load_robot("velocity"))
    with pytest.raises(DensnavError, match="scheme must be one of"):
        FlowForcing(Vortex(), f.gain, f.u_min, f.u_max, scheme="rk4")


def _flow_problem(robot: str = "flow:river:speed=0.8", **extra) -> NavigationProblem:
    spec = NavigationProblem.from_toml(PROBLEMS / "example2-wide.toml").to_dict()
    return NavigationProblem.from_dict(spec | {"robot": robot} | extra)


def test_flow_is_a_robot_kind_with_its_current_as_model():
    """A problem on the built-in flow robot is of kind flow (x = q, m = n = 2, u_max one bound
    per input), its model-based operators are x' = w(x) + u with the current of its name, and
    what assumes x' = u (the barrier filter) refuses it."""
    problem = _flow_problem()
    kind = problem.robot_kind
    assert kind is ROBOT_KINDS["flow"] and kind.current and not kind.single_integrator
    assert problem.n_inputs == problem.n_positions == 2
    np.testing.assert_array_equal(problem.u_max, [1.0, 1.0])
    ops = analytic_operators(problem)
    assert ops.name == flow_operators(River(0.8)).name
    np.testing.assert_array_equal(ops.fields(GRID), flow_operators(River(0.8)).fields(GRID))
    assert analytic_operators(_flow_problem("flow")).name == flow_operators(Vortex()).name
    with pytest.raises(DensnavError, match="the velocity robot \\(x' = u\\); the flow robot"):
        BarrierFilter(lambda X, t: np.zeros_like(X), problem)
    for robot, extra, msg in [
        ("flow:eddy", {}, "robot 'flow:eddy': flow 'eddy': kind must be one of"),
        ("flow", {"robot_kind": "velocity"}, "robot_kind 'velocity' contradicts the built-in"),
        ("my_robot.xml", {"robot_kind": "flow"}, "is the built-in robot in a current"),
    ]:
        with pytest.raises(DensnavError, match=msg):
            _flow_problem(robot, **extra)
    # the recorded descriptions of the built-in robots name their kinds and models
    described = {name: load_robot(name).describe() for name in ("velocity", "force", "flow")}
    assert [kind_of_description(d).name for d in described.values()] == list(described)
    assert analytic_for_robot(described["velocity"]).name == "analytic:single-integrator"
    assert analytic_for_robot(described["flow"]).name == flow_operators(Vortex()).name
    assert kind_of_description({"name": "velocity"}).name == "velocity"
    assert kind_of_description(None) is None


def test_benchmark_runs_flow_problems_on_their_current():
    """The suite's model-based backend integrates the problem robot's current: with u = 0 the
    rollouts drift with the river, x(t) = x0 + t w(x0) (w is constant along x)."""
    problem = _flow_problem()
    X0 = bs.initial_states(problem, 6, 0)
    settings = bs.SuiteSettings(n_rollouts=6, horizon=1.0, control_dt=0.1, backend="rk4",
                                quiet=True)
    ev = bs.evaluate_policy(problem, lambda X, t: np.zeros_like(X), X0, settings)
    drift = X0 + 1.0 * River(0.8).velocity(X0)
    np.testing.assert_allclose(ev.X[:, -1], drift, rtol=0, atol=1e-12)
