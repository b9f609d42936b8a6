"""Episode bootstrap (estimation.bootstrap): per-episode statistics, interval widths against the
least-squares standard error and their 1/sqrt(E) scaling, the replicates in the model artifact
(real MuJoCo data with seeded sensor noise)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from densnav.cli import main
from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from estimation.bootstrap import EpisodeStatistics, bootstrap_dataset
from estimation.edmd import GeneratorEDMD
from estimation.model import OperatorModel
from estimation.quadrature import box_quadrature, gram_matrix
from sim.collect import collect
from sim.noise import NoiseModel

SIGMA = 0.1  # sensor noise on the logged xdot (m/s)
B = 200


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    """The velocity robot with xdot sensor noise: the residuals of x' = u are the noise alone."""
    path = tmp_path_factory.mktemp("boot") / "noisy.zarr"
    collect(path, "velocity", n_episodes=840, n_steps=20, seed=3, progress=False,
            noise=NoiseModel.build(2, 2, xdot_std=SIGMA))
    return TrajectoryDataset.open(path)


def _ols_std_rms(est: GeneratorEDMD) -> np.ndarray:
    """Least-squares standard error of each field, RMS over the box: with i.i.d. noise of std
    sigma on every xdot component, Cov(theta_k) = sigma^2 G^-1 for each component k, so
    E|f_j_hat(x) - f_j(x)|^2 = n sigma^2 psi(x)^T [G^-1]_jj psi(x) and its mean over the box is
    n sigma^2 tr([G^-1]_jj M) / vol."""
    d = est.dictionary_
    D, n = d.n_features, d.n_dims
    Gi = np.linalg.inv(est.statistics_.G)
    M = gram_matrix(d.eval, box_quadrature(d.box, d.degree + 1))
    vol = d.box.volume
    return np.array([SIGMA * np.sqrt(n * np.trace(Gi[j * D:(j + 1) * D, j * D:(j + 1) * D] @ M)
                                     / vol) for j in range(est.generators_.shape[0])])


def test_intervals_match_least_squares_and_shrink_like_one_over_sqrt_e(noisy):
    """The bootstrap standard deviation of a least-squares fit on independent episodes
    estimates its standard error, with a relative error of about
    s_E = sqrt(1 / (2 (B - 1)) + 1 / (2 E)) (Monte Carlo over B replicates, and a spread
    estimated from E independent units): within 3 s_E of the least-squares value. The 95 %
    half-widths fall like E^-1/2: over E = 50..800 (16x) the log-log slope is -1/2 within
    0.1, two standard errors of the slope, 2 sqrt(s_50^2 + s_800^2) / ln 16 = 0.09."""
    Es = [50, 200, 800]
    widths = []
    for E in Es:
        eps = np.arange(E)
        est = GeneratorEDMD("legendre:2").fit_dataset(noisy, episodes=eps)
        boot = bootstrap_dataset(est, noisy, B, seed=E, episodes=eps)
        s = boot.summary(est.fields_)
        ratio = np.asarray(s["std_rms"]) / _ols_std_rms(est)
        s_E = np.sqrt(1 / (2 * (B - 1)) + 1 / (2 * E))
        assert np.all(np.abs(ratio - 1) <= 3 * s_E), (E, ratio)
        widths.append(np.mean(s["halfwidth_rms"]))
    slope = np.polyfit(np.log(Es), np.log(widths), 1)[0]
    assert abs(slope + 0.5) <= 0.1, (slope, widths)


def test_episode_statistics_are_the_fit_statistics(noisy):
    """Unit weights give the full fit's statistics, for both accumulation engines; the moment
    engine's per-episode moments agree with the direct per-episode sums."""
    for method in ("moments", "direct"):
        est = GeneratorEDMD("legendre:3", method=method).fit_dataset(noisy, episodes=np.arange(40))
        stats = EpisodeStatistics(est.dictionary_, 2, 40, method=method)
        for x, u, xd, ids in [(c.x, c.u, c.xdot, c.episode_ids) for c in noisy.iter_chunks()]:
            keep = ids < 40
            stats.update(x[keep], u[keep], xd[keep], ids[keep])
        full = stats.statistics(np.ones(40))
        for key in ("G", "H", "Hx", "sum_u", "sum_uu"):
            a, b = getattr(full, key), getattr(est.statistics_, key)
            assert np.abs(a - b).max() <= 1e-12 * max(np.abs(b).max(), 1.0), (method, key)
        assert full.n_samples == est.n_samples_
    with pytest.raises(DensnavError, match=r"need \d+ MB \(> 0 MB\)"):
        EpisodeStatistics(est.dictionary_, 2, 10**6, max_bytes=1e3)


def test_replicates_in_the_model_artifact(noisy, tmp_path, capsys):
    out = tmp_path / "m.npz"
    args = ["fit", str(noisy.path), "--dictionary", "legendre:2", "--out", str(out),
            "--bootstrap", "40", "--bootstrap-seed", "7", "--json"]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["bootstrap"]["replicates"] == 40 and report["bootstrap"]["seed"] == 7
    model = OperatorModel.load(out)
    E = report["train_episodes"]
    assert model.bootstrap.fields.shape == (40, 3, 2, 6)
    assert model.bootstrap.counts.shape == (40, E)
    assert np.all(model.bootstrap.counts.sum(axis=1) == E)
    ops = model.replicate_operators()
    X = noisy.box.grid(5)
    np.testing.assert_allclose(ops[3].fields(X), model.bootstrap.replicate_fields(X)[3],
                               rtol=1e-14, atol=1e-15)
    lo, hi = model.bootstrap.band(X)
    F = model.fields(X)
    assert np.all(lo <= hi) and np.mean((lo <= F) & (F <= hi)) >= 0.9  # the estimate inside
    # same seed, same bits; another seed, other replicates
    assert main(args + ["--overwrite"]) == 0
    capsys.readouterr()
    again = OperatorModel.load(out)
    assert np.array_equal(again.bootstrap.fields, model.bootstrap.fields)
    assert main(args[:-3] + ["--bootstrap-seed", "8", "--json", "--overwrite"]) == 0
    capsys.readouterr()
    assert not np.array_equal(OperatorModel.load(out).bootstrap.counts, model.bootstrap.counts)
    with pytest.raises(DensnavError, match="has no bootstrap replicates"):
        OperatorModel(model.dictionary, model.generators_, model.fields_).replicate_operators()
    assert main(["fit", str(noisy.path), "--out", str(tmp_path / "x.npz"), "--bootstrap", "1"]) == 2
    assert "--bootstrap 1: needs B >= 2" in capsys.readouterr().err
