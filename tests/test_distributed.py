"""Distributed fit: dask map-reduce of per-block statistics on a loopback LocalCluster."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import write_dataset, zoh_single_integrator

from densnav.cli import main
from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.dictionaries import make_dictionary
from estimation.distributed import dask_statistics, fit_dask, pin_blas_threads
from estimation.edmd import GeneratorEDMD


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp://",
                      host="127.0.0.1", dashboard_address=None) as c:
        yield c


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    rng = np.random.default_rng(0)
    X, U, _, ends = zoh_single_integrator(rng, 60, 80, 0.05)
    Xdot = U + 0.1 * np.sin(3 * X)  # some state dependence so the fit is not trivial
    path = tmp_path_factory.mktemp("dist") / "d.zarr"
    write_dataset(path, X, U, Xdot, ends, 0.05, robot="velocity", chunk_rows=1000)
    return path


def _rel(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


@pytest.mark.parametrize("derivatives", ["xdot", "finite_difference"])
def test_dask_fit_equals_in_memory(cluster, store, derivatives):
    ds = TrajectoryDataset.open(store)
    ref = GeneratorEDMD("legendre:6", derivatives=derivatives).fit_dataset(ds)
    est = fit_dask(GeneratorEDMD("legendre:6", derivatives=derivatives), ds,
                   scheduler=cluster.scheduler_address, rows=1000)
    assert ds.to_dask(rows=1000)["x"].numblocks[0] > 3
    assert est.n_samples_ == ref.n_samples_
    assert _rel(est.generators_, ref.generators_) <= 1e-10
    again = fit_dask(GeneratorEDMD("legendre:6", derivatives=derivatives), ds,
                     scheduler=cluster.scheduler_address, rows=1000)
    assert np.array_equal(again.generators_, est.generators_)  # merged in block order: same bits
    local = fit_dask(GeneratorEDMD("legendre:6", derivatives=derivatives), ds, rows=1500)
    assert _rel(local.generators_, ref.generators_) <= 1e-10


def test_dask_episode_split_and_errors(cluster, store):
    ds = TrajectoryDataset.open(store)
    train = np.arange(ds.n_episodes) < 45
    ref = GeneratorEDMD("monomial:5").fit_dataset(ds, episodes=train)
    est = fit_dask(GeneratorEDMD("monomial:5"), ds, episodes=train,
                   scheduler=cluster.scheduler_address)
    assert est.n_samples_ == 45 * 80
    assert _rel(est.generators_, ref.generators_) <= 1e-10
    arrays = ds.to_dask()
    with pytest.raises(DensnavError, match="3-dimensional"):
        dask_statistics(arrays, make_dictionary("legendre:2", Box.cube(3)))
    assert pin_blas_threads(1)["OPENBLAS_NUM_THREADS"] == "1"


def test_cli_fit_with_scheduler(cluster, store, tmp_path, capsys):
    out = tmp_path / "m.npz"
    rc = main(["fit", str(store), "--dictionary", "legendre:4", "--out", str(out), "--json",
               "--scheduler", cluster.scheduler_address])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["samples"] == 54 * 80 and out.exists()
