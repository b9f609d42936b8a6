"""Problem specification: shipped files, vocabulary, derived quantities, bad input."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import numpy as np
import pytest

from densnav.benchmark import SUITE_DIR
from densnav_data.errors import DensnavError
from estimation.quadrature import box_quadrature
from synthesis.chain.grid import CellGrid
from synthesis.problem import NavigationProblem

PROBLEMS = Path(__file__).resolve().parents[1] / "synthesis" / "problems"
WIDE = PROBLEMS / "example2-wide.toml"


def wide_dict() -> dict:
    return tomllib.loads(WIDE.read_text())


@pytest.mark.parametrize("name", ["example2-wide", "example2-narrow", "example1"])
def test_shipped_problems_load_and_round_trip(name):
    p = NavigationProblem.from_toml(PROBLEMS / f"{name}.toml")
    q = NavigationProblem.from_dict(p.to_dict())
    assert q.to_dict() == p.to_dict()
    X = p.box.sample(np.random.default_rng(0), 50)
    np.testing.assert_array_equal(p.objective_density(X, 3.0), q.objective_density(X, 3.0))
    assert p.name == name


def test_example2_is_the_paper():
    p = NavigationProblem.from_toml(WIDE)
    (term,) = p.terms
    assert term.basis.kind == "gaussian"
    np.testing.assert_array_equal(term.basis.center, [0.5, -0.5])
    assert term.basis.scale == 2.0 and term.order == 1
    np.testing.assert_allclose(term.weight.coefficients, [-0.01])
    np.testing.assert_array_equal(p.initial.center, [0.5, 0.5])
    assert p.initial.radius**2 == pytest.approx(8.0)
    # the contract's trivial bound (int delta_0) max b / lambda = 234.6
    assert p.initial.mass / 0.01 == pytest.approx(234.7, abs=0.1)


def test_masses_match_closed_forms():
    narrow = NavigationProblem.from_toml(PROBLEMS / "example2-narrow.toml")
    # bump inside the box: int (1 - r^2/R^2)^4 over the disk = pi R^2 / 5
    assert narrow.initial.mass == pytest.approx(np.pi * 0.09 / 5, rel=1e-9)
    wide = NavigationProblem.from_toml(WIDE)
    q = box_quadrature(wide.box, 5)  # degree-8 polynomial on the box: 5 Gauss nodes are exact
    assert wide.initial.mass == pytest.approx(q.integrate(wide.initial.pdf(q.points)), rel=1e-12)


def test_sampling_follows_delta0():
    p = NavigationProblem.from_toml(PROBLEMS / "example2-narrow.toml")
    rng = np.random.default_rng(1)
    X = p.initial.sample(rng, 4000)
    assert np.all(p.initial.pdf(X) > 0)
    # E||x - c0||^2 for (1 - r^2/R^2)^4 on a disk: R^2 int s^3 (1-s^2)^4 / int s (1-s^2)^4 = R^2/6
    r2 = np.sum((X - [0.5, 0.5]) ** 2, axis=1)
    assert r2.mean() == pytest.approx(0.09 / 6, abs=4 * r2.std() / np.sqrt(4000))
    same = p.initial.sample(np.random.default_rng(1), 4000)
    np.testing.assert_array_equal(X, same)


def _weight(spec):
    d = wide_dict()
    d["objective"][0]["weight"] = spec
    return NavigationProblem.from_dict(d).terms[0].weight


def test_weights_know_their_ode():
    t = np.linspace(0, 20, 101)
    w = _weight({"kind": "exp_cos", "rate": 0.3, "omega": 2.0, "amplitude": 1.5})
    np.testing.assert_allclose(w.value(t), 1.5 * np.exp(-0.3 * t) * np.cos(2 * t), atol=1e-12)
    assert w.order == 2
    # w'' = -(lambda^2 + omega^2) w - 2 lambda w'
    np.testing.assert_allclose(w.coefficients, [-(0.09 + 4.0), -0.6])
    np.testing.assert_allclose(w.derivatives_at_zero(2), [1.5, -0.45, 1.5 * (0.09 - 4.0)])
    assert w.decay_rate == pytest.approx(0.3)
    env = w.envelope_constants(1)
    tt = np.linspace(0, 40, 4001)
    assert np.all(np.abs(w.value(tt)) * np.exp(0.3 * tt) <= env[0] + 1e-12)
    s = _weight({"kind": "sum", "terms": [{"kind": "exp", "rate": 1.0},
                                         {"kind": "sin", "omega": 3.0}]})
    np.testing.assert_allclose(s.value(t), np.exp(-t) + np.sin(3 * t), atol=1e-12)
    assert s.order == 3
    pr = _weight({"kind": "product", "terms": [{"kind": "exp", "rate": 0.5},
                                              {"kind": "cos", "omega": 1.0}]})
    np.testing.assert_allclose(pr.value(t), np.exp(-0.5 * t) * np.cos(t), atol=1e-12)
    ode = _weight({"kind": "ode", "coefficients": [-4.0, 0.0], "initial": [1.0, 0.0]})
    np.testing.assert_allclose(ode.value(t), np.cos(2 * t), atol=1e-10)
    assert ode.integral() == pytest.approx(0.0, abs=1e-12)
    assert _weight({"kind": "exp", "rate": 0.01}).integral() == pytest.approx(100.0)


def test_objective_density_and_regions():
    d = wide_dict()
    d["objective"].append({"basis": {"kind": "disk", "center": [0.0, 0.0], "radius": 0.5},
                           "weight": {"kind": "exp", "rate": 0.1}})
    d["unsafe"] = [{"kind": "box", "lo": [-0.9, 0.2], "hi": [-0.5, 0.6], "gamma": 0.1}]
    p = NavigationProblem.from_dict(d)
    X = np.array([[0.5, -0.5], [0.0, 0.1], [-0.7, 0.4]])
    m = p.objective_density(X, 2.0)
    expect = np.exp(-0.02) * np.exp(-2 * np.sum((X - [0.5, -0.5]) ** 2, 1)) + np.exp(-0.2) * (
        np.sum(X**2, 1) <= 0.25)
    np.testing.assert_allclose(m, expect)
    assert p.weights([0.0, 1.0]).shape == (2, 2)
    np.testing.assert_array_equal(p.unsafe[0].contains(X), [False, False, True])
    assert p.unsafe[0].kind == "box" and p.unsafe[0].gamma == 0.1
    assert p.stabilization == {"kind": "none"}


def test_region_depth_is_the_signed_gap_and_its_gradient():
    """depth(X): positive inside, the distance to the boundary (disk: r - |x - c|; box: the
    smallest gap to a face), sign-consistent with contains(), gradient = finite differences."""
    d = wide_dict()
    d["unsafe"] = [{"kind": "disk", "center": [-0.4, -0.5], "radius": 0.3, "gamma": 0.0},
                   {"kind": "box", "lo": [-0.9, 0.2], "hi": [-0.5, 0.6], "gamma": 0.0}]
    disk, box = NavigationProblem.from_dict(d).unsafe
    depth, grad = disk.depth(np.array([[-0.4, -0.35], [0.1, -0.5]]))
    np.testing.assert_allclose(depth, [0.15, -0.2], atol=1e-11)
    np.testing.assert_allclose(grad, [[0.0, -1.0], [-1.0, 0.0]], atol=1e-11)
    depth, grad = box.depth(np.array([[-0.8, 0.45], [-0.7, 0.9]]))
    np.testing.assert_allclose(depth, [0.1, -0.3])
    np.testing.assert_allclose(grad, [[1.0, 0.0], [0.0, -1.0]])
    X = np.random.default_rng(5).uniform(-1, 1, (400, 2))
    h = 1e-6
    for reg in (disk, box):
        depth, grad = reg.depth(X)
        np.testing.assert_array_equal(depth >= 0, reg.contains(X))
        for k in range(2):
            e = np.zeros(2)
            e[k] = h
            fd = (reg.depth(X + e)[0] - reg.depth(X - e)[0]) / (2 * h)
            smooth = np.abs(fd - grad[:, k]) < 1e-5  # box: kinks where two gaps tie
            assert smooth.mean() > 0.97


def _bad(mutate, match):
    d = wide_dict()
    mutate(d)
    with pytest.raises(DensnavError, match=match):
        NavigationProblem.from_dict(d)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d.update(colour="red"), r"unknown key.*colour"),
        (lambda d: d["initial"].update(sigma=1.0), r"initial: unknown key.*sigma"),
        (lambda d: d["objective"][0]["basis"].update(kind="sinc"), r"objective\[0\]\.basis\.kind"),
        (lambda d: d["objective"][0]["weight"].update(kind="tanh"),
         r"objective\[0\]\.weight\.kind"),
        (lambda d: d["objective"][0]["basis"].update(center=[1.5, 0.0]), r"basis\.center.*outside"),
        (lambda d: d["initial"].update(center=[0.5, 2.0]), r"initial\.center.*outside"),
        (lambda d: d.update(unsafe=[{"kind": "disk", "center": [0, 0.5], "radius": 0.1,
                                     "gamma": -1.0}]), r"unsafe\[0\]\.gamma: must be >= 0"),
        (lambda d: d.update(unsafe=[{"kind": "disk", "center": [0, 0.5], "radius": 0.1}]),
         r"unsafe\[0\].*gamma"),
        (lambda d: d.update(u_max=0.0), r"u_max: must be > 0"),
        (lambda d: d.update(u_max=-1.0), r"u_max: must be > 0"),
        (lambda d: d["objective"][0]["weight"].update(rate=-0.1), r"weight\.rate: must be > 0"),
        (lambda d: d["objective"][0].update(weight={"kind": "ode", "coefficients": [1.0],
                                                    "initial": [1.0]}), r"grows in time"),
        (lambda d: d["domain"].update(hi=[1.0, 1.0, 1.0]), r"domain\.hi: expected 2"),
        (lambda d: d.pop("u_max"), r"missing required key.*u_max"),
        (lambda d: d["synthesis"].update(dictonary="x"), r"synthesis: unknown key"),
        (lambda d: d.update(equilibrium=[3.0, 0.0]), r"equilibrium.*outside"),
        (lambda d: d.update(robot="my.xml"), r"robot_kind: robot 'my.xml' is not built"),
        (lambda d: d.update(robot_kind="force"), r"robot_kind 'force' contradicts"),
        (lambda d: d.update(robot_kind="walking"), r"robot kind 'walking' is not one of"),
        (lambda d: d.update(u_max=[1.0, 1.0, 1.0]), r"u_max has 3 entries, the robot has 2"),
    ],
)
def test_bad_input_names_the_field(mutate, match):
    _bad(mutate, match)


def test_bad_toml_file(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text("name = \n")
    with pytest.raises(DensnavError, match="not valid TOML"):
        NavigationProblem.from_toml(f)
    with pytest.raises(DensnavError, match="no such problem file"):
        NavigationProblem.from_toml(tmp_path / "missing.toml")
    d = copy.deepcopy(wide_dict())
    d["unsafe"] = [{"kind": "disk", "center": [0.0, 0.0], "radius": 0.2, "gamma": 0.0}]
    with pytest.raises(DensnavError, match="contains the equilibrium"):
        NavigationProblem.from_dict(d)


def test_other_initial_densities(tmp_path):
    d = wide_dict()
    d["initial"] = {"kind": "uniform", "lo": [0.0, 0.0], "hi": [1.0, 0.5], "amplitude": 2.0}
    p = NavigationProblem.from_dict(d)
    assert p.initial.mass == pytest.approx(1.0)
    X = p.initial.sample(np.random.default_rng(0), 500)
    assert np.all((X >= [0, 0]) & (X <= [1, 0.5]))
    d["initial"] = {"kind": "gaussian", "center": [0.0, 0.0], "std": 0.2, "normalize": True}
    p = NavigationProblem.from_dict(d)
    assert p.initial.mass == pytest.approx(1.0, rel=1e-9)
    q = box_quadrature(p.box, 60)
    assert q.integrate(p.initial.pdf(q.points)) == pytest.approx(1.0, rel=1e-6)
    pts = np.random.default_rng(1).uniform(-0.5, 0.5, (40, 2))
    np.save(tmp_path / "x0.npy", pts)
    f = tmp_path / "p.toml"
    f.write_text(WIDE.read_text().replace(
        'kind = "bump"\ncenter = [0.5, 0.5]\nradius = 2.8284271247461903',
        'kind = "samples"\nfile = "x0.npy"\nmass = 3.0'))
    p = NavigationProblem.from_toml(f)
    assert p.initial.kind == "samples" and p.initial.mass == 3.0
    S = p.initial.sample(np.random.default_rng(2), 100)
    assert set(map(tuple, S)) <= set(map(tuple, pts))
    pts[0] = [5.0, 0.0]
    np.save(tmp_path / "x0.npy", pts)
    with pytest.raises(DensnavError, match="outside the domain"):
        NavigationProblem.from_toml(f)


def test_robot_kind_gives_the_inputs_and_u_max_is_one_array_of_them():
    """The robot kind is the problem's own attribute (built-in robots imply theirs, a user MJCF
    states it); u_max is normalised once to one bound per input."""
    wide = NavigationProblem.from_toml(PROBLEMS / "example2-wide.toml")
    assert wide.robot_kind.name == "velocity" and wide.n_inputs == wide.n_positions == 2
    np.testing.assert_array_equal(wide.u_max, [1.0, 1.0])
    assert wide.u_max_as_given == 1.0
    force = NavigationProblem.from_toml(PROBLEMS / "suite" / "force-example2.toml")
    assert force.robot_kind.name == "force" and force.n_dims == 4
    assert force.n_inputs == force.n_positions == 2 and force.u_max.shape == (2,)
    spec = wide.to_dict() | {"robot": "my_robot.xml", "robot_kind": "force",
                             "domain": {"lo": [-1.0] * 4, "hi": [1.0] * 4}}
    spec["initial"] = {"kind": "uniform"}
    spec["equilibrium"] = [0.0] * 4
    spec["objective"] = [{"basis": {"kind": "gaussian", "center": [0.5, -0.5, 0.0, 0.0],
                                    "scale": 2.0}, "weight": {"kind": "exp", "rate": 0.01}}]
    custom = NavigationProblem.from_dict(spec)
    assert custom.robot_kind.name == "force" and custom.n_inputs == 2


def test_uniform_cell_masses_are_the_exact_overlaps():
    """A uniform delta_0 narrower than a cell: each cell gets its overlap volume times the
    density, and the masses sum to int delta_0; the 2-point Gauss rule counts the whole
    velocity cell when both nodes fall in the +-0.05 support (0.143 for 0.1 per velocity axis,
    about twice the mass)."""
    p = NavigationProblem.from_toml(SUITE_DIR / "force-pillar.toml")
    grid = CellGrid.from_cells(p.box, [22, 22, 21, 21])
    d = p.initial.cell_masses(grid, 2)
    assert d.sum() == pytest.approx(p.initial.mass, rel=1e-12)
    gauss = grid.cell_average(p.initial.pdf, 2) * grid.cell_volume
    assert gauss.sum() > 1.5 * p.initial.mass
    # the velocity cell centred on v = 0 holds the whole support on both velocity axes
    assert d.reshape(grid.shape)[:, :, 10, 10].sum() == pytest.approx(p.initial.mass, rel=1e-12)
    # a position cell inside [0.35, 0.65] x [0.45, 0.65]: its full area times 0.1 x 0.1
    density = p.initial.mass / (0.3 * 0.2 * 0.1 * 0.1)
    centre = grid.cell_of(np.array([[0.5, 0.55, 0.0, 0.0]]))[0]
    assert d[centre] == pytest.approx(grid.h[0] * grid.h[1] * 0.01 * density, rel=1e-12)
