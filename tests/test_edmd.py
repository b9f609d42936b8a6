"""Generator EDMD: exact synthetic systems, shipped MuJoCo data, statistics, bad input."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from helpers import uniform_samples, write_dataset, zoh_single_integrator

from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.diagnostics import (
    CoverageCounter,
    analytic_generators,
    coordinate_coefficients,
    coverage,
    dpsi_error,
    field_error,
    generator_error,
    multistep_error,
    servo_lag_bias,
    spectrum,
)
from estimation.dictionaries import (
    LegendreDictionary,
    OrthonormalDictionary,
    ProductDictionary,
    make_dictionary,
)
from estimation.edmd import GeneratorEDMD, IllConditionedWarning
from estimation.episodes import finite_differences
from estimation.operators import VectorFieldOperators, double_integrator, single_integrator
from estimation.statistics import StatisticsAccumulator, accumulate

BOX = Box.cube(2)
SHIPPED = Path(__file__).resolve().parents[1] / "datasets" / "velocity-robot.zarr"


@pytest.mark.parametrize("spec", ["legendre:8", "monomial:8"])
@pytest.mark.parametrize("method", ["moments", "direct"])
def test_single_integrator_exact(spec, method):
    rng = np.random.default_rng(0)
    X, U = uniform_samples(rng, 4000)
    d = make_dictionary(spec, BOX)
    est = GeneratorEDMD(d, method=method).fit(X, U, U)
    err = generator_error(est.generators_, d, "analytic:single-integrator")
    assert est.generators_.shape == (3, 45, 45)
    assert est.n_samples_ == 4000 and est.rank_ == 135
    assert max(err["per_operator"]) <= 1e-8, err


def _linear_drift(A):
    def fields(X):
        F = np.zeros((X.shape[0], 3, 2))
        F[:, 0, :] = X @ A.T
        F[:, 1:, :] = np.eye(2)
        return F

    return VectorFieldOperators(fields, 2, 2, name="linear-drift")


@pytest.mark.parametrize("spec", ["legendre:8", "monomial:8"])
def test_linear_drift_exact(spec):
    """x' = A x + u maps polynomials of degree d into degree d: projection is exact."""
    rng = np.random.default_rng(1)
    A = np.array([[-0.5, 1.0], [-1.0, -0.3]])
    X, U = uniform_samples(rng, 5000)
    Xdot = X @ A.T + U
    d = make_dictionary(spec, BOX)
    est = GeneratorEDMD(d).fit(X, U, Xdot)
    err = generator_error(est.generators_, d, _linear_drift(A))
    assert max(err["per_operator"]) <= 1e-6, err
    # the regressed vector fields are the coordinate rows a_k^T L_j
    Acoef = coordinate_coefficients(d)
    rows = np.einsum("kd,jde->jke", Acoef, est.generators_)
    assert np.abs(rows - est.fields_).max() <= 1e-8 * np.abs(est.fields_).max()
    F = est.predict_fields(X[:50])
    assert np.abs(F[:, 0] - X[:50] @ A.T).max() <= 1e-8


def test_moments_equal_direct_and_partial_fit_merges():
    rng = np.random.default_rng(2)
    X, U = uniform_samples(rng, 3000, Box((-1.0, 0.0), (0.5, 2.0)))
    Xd = rng.normal(size=X.shape)
    d = make_dictionary("legendre:6", Box((-1.0, 0.0), (0.5, 2.0)))
    a = accumulate(d, X, U, Xd, "moments")
    b = accumulate(d, X, U, Xd, "direct")
    for k in ("G", "H", "Hx"):
        ref = np.abs(getattr(b, k)).max()
        assert np.abs(getattr(a, k) - getattr(b, k)).max() <= 1e-12 * ref
    full = GeneratorEDMD(d).fit(X, U, Xd)
    part = GeneratorEDMD(d)
    for sl in (slice(0, 1000), slice(1000, 2200), slice(2200, None)):
        part.partial_fit(X[sl], U[sl], Xd[sl])
    assert part.n_samples_ == 3000
    scale = np.abs(full.generators_).max()
    assert np.abs(part.generators_ - full.generators_).max() <= 1e-10 * scale
    merged = accumulate(d, X[:1000], U[:1000], Xd[:1000]).merge(
        accumulate(d, X[1000:], U[1000:], Xd[1000:]))
    assert np.abs(merged.G - a.G).max() <= 1e-12 * np.abs(a.G).max()


@pytest.mark.parametrize("n,m", [(1, 0), (1, 3), (2, 1), (3, 2)])
@pytest.mark.parametrize("kind", ["legendre", "monomial"])
def test_moment_engine_equals_direct_any_shape(n, m, kind):
    """The moment engine (Chebyshev product moments, degree-2d triangle) reproduces the BLAS
    sums for any state/input dimension, on an off-centre box and with rows slightly outside it;
    block_rows smaller than N exercises the blocked accumulation."""

    rng = np.random.default_rng(20 + n + 10 * m)
    lo = rng.uniform(-2.0, 1.0, n)
    box = Box(tuple(lo), tuple(lo + rng.uniform(0.5, 3.0, n)))
    d = make_dictionary(f"{kind}:{4 if n == 3 else 6}", box)
    X = box.lo_array + rng.uniform(-0.1, 1.1, (1500, n)) * box.widths
    U, Xd = rng.normal(size=(1500, m)), rng.normal(size=(1500, n))
    acc = StatisticsAccumulator(d, m, method="moments", block_rows=600)
    acc.update(X, U, Xd)
    a, b = acc.statistics, accumulate(d, X, U, Xd, "direct")
    assert a.n_samples == b.n_samples == 1500
    for k in ("G", "H", "Hx", "sum_u", "sum_uu"):
        ref = max(np.abs(getattr(b, k)).max(initial=0.0), 1.0)
        assert np.abs(getattr(a, k) - getattr(b, k)).max(initial=0.0) <= 1e-12 * ref, k


def test_moment_engine_selected_by_interface():
    """Engine choice goes through the ProductDictionary interface, not the dictionary class."""

    class Scaled:  # an unrelated class with product structure: psi = 3 * legendre
        def __init__(self, base):
            self.base, self.box, self.indices = base, base.box, base.indices
            self.n_features, self.n_dims, self.spec = base.n_features, base.n_dims, "scaled"

        def univariate_tables(self, X):
            V, dV = self.base.univariate_tables(X)
            return 3.0 ** (1.0 / X.shape[1]) * V, 3.0 ** (1.0 / X.shape[1]) * dV

        def eval(self, X):
            return 3.0 * self.base.eval(X)

        def grad(self, X):
            return 3.0 * self.base.grad(X)

    base = LegendreDictionary(BOX, 5)
    scaled = Scaled(base)
    assert isinstance(scaled, ProductDictionary)
    assert not isinstance(OrthonormalDictionary(base), ProductDictionary)
    ortho = OrthonormalDictionary(base)  # no product structure: the moments cannot apply
    with pytest.raises(DensnavError, match="product-polynomial"):
        StatisticsAccumulator(ortho, 2, method="moments")
    rng = np.random.default_rng(4)
    X, U = uniform_samples(rng, 800)
    a = accumulate(scaled, X, U, U, "moments")
    b = accumulate(scaled, X, U, U, "direct")
    assert np.abs(a.G - b.G).max() <= 1e-12 * np.abs(b.G).max()
    assert np.abs(a.H - b.H).max() <= 1e-12 * np.abs(b.H).max()


def test_known_structure_no_drift():
    rng = np.random.default_rng(3)
    X, U = uniform_samples(rng, 2000)
    d = make_dictionary("legendre:5", BOX)
    est = GeneratorEDMD(d, fit_drift=False).fit(X, U, U)
    assert np.all(est.generators_[0] == 0.0)
    assert est.n_regressors_ == 2 * d.n_features
    assert generator_error(est.generators_, d, "analytic:single-integrator")["max"] <= 1e-8


@pytest.mark.parametrize("scheme", ["backward", "central"])
def test_finite_differences_on_zoh_single_integrator(scheme):
    """Backward differences are the mean velocity of the hold (= u_k); central ones average two
    holds and are paired with the mean input, exact for x' = u by control affinity."""
    rng = np.random.default_rng(4)
    X, U, _, ends = zoh_single_integrator(rng, 40, 60, 0.02)
    d = make_dictionary("legendre:6", BOX)
    est = GeneratorEDMD(d, derivatives="finite_difference", difference=scheme)
    est.fit(X, U, episode_ends=ends, dt=0.02)
    assert est.derivatives_ == scheme
    assert est.n_samples_ == 40 * (59 if scheme == "backward" else 58)
    assert generator_error(est.generators_, d, "analytic:single-integrator")["max"] <= 1e-8


def test_start_of_hold_logs_pick_forward_differences():
    """Imported logs hold u_k from t_k on: x_{k+1} - x_k = dt u_k, so the automatic choice is the
    forward difference, exact for x' = u; pairing them with backward differences would mix holds."""
    rng = np.random.default_rng(5)
    X, U, _, ends = zoh_single_integrator(rng, 30, 50, 0.02)
    x_before = X - 0.02 * U  # start-of-hold rows: row k = (x at the start of hold k, u_k)
    d = make_dictionary("legendre:6", BOX)
    est = GeneratorEDMD(d, derivatives="finite_difference")
    est.fit(x_before, U, episode_ends=ends, dt=0.02, attrs={"sampling": "start_of_hold"})
    assert est.derivatives_ == "forward"
    assert est.n_samples_ == 30 * 49
    assert generator_error(est.generators_, d, "analytic:single-integrator")["max"] <= 1e-8


def test_shipped_mujoco_dataset_within_actuator_lag_bound():
    """Error vs the single integrator is set by the servo lag (see servo_lag_bias): with qvel
    it is r^S (~1e-17 for tau = 1e-4 s, h = 5 ms, S = 10) above rounding; with backward
    differences the mean velocity lags by delta = r (1 - r^S) / (S (1 - r)) ~ tau / dt."""

    ds = TrajectoryDataset.open(SHIPPED)
    robot = ds.attrs["robot"]
    bias = servo_lag_bias(robot["time_constant"], robot["timestep"], ds.dt)
    d = make_dictionary("legendre:6", ds.box)
    est = GeneratorEDMD(d).fit_dataset(ds)
    err = generator_error(est.generators_, d, "analytic:single-integrator")
    rounding = 100 * np.finfo(float).eps * est.condition_number_
    assert err["max"] <= 2 * bias["xdot"] + rounding, (err, bias)
    fd = GeneratorEDMD(d, derivatives="finite_difference").fit_dataset(ds)
    assert fd.derivatives_ == "backward"  # the dataset is end-of-hold ZOH
    err_fd = generator_error(fd.generators_, d, "analytic:single-integrator")
    for e in err_fd["per_operator"][1:]:  # input generators shrink by ~(1 - delta)
        assert 0.5 * bias["backward"] <= e <= 1.5 * bias["backward"], (err_fd, bias)


# ---------------------------------------------------------------------------- bad input
def test_too_few_samples_reports_rank_and_need():
    rng = np.random.default_rng(5)
    X, U = uniform_samples(rng, 50)
    with pytest.raises(DensnavError, match=r"rank 50 < 135.*at least 135 samples"):
        GeneratorEDMD(make_dictionary("legendre:8", BOX)).fit(X, U, U)
    est = GeneratorEDMD(make_dictionary("legendre:8", BOX), ridge=1e-6).fit(X, U, U)
    assert np.isfinite(est.generators_).all()


def test_nan_and_dimension_mismatch():
    rng = np.random.default_rng(6)
    X, U = uniform_samples(rng, 300)
    X[17, 1] = np.nan
    d = make_dictionary("legendre:3", BOX)
    with pytest.raises(DensnavError, match="x holds NaN.*row 17"):
        GeneratorEDMD(d).fit(X, U, U)
    with pytest.raises(DensnavError, match="3 columns.*2-dimensional"):
        GeneratorEDMD(d).fit(np.zeros((300, 3)), U, np.zeros((300, 3)))
    with pytest.raises(DensnavError, match="xdot must have the shape"):
        GeneratorEDMD(d).fit(np.zeros((300, 2)), U, np.zeros((300, 3)))


@pytest.mark.parametrize("method", ["moments", "direct"])
@pytest.mark.parametrize(("name", "value"), [("u", np.nan), ("x", np.inf), ("xdot", -np.inf)])
def test_bad_rows_in_partial_fit_leave_the_statistics_intact(method, name, value):
    """The moment engine checks its sums instead of the rows (NaN/Inf anywhere make them
    non-finite); a rejected update must name the array and the first bad row, like the row
    check, and leave the statistics of the earlier updates exactly as they were."""
    rng = np.random.default_rng(8)
    d = make_dictionary("legendre:3", BOX)
    X, U = uniform_samples(rng, 400)
    est = GeneratorEDMD(d, method=method).fit(X[:200], U[:200], U[:200])
    before = est.statistics_
    rows = {"x": X[200:].copy(), "u": U[200:].copy(), "xdot": U[200:].copy()}
    good = rows[name][123, 1]
    rows[name][123, 1] = value
    rows[name][150, 0] = value
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no RuntimeWarning on the way either
        with pytest.raises(
            DensnavError, match=rf"^GeneratorEDMD: {name} holds NaN or Inf \(first at row 123\)$"
        ):
            est.partial_fit(rows["x"], rows["u"], rows["xdot"])
    est.partial_fit(X[:0], U[:0], U[:0])  # re-solve from the statistics as they are now
    after = est.statistics_
    assert after.n_samples == before.n_samples == 200
    for key in ("G", "H", "Hx", "sum_u", "sum_uu"):
        assert np.array_equal(getattr(after, key), getattr(before, key)), key
    rows[name][123, 1] = good  # the estimator carries on: clean rows give the full fit
    rows[name][150, 0] = {"x": X, "u": U, "xdot": U}[name][350, 0]
    est.partial_fit(rows["x"], rows["u"], rows["xdot"])
    ref = GeneratorEDMD(d, method=method).fit(X, U, U)
    G, G_ref = est.statistics_.G, ref.statistics_.G
    # two updates instead of one: the same sums in another order (rounding only)
    np.testing.assert_allclose(G, G_ref, rtol=0, atol=1e-12 * np.abs(G_ref).max())
    np.testing.assert_allclose(est.generators_, ref.generators_, rtol=0, atol=1e-9)


def test_no_xdot_and_short_episodes():
    d = make_dictionary("legendre:3", BOX)
    X, U = uniform_samples(np.random.default_rng(7), 30)
    with pytest.raises(DensnavError, match="no xdot given"):
        GeneratorEDMD(d).fit(X, U)
    with pytest.raises(DensnavError, match="episodes too short.*longest episode has 1 rows"):
        GeneratorEDMD(d, derivatives="auto").fit(X, U, episode_ends=np.arange(1, 31), dt=0.1)
    with pytest.raises(DensnavError, match=r"central finite differences: longest episode has 2 "
                       r"rows, need >= 3"):
        finite_differences(X, U, np.arange(2, 31, 2), 0.1, "central")
    with pytest.raises(DensnavError, match="dt must be positive, got 0.0"):
        finite_differences(X, U, [30], 0.0, "backward")
    with pytest.raises(DensnavError, match="scheme must be backward|forward|central, got 'euler'"):
        finite_differences(X, U, [30], 0.1, "euler")
    with pytest.raises(DensnavError, match="finite differences need dt"):
        GeneratorEDMD(d, derivatives="finite_difference").fit(X, U)


def test_bad_settings_name_the_culprit():
    d = make_dictionary("legendre:3", BOX)
    X, U = uniform_samples(np.random.default_rng(11), 200)
    cases = [
        (GeneratorEDMD(d, ridge=-1.0), r"ridge must be a finite number >= 0, got -1.0"),
        (GeneratorEDMD(d, ridge=float("nan")), r"ridge must be a finite number >= 0, got nan"),
        (GeneratorEDMD(d, derivatives="qvel"), r"derivatives must be one of .*got 'qvel'"),
        (GeneratorEDMD(d, difference="upwind"), r"difference must be one of .*got 'upwind'"),
        (GeneratorEDMD("legendre:3"), r"dictionary 'legendre:3': a box is needed"),
        (GeneratorEDMD(d, method="fast"), r"method must be auto\|moments\|direct, got 'fast'"),
    ]
    for est, message in cases:
        with pytest.raises(DensnavError, match=message) as info:
            est.fit(X, U, U)
        assert "\n" not in str(info.value)
    with pytest.raises(DensnavError, match=r"u must be \(N, m\) with N = 200, got shape \(200,\)"):
        GeneratorEDMD(d).fit(X, U[:, 0], U)
    est = GeneratorEDMD(d).fit(X, U, U)
    with pytest.raises(DensnavError, match="u has 1 columns, earlier data had 2"):
        est.partial_fit(X, U[:, :1], U)


def test_partial_fit_equals_one_fit():
    """Statistics are sums: two partial fits give the one-shot fit to rounding."""
    rng = np.random.default_rng(12)
    X, U = uniform_samples(rng, 3000)
    Xdot = U + 0.2 * np.cos(X)
    d = make_dictionary("legendre:5", BOX)
    ref = GeneratorEDMD(d).fit(X, U, Xdot)
    est = GeneratorEDMD(d).fit(X[:1000], U[:1000], Xdot[:1000]).partial_fit(
        X[1000:], U[1000:], Xdot[1000:]
    )
    assert est.n_samples_ == 3000
    scale = np.abs(ref.generators_).max()
    np.testing.assert_allclose(est.generators_, ref.generators_, rtol=0, atol=1e-11 * scale)
    # same data, same settings -> the same bits
    again = GeneratorEDMD(d).fit(X, U, Xdot)
    assert np.array_equal(again.generators_, ref.generators_)


def test_ill_conditioned_warning_suggests_ridge():
    rng = np.random.default_rng(8)
    box = Box((0.0, 0.0), (0.2, 0.2))  # monomials of degree 6 on a tiny box: cond(G) huge
    X, U = uniform_samples(rng, 4000, box)
    with pytest.warns(IllConditionedWarning, match=r"condition number \d.*ridge="):
        est = GeneratorEDMD(make_dictionary("monomial:6", box)).fit(X, U, U)
    assert est.condition_number_ > 1e12
    with warnings.catch_warnings():
        warnings.simplefilter("error", IllConditionedWarning)
        GeneratorEDMD(make_dictionary("legendre:6", box)).fit(X, U, U)


def test_analytic_projection_of_single_integrator_is_derivative():
    """L_j = d/dx_j on the dictionary: for monomials the entries are the exponents."""
    d = make_dictionary("monomial:3", BOX)
    L = analytic_generators(_linear_drift(np.zeros((2, 2))), d)
    # d/dx (x^2 y) = 2 x y
    i = [tuple(a) for a in d.indices].index((2, 1))
    k = [tuple(a) for a in d.indices].index((1, 1))
    assert abs(L[1, i, k] - 2.0) < 1e-12 and np.abs(L[0]).max() < 1e-12


def test_diagnostics_exact_on_closed_dictionary():
    """Polynomials are closed under d/dx: expm(dt L(u)) propagates Psi exactly, so the
    multi-step state prediction of exact ZOH episodes is exact to rounding."""

    rng = np.random.default_rng(9)
    X, U, Xd, ends = zoh_single_integrator(rng, 12, 30, 0.05)
    d = make_dictionary("legendre:5", BOX)
    est = GeneratorEDMD(d).fit(X, U, Xd)
    starts = np.concatenate([[0], ends[:-1]])
    eps = [{"x": X[a:b], "u": U[a:b]} for a, b in zip(starts, ends, strict=True)]
    ms = multistep_error(est.generators_, d, eps, 0.05, horizon=10)
    assert ms["n_predictions"] == 12 * 10 and ms["relative"] <= 1e-8
    assert dpsi_error(est.generators_, d, X, U, Xd) <= 1e-10
    assert spectrum(est.generators_)["drift_max_real"] <= 1e-8  # nilpotent: all eigenvalues 0


def test_double_integrator_four_states():
    """The force robot's structure x = (q, v), x' = (v, u): exact data, 4-D dictionary."""

    rng = np.random.default_rng(10)
    box = Box.cube(4)
    X = box.sample(rng, 3000)
    U = rng.uniform(-1, 1, (3000, 2))
    Xdot = np.hstack([X[:, 2:], U])
    d = make_dictionary("legendre:3", box)
    est = {m: GeneratorEDMD(d, method=m).fit(X, U, Xdot) for m in ("moments", "direct")}
    for m, e in est.items():
        err = generator_error(e.generators_, d, double_integrator())
        assert err["max"] <= 1e-8, (m, err)
    a, b = est["moments"].statistics_, est["direct"].statistics_
    for k in ("G", "H", "Hx"):  # the 4-D product recursion of the moment engine
        ref = np.abs(getattr(b, k)).max()
        assert np.abs(getattr(a, k) - getattr(b, k)).max() <= 1e-12 * ref, k


def test_episode_selection_is_validated(tmp_path):
    rng = np.random.default_rng(13)
    X, U, Xd, ends = zoh_single_integrator(rng, 10, 20, 0.05)
    ds = TrajectoryDataset.open(write_dataset(tmp_path / "d.zarr", X, U, Xd, ends, 0.05))
    est = GeneratorEDMD("legendre:3")
    assert est.fit_dataset(ds, episodes=[0, 2, 4, 6, 8]).n_samples_ == 5 * 20
    mask = np.arange(10) % 2 == 0
    np.testing.assert_array_equal(GeneratorEDMD("legendre:3").fit_dataset(ds, mask).generators_,
                                  est.generators_)
    with pytest.raises(DensnavError, match="episodes: index 10 out of range for 10 episodes"):
        GeneratorEDMD("legendre:3").fit_dataset(ds, episodes=[1, 10])
    with pytest.raises(DensnavError, match=r"boolean mask has shape \(9,\), the dataset has 10"):
        GeneratorEDMD("legendre:3").fit_dataset(ds, episodes=mask[:9])


def test_multistep_needs_a_horizon():
    d = make_dictionary("legendre:2", BOX)
    L = np.zeros((3, d.n_features, d.n_features))
    eps = [{"x": np.zeros((5, 2)), "u": np.zeros((5, 2))}]
    with pytest.raises(DensnavError, match="horizon must be >= 1 step, got 0"):
        multistep_error(L, d, eps, 0.1, horizon=0)
    with pytest.raises(DensnavError, match="no held-out episode has 2 rows"):
        multistep_error(L, d, [{"x": np.zeros((1, 2)), "u": np.zeros((1, 2))}], 0.1)


def test_coverage_and_field_error_closed_forms():
    box = Box.cube(2)
    centres = Box((-5 / 6,) * 2, (5 / 6,) * 2).grid(6)  # one point per cell of a 6 x 6 grid
    c = coverage(np.vstack([centres[:18]] * 5 + [[[3.0, 0.0]]]), box)
    assert (c["occupied"], c["occupied_5"], c["cells"]) == (0.5, 0.5, 36)
    assert c["inside"] == pytest.approx(90 / 91)
    counter = CoverageCounter(box)
    for block in np.array_split(centres, 4):  # block by block equals all at once
        counter.add(block)
    assert counter.summary() == coverage(centres, box)
    # f_hat = f + (e, 0) with e constant: RMS error e, relative to the RMS |e_j| = 1
    ref = single_integrator(2)

    def shifted(X):
        F = ref.fields(X)
        F[:, 1:, 0] += 0.01
        return F

    err = field_error(shifted, ref, box)
    assert err["per_field"][0] == pytest.approx(0.0, abs=1e-15)
    assert err["per_field"][1:] == pytest.approx([0.01, 0.01], rel=1e-12)
