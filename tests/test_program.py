"""The weak-form program: analytic identities, solvers, safety, relaxation flags, bad input."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

import synthesis.synthesizer as synthesize_mod
from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.dictionaries import make_dictionary
from estimation.edmd import GeneratorEDMD
from estimation.model import OperatorModel
from estimation.operators import double_integrator, single_integrator
from synthesis import NavigationProblem, synthesize_paper
from synthesis.program import build_program

PROBLEMS = Path(__file__).resolve().parents[1] / "synthesis" / "problems"
WIDE = PROBLEMS / "example2-wide.toml"
CONST = {"kind": "polynomial", "powers": [[0, 0]], "coefficients": [1.0]}


def wide_dict() -> dict:
    return tomllib.loads(WIDE.read_text())


@pytest.fixture(scope="module")
def wide_result():
    return synthesize_paper(NavigationProblem.from_toml(WIDE), single_integrator())


def test_weak_form_rows_match_the_pde_on_polynomials():
    """K = 1 equality rows equal int psi_i (A - lambda) rho for rho vanishing on the faces."""
    p = NavigationProblem.from_toml(WIDE)
    dic = make_dictionary("legendre:8", p.box)
    prog = build_program(p, single_integrator(), dic)
    q = prog.quad

    def rho_fun(X):
        return (1 - X[:, 0] ** 2) * (1 - X[:, 1] ** 2) * (1 + X[:, 0] - 2 * X[:, 0] * X[:, 1] ** 2)

    P = dic.eval(q.points)
    c = q.integrate(P * rho_fun(q.points)[:, None])  # exact: rho is in the span, Gram = I
    np.testing.assert_allclose(P @ c, rho_fun(q.points), atol=1e-10)
    u = np.array([1.0, -0.5])
    z = np.zeros(prog.lp.n_variables)
    blk = prog.densities[0]
    z[prog.lp.blocks[blk.name]] = c
    for j in range(2):
        z[prog.lp.blocks[blk.bar(j)]] = u[j] * c
    mats = prog.lp.matrices()
    g = next(g for g in prog.lp.groups if g.name.startswith("weak form"))
    lhs = mats["A_eq"][g.start:g.stop] @ z
    grad_rho = np.einsum("qdn,d->qn", dic.grad(q.points), c)
    A_rho = -grad_rho @ u  # -div(rho u) for constant u
    expect = q.integrate(P * (A_rho - 0.01 * rho_fun(q.points))[:, None])
    np.testing.assert_allclose(lhs, expect, atol=1e-10)
    np.testing.assert_allclose(mats["b_eq"][g.start:g.stop], -prog.d)


def test_constant_objective_is_mass_over_lambda():
    d = wide_dict()
    d["objective"][0]["basis"] = CONST
    p = NavigationProblem.from_dict(d)
    r = synthesize_paper(p, single_integrator())
    assert r.objective_predicted == pytest.approx(p.initial.mass / 0.01, rel=1e-6)


def test_proposition1_recurrence_is_exact_for_k2():
    """b = 1, w = exp(-lambda t) cos(omega t): J = mass lambda / (lambda^2 + omega^2) for any u."""
    d = wide_dict()
    d["objective"] = [{"basis": CONST, "weight": {"kind": "exp_cos", "rate": 0.5, "omega": 1.0}}]
    p = NavigationProblem.from_dict(d)
    r = synthesize_paper(p, single_integrator())
    assert r.program.relaxation
    assert any("relaxation" in n for n in r.notes)
    assert r.objective_predicted == pytest.approx(p.initial.mass * 0.5 / 1.25, rel=1e-5)


def test_non_decaying_weights_are_refused_by_the_lp():
    p = NavigationProblem.from_toml(PROBLEMS / "example1.toml")
    with pytest.raises(DensnavError, match="does not decay"):
        synthesize_paper(p, single_integrator())


def test_example2_prediction_and_solvers_agree(wide_result):
    r = wide_result
    assert r.status == "optimal"
    # docs/program.md: legendre / monomial degree 8 predicts J ~ 174.3 (grid-dependent by < 0.3%)
    assert r.objective_predicted == pytest.approx(174.0, rel=0.01)
    assert r.n_variables == 3 * 45
    assert r.program.lp.n_constraints == r.n_constraints
    clar = synthesize_paper(NavigationProblem.from_toml(WIDE), single_integrator(),
                            solver="clarabel")
    assert clar.objective_predicted == pytest.approx(r.objective_predicted, rel=1e-5)
    mono = synthesize_paper(NavigationProblem.from_toml(WIDE), single_integrator(),
                            dictionary="monomial:8")
    assert mono.controller.dictionary.spec == "ortho:monomial:8"
    assert mono.objective_predicted == pytest.approx(r.objective_predicted, rel=1e-5)


def test_osqp_reports_its_status():
    p = NavigationProblem.from_toml(WIDE)
    try:
        r = synthesize_paper(p, single_integrator(), solver="osqp",
                             solver_options={"max_iter": 3000})
    except DensnavError as exc:
        assert "status" in str(exc)
    else:
        assert r.status in ("optimal", "optimal_inaccurate")
        assert r.objective_predicted == pytest.approx(174.3, rel=0.1)


def test_certificate_does_not_bind_and_same_terms_merge(wide_result):
    d = wide_dict()
    d["stabilization"] = {"kind": "certificate"}
    r = synthesize_paper(NavigationProblem.from_dict(d), single_integrator())
    assert "certificate" in [b.name for b in r.program.densities]
    assert r.objective_predicted == pytest.approx(wide_result.objective_predicted, rel=1e-6)
    d = wide_dict()
    half = dict(d["objective"][0])
    half["basis"] = dict(half["basis"], amplitude=0.5)
    d["objective"] = [half, half]
    r2 = synthesize_paper(NavigationProblem.from_dict(d), single_integrator())
    assert len(r2.program.densities) == 1
    assert r2.objective_predicted == pytest.approx(wide_result.objective_predicted, rel=1e-6)


class _WeakOnly:
    """Operators that only offer a weak form (no fields): boundary fields are read off it."""

    n_dims, n_inputs = 2, 2

    def weak_form(self, dictionary, quad):
        return single_integrator().weak_form(dictionary, quad)


def test_weak_form_only_operators(wide_result):
    r = synthesize_paper(NavigationProblem.from_toml(WIDE), _WeakOnly())
    assert any("read off the weak form" in n for n in r.notes)
    assert r.objective_predicted == pytest.approx(wide_result.objective_predicted, rel=1e-6)


@pytest.mark.slow
def test_infeasible_programs_name_the_culprit():
    d = wide_dict()
    d["unsafe"] = [{"kind": "disk", "center": [0.5, 0.0], "radius": 0.2, "gamma": 0.0,
                    "name": "wall"}]
    with pytest.raises(DensnavError, match=r"infeasible.*'wall' has gamma = 0 but delta_0"):
        synthesize_paper(NavigationProblem.from_dict(d), single_integrator())
    d["unsafe"][0]["gamma"] = 1e-4
    with pytest.raises(DensnavError,
                       match=r"infeasible.*safety wall.*gamma = 0.0001 may be too small"):
        synthesize_paper(NavigationProblem.from_dict(d), single_integrator())


def test_infeasible_without_diagnosis_reports_the_status_only(monkeypatch):
    def no_search(*args, **kwargs):
        raise AssertionError("diagnose=False must skip the culprit search")

    monkeypatch.setattr(synthesize_mod, "_diagnose", no_search)
    d = wide_dict()
    d["unsafe"] = [{"kind": "disk", "center": [0.5, 0.0], "radius": 0.2, "gamma": 1e-4,
                    "name": "wall"}]
    with pytest.raises(DensnavError, match=r"status infeasible; the constraint responsible was "
                       r"not searched for .*`densnav synthesize --method paper`") as err:
        synthesize_paper(NavigationProblem.from_dict(d), single_integrator(), diagnose=False)
    assert "diagnose=False" not in str(err.value)  # no internal parameter in the message


def test_models_and_dictionaries_that_do_not_fit():
    p = NavigationProblem.from_toml(WIDE)
    with pytest.raises(DensnavError, match="state dimension 4 does not fit"):
        synthesize_paper(p, double_integrator())
    other = make_dictionary("legendre:4", Box((-2.0, -2.0), (2.0, 2.0)))
    with pytest.raises(DensnavError, match="differs from the problem domain"):
        synthesize_paper(p, single_integrator(), dictionary=other)
    with pytest.raises(DensnavError, match="solver 'gurobi'"):
        synthesize_paper(p, single_integrator(), solver="gurobi")
    with pytest.raises(DensnavError, match="does not parse"):
        synthesize_paper(p, single_integrator(), dictionary="chebyshev:3")


def test_projected_model_only_fits_its_own_dictionary():
    p = NavigationProblem.from_toml(WIDE)
    rng = np.random.default_rng(0)
    X = p.box.sample(rng, 4000)
    U = rng.uniform(-1, 1, (4000, 2))
    est = GeneratorEDMD("legendre:4", box=p.box).fit(X, U, U.copy())
    ops = OperatorModel.from_estimator(est).operators("projected")
    r = synthesize_paper(p, ops, dictionary="legendre:4")
    ref = synthesize_paper(p, single_integrator(), dictionary="legendre:4")
    assert r.objective_predicted == pytest.approx(ref.objective_predicted, rel=1e-6)
    with pytest.raises(DensnavError, match="cannot be used with legendre:8"):
        synthesize_paper(p, ops, dictionary="legendre:8")


def test_zero_flux_boundary_option(wide_result):
    p = NavigationProblem.from_toml(WIDE)
    r = synthesize_paper(p, single_integrator(), boundary_flux="zero")
    assert any(g.kind == "eq" and g.name.startswith("no outflow") for g in r.program.lp.groups)
    # deg-8 polynomials do not use inflow through the faces: the optimum is unchanged
    assert r.objective_predicted == pytest.approx(wide_result.objective_predicted, rel=1e-6)
    with pytest.raises(DensnavError, match="boundary_flux"):
        synthesize_paper(p, single_integrator(), boundary_flux="leaky")
