"""The solve paths (synthesis.solve) are exact for the full-grid LP: the dense interior-point
method with its certificate and crossover, and constraint generation (synthesis.cutting)."""

from __future__ import annotations

import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp

import synthesis.cutting as cutting
from estimation.dictionaries import make_dictionary
from estimation.operators import single_integrator
from synthesis import NavigationProblem
from synthesis.certificate import certify, certify_ray
from synthesis.crossover import crossover
from synthesis.dense_ipm import IPMResult, dense_ipm
from synthesis.dense_rows import DenseRowBlocks
from synthesis.lp import LinearProgram
from synthesis.program import build_program
from synthesis.solve import solve

PROBLEM = Path(__file__).resolve().parents[1] / "synthesis" / "problems" / "example2-wide.toml"
# HiGHS's primal/dual feasibility tolerance is 1e-7 on its scaled model; the objective of two
# solves of the same LP (different row sets, same optimum) agrees to ~tol x |J|
OBJ_RTOL = 1e-6


@pytest.fixture(scope="module")
def problem() -> NavigationProblem:
    return NavigationProblem.from_toml(PROBLEM)


def _program(problem, spec, **kw):
    return build_program(problem, single_integrator(), make_dictionary(spec, problem.box), **kw)


def _assert_full_feasible(program, z, feas_tol):
    """Every full-grid row holds at z (relative to the row's largest coefficient)."""
    mats = program.lp.matrices()
    A, b = mats["A_ub"], mats["b_ub"]
    scale = abs(A).max(axis=1).toarray().ravel()
    assert np.max((A @ z - b) / scale) <= 10 * feas_tol
    E, e = mats["A_eq"], mats["b_eq"]
    escale = abs(E).max(axis=1).toarray().ravel()
    assert np.max(np.abs(E @ z - e) / escale) <= 1e-6


@pytest.mark.parametrize("spec", ["legendre:8", "legendre:13"])
def test_cutting_matches_full_grid_lp(problem, spec):
    prog = _program(problem, spec)
    full = solve(prog.lp, "full", solver="highs")
    cut = solve(prog.lp, "cutting", solver="highs")
    assert full.status == cut.status == "optimal"
    assert cut.working_rows < prog.lp.matrices()["A_ub"].shape[0]  # a working set answered
    assert cut.objective == pytest.approx(full.objective, rel=OBJ_RTOL)
    _assert_full_feasible(prog, cut.z, 1e-7)


def test_cutting_loop_recovers_from_a_bad_working_set(problem, monkeypatch):
    """Start from almost no grid rows: the loop must add the violated ones until the optimum of
    the full-grid LP is reached (a loop that stopped early, or checked only the working rows,
    returns a larger objective or a point violating full-grid rows)."""
    prog = _program(problem, "legendre:8")
    full = solve(prog.lp, "full", solver="highs")

    def few_rows(rows, pred, n_free, *, ratio=1e-2, factor=1.5):
        keep = np.zeros(rows.n_rows, dtype=bool)
        keep[:: max(1, rows.n_rows // int(factor * n_free))] = True
        return np.flatnonzero(keep)

    monkeypatch.setattr(cutting, "predicted_rows", few_rows)
    cut = solve(prog.lp, "cutting", solver="highs")
    assert cut.rounds > 1  # rows were generated
    assert cut.objective == pytest.approx(full.objective, rel=OBJ_RTOL)
    _assert_full_feasible(prog, cut.z, 1e-7)


def test_cutting_with_clarabel_split_bounds(problem):
    prog = _program(problem, "legendre:13", split_bounds=True)
    full = solve(prog.lp, "full", solver="highs")
    cut = solve(prog.lp, "cutting", solver="clarabel")
    assert cut.working_rows < prog.lp.matrices()["A_ub"].shape[0]
    # Clarabel's interior point stops at a relative gap of 1e-8 with feasibility 1e-8
    assert cut.objective == pytest.approx(full.objective, rel=1e-5)
    _assert_full_feasible(prog, cut.z, 1e-7)


def test_auto_answers_with_the_full_grid_optimum(problem):
    """On a small program and on legendre:13 (5e5 nonzeros, where the dense IPM's point is
    accepted on its certificate) "auto" returns the full-grid LP's optimum; the verified point
    carries its residuals."""
    small_prog = _program(problem, "legendre:8")
    small = solve(small_prog.lp, solver="highs")
    assert small.status == "optimal"
    assert small.objective == pytest.approx(
        solve(small_prog.lp, "full", solver="highs").objective, rel=OBJ_RTOL)
    prog = _program(problem, "legendre:13")
    big = solve(prog.lp, solver="highs")
    assert big.status == "optimal" and big.certificate is not None
    full = solve(prog.lp, "full", solver="highs")
    assert big.objective == pytest.approx(full.objective, rel=OBJ_RTOL)
    _assert_full_feasible(prog, big.z, 1e-8)


def test_certificate_accepts_the_optimum_and_rejects_wrong_points(problem):
    """certify() is independent of the IPM: it passes the verified optimum, and fails a point
    moved off the feasible set, multipliers that are no longer dual feasible, and a feasible
    but suboptimal point (duality gap)."""
    prog = _program(problem, "legendre:13")
    mats = prog.lp.matrices()
    rows = DenseRowBlocks.from_program(prog.lp)
    res = dense_ipm(mats["c"], mats["A_eq"].toarray(), mats["b_eq"], rows)
    assert res.status == "optimal"
    assert certify(mats, res.x, res.lam_ub, res.y_eq).ok
    # primal: step against the most binding row (its own direction), 1e-6 of |x|
    A = mats["A_ub"]
    i = int(np.argmax(res.lam_ub))
    a = A[i].toarray().ravel()
    bad_x = res.x + 1e-6 * np.abs(res.x).max() * a / np.linalg.norm(a)
    cert = certify(mats, bad_x, res.lam_ub, res.y_eq)
    assert not cert.ok and cert.primal > cert.tol
    # dual: doubling one large multiplier breaks A^T lam + A_eq^T y = c
    lam = res.lam_ub.copy()
    lam[i] *= 2.0
    cert = certify(mats, res.x, lam, res.y_eq)
    assert not cert.ok and cert.dual > cert.tol
    # gap: max x0 + x1 s.t. x0 + x1 + x2 = 1, x >= 0, x0 <= 0.3 at the feasible (0.3, 0.6, 0.1)
    # (objective 0.9) with the optimum's multipliers (dual objective 1)
    lp = LinearProgram()
    lp.add_variables("x", 3)
    lp.add_rows("ub", "positivity", {"x": -np.eye(3)}, np.zeros(3))
    lp.set_objective("x", np.array([1.0, 1.0, 0.0]))
    small = lp.matrices()
    small["A_eq"], small["b_eq"] = sp.csr_matrix(np.ones((1, 3))), np.ones(1)
    lam_opt = np.array([0.0, 0.0, 1.0])  # c = A_ub^T lam + A_eq^T y with y = 1
    assert certify(small, np.array([0.5, 0.5, 0.0]), lam_opt, np.ones(1)).ok
    cert = certify(small, np.array([0.3, 0.6, 0.1]), lam_opt, np.ones(1))
    assert not cert.ok and cert.gap > cert.tol
    assert max(cert.primal, cert.dual) <= 1e-15  # feasible, dual feasible: only the gap fails


def test_thin_feasible_set_is_solved_by_crossover(problem):
    """RBF D = 101 (largest uniform slack 0.003 of the rows, ~650 of 2700 rows active at the
    optimum, multipliers summing to ~1e4): the IPM gets primal feasible and complementary but
    cannot resolve the dual residual; the crossover moves its point to an optimal vertex whose
    certificate holds on the full LP, with the full solve's objective (rel 1e-6, HiGHS's
    tolerance) and every full-grid row satisfied."""
    prog = _program(problem, "ortho:rbf:grid=10,width=0.25")
    mats = prog.lp.matrices()
    rows = DenseRowBlocks.from_program(prog.lp)
    res = dense_ipm(mats["c"], mats["A_eq"].toarray(), mats["b_eq"], rows)
    assert res.status == "optimal" and res.pivots > 0
    assert certify(mats, res.x, res.lam_ub, res.y_eq).ok
    # without the crossover the same run is not verifiable
    raw = dense_ipm(mats["c"], mats["A_eq"].toarray(), mats["b_eq"], rows, crossover=False)
    assert raw.status != "optimal" or not certify(mats, raw.x, raw.lam_ub, raw.y_eq).ok
    auto = solve(prog.lp, solver="highs")
    full = solve(prog.lp, "full", solver="highs")
    assert auto.status == full.status == "optimal" and auto.certificate is not None
    assert auto.objective == pytest.approx(full.objective, rel=OBJ_RTOL)
    _assert_full_feasible(prog, auto.z, 1e-8)


def test_split_form_reduces_to_the_plain_form(problem):
    """The split control bounds (defined blocks s = u_max rho +/- rho_bar) substituted away
    give the plain program's LP: the same rows (up to order), the same objective, and the
    lifted point satisfies the definitions exactly."""
    split = _program(problem, "legendre:8", split_bounds=True)
    plain = _program(problem, "legendre:8", split_bounds=False)
    assert split.lp.definitions and not plain.lp.definitions
    red, lift = split.lp.without_definitions()
    assert list(red.blocks) == list(plain.lp.blocks)
    mr, mp, ms = red.matrices(), plain.lp.matrices(), split.lp.matrices()
    np.testing.assert_array_equal(mr["c"], mp["c"])
    z = np.random.default_rng(3).standard_normal(red.n_variables)
    for kind in ("eq", "ub"):
        assert mr[f"A_{kind}"].shape == mp[f"A_{kind}"].shape
        np.testing.assert_allclose(np.sort(mr[f"A_{kind}"] @ z), np.sort(mp[f"A_{kind}"] @ z),
                                   rtol=0, atol=1e-12 * np.abs(mp[f"A_{kind}"]).max())
    zf = lift(z)
    assert ms["c"] @ zf == pytest.approx(mr["c"] @ z, rel=1e-14)
    # the definition rows hold to rounding at the lifted point; the others are the reduced
    # LP's rows, in the same order
    resid = ms["A_eq"] @ zf - ms["b_eq"]
    is_def = np.zeros(resid.shape[0], dtype=bool)
    for g in split.lp.groups:
        if g.kind == "eq" and g.name.endswith("split"):
            is_def[g.start:g.stop] = True
    assert is_def.sum() == 4 * split.dictionary.n_features  # 2 inputs x (+, -)
    assert np.abs(resid[is_def]).max() <= 1e-13 * (1 + np.abs(zf).max())
    np.testing.assert_allclose(resid[~is_def], mr["A_eq"] @ z - mr["b_eq"], rtol=0,
                               atol=1e-12 * (1 + np.abs(resid).max()))
    np.testing.assert_allclose(np.sort(ms["A_ub"] @ zf), np.sort(mr["A_ub"] @ z), rtol=0,
                               atol=1e-12 * (1 + np.abs(mr["A_ub"] @ z).max()))


def test_clarabel_split_form_takes_the_fast_path(problem):
    """RBF D = 101 in Clarabel's split form: the dense IPM (on the substituted LP) answers
    with a verified certificate (it used to stall there and fall back to a 7 s full solve),
    at the optimum of the full HiGHS solve, with every row of the split LP satisfied."""
    prog = _program(problem, "ortho:rbf:grid=10,width=0.25", split_bounds=True)
    auto = solve(prog.lp, solver="clarabel")
    assert auto.status == "optimal" and auto.certificate is not None
    plain = _program(problem, "ortho:rbf:grid=10,width=0.25")
    full = solve(plain.lp, "full", solver="highs")
    assert auto.objective == pytest.approx(full.objective, rel=OBJ_RTOL)
    assert auto.z.shape == (prog.lp.n_variables,)
    _assert_full_feasible(prog, auto.z, 1e-8)


def _unit_rows(A, b):
    nrm = np.linalg.norm(A, axis=1)
    return A / nrm[:, None], b / nrm


def test_crossover_reaches_a_degenerate_vertex():
    """max x + y s.t. x <= 1, y <= 1, x + y <= 2, x >= 0, y >= 0: the optimum (1, 1) is a
    degenerate vertex (three active rows). From an interior point the crossover ends there,
    with multipliers that are dual feasible and complementary."""
    B, br = _unit_rows(np.array([[1.0, 0], [0, 1], [1, 1], [-1, 0], [0, -1]]),
                       np.array([1.0, 1, 2, 0, 0]))
    qr = -np.array([1.0, 1.0])  # minimise -(x + y)
    status, w, lam, pivots = crossover(B, br, qr, np.array([0.2, 0.3]), act_tol=0.0)
    assert status == "optimal" and pivots >= 2
    np.testing.assert_allclose(w, [1.0, 1.0], atol=1e-12)
    assert lam.min() >= -1e-12
    np.testing.assert_allclose(qr + B.T @ lam, 0.0, atol=1e-12)
    assert abs(lam @ (br - B @ w)) <= 1e-12


def test_crossover_reports_an_unbounded_direction():
    """max x s.t. y <= 1, -y <= 1: x grows without bound along the face."""
    B, br = _unit_rows(np.array([[0.0, 1.0], [0.0, -1.0]]), np.array([1.0, 1.0]))
    status, _, lam, _ = crossover(B, br, np.array([-1.0, 0.0]), np.zeros(2),
                                           act_tol=0.0)
    assert status == "unbounded" and lam is None


def test_dense_rows_match_the_sparse_matrices(problem):
    prog = _program(problem, "legendre:6")
    mats = prog.lp.matrices()
    rows = DenseRowBlocks.from_program(prog.lp)
    A = sp.diags(1.0 / rows.norms) @ mats["A_ub"]
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=A.shape[1]), rng.normal(size=A.shape[0])
    N = rng.normal(size=(A.shape[1], 5))
    np.testing.assert_allclose(rows.matvec(x), A @ x, atol=1e-12)
    np.testing.assert_allclose(rows.rmatvec(y), A.T @ y, atol=1e-10)
    np.testing.assert_allclose(rows.times(N), A @ N, atol=1e-11)
    np.testing.assert_allclose(rows.b, mats["b_ub"] / rows.norms)


def test_dense_ipm_small_lp():
    """max x0 + x1 s.t. x0 + x1 + x2 = 1, -x <= 0, x0 <= 0.3: optimum 1 at x2 = 0."""
    lp = LinearProgram()
    lp.add_variables("x", 3)
    lp.add_rows("ub", "positivity", {"x": -np.eye(3)}, np.zeros(3))
    lp.add_rows("ub", "cap", {"x": np.array([[1.0, 0, 0]])}, [0.3])
    rows = DenseRowBlocks.from_program(lp)
    res = dense_ipm(np.array([1.0, 1.0, 0.0]), np.ones((1, 3)), np.ones(1), rows, tol=1e-10)
    assert res.status == "optimal"
    assert res.x[0] + res.x[1] == pytest.approx(1.0, abs=1e-8)
    assert res.x[2] == pytest.approx(0.0, abs=1e-8)
    assert res.x[0] <= 0.3 + 1e-8


def test_dense_ipm_detects_an_unbounded_lp():
    """max x0 + x1 s.t. x0 + x1 - x2 = 0, x >= 0, x0 - x1 <= 1: unbounded along (1, 1, 2);
    the IPM returns a ray that certify_ray accepts on the full matrices, and certify_ray
    rejects a direction that breaks a row or does not improve the objective."""

    lp = LinearProgram()
    lp.add_variables("x", 3)
    lp.add_rows("ub", "positivity", {"x": -np.eye(3)}, np.zeros(3))
    lp.add_rows("ub", "cap", {"x": np.array([[1.0, -1.0, 0.0]])}, [1.0])
    lp.set_objective("x", np.array([1.0, 1.0, 0.0]))
    mats = lp.matrices()
    mats["A_eq"], mats["b_eq"] = sp.csr_matrix(np.array([[1.0, 1.0, -1.0]])), np.zeros(1)
    rows = DenseRowBlocks.from_program(lp)
    res = dense_ipm(mats["c"], mats["A_eq"].toarray(), mats["b_eq"], rows)
    assert res.status == "unbounded"
    ok, why = certify_ray(mats, res.ray)
    assert ok, why
    assert not certify_ray(mats, np.array([1.0, -1.0, 0.0]))[0]  # breaks x1 >= 0
    assert not certify_ray(mats, np.array([2.0, 0.0, 2.0]))[0]  # breaks x0 - x1 <= 1
    assert not certify_ray(mats, np.array([0.0, 0.0, 0.0]))[0]


def test_predicted_rows_rank_rows_with_zero_slack_first() -> None:
    """A row the predictor left exactly tight (slack 0) is active: it must rank first, not
    poison the ranking with 0/0 (measured: NaN scores sent the concentrated disk-hard program
    through 8 rounds and 3,444 working rows, 40 s against 1.4 s ranked correctly)."""
    lam = np.array([0.0, 1.0, 1e-9, 2.0, 0.0, 0.5])
    slack = np.array([0.0, 0.0, 1.0, 1e-6, 1.0, 1e-3])
    pred = IPMResult("optimal", np.zeros(2), slack, lam, 10)
    rows = SimpleNamespace(n_rows=6, rows=[slice(0, 6)] * 0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        keep = cutting.predicted_rows(rows, pred, n_free=2, ratio=1e-2, factor=1.0)
    assert set(keep) == {0, 1, 3, 5}  # zero slack (also with lam = 0), then lam / s >= 1e-2
