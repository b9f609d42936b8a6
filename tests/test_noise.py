"""Noisy logs: seeded sensor noise on x and xdot, input noise at the actuators (real MuJoCo)."""

from __future__ import annotations

import numpy as np
import pytest

from densnav.cli import main
from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from sim.collect import collect
from sim.noise import NoiseModel, parse_std

KW = dict(n_episodes=16, n_steps=60, seed=5, progress=False)


def _open(r) -> TrajectoryDataset:
    return TrajectoryDataset.open(r.path)


def _std_within(sample: np.ndarray, std: float) -> None:
    """Sample std of N Gaussian values: relative standard error 1 / sqrt(2 N); 5 of them."""
    n = sample.size
    assert abs(sample.std() / std - 1) <= 5 / np.sqrt(2 * n), (sample.std(), std, n)
    assert abs(sample.mean()) <= 5 * std / np.sqrt(n)


def test_sensor_noise_is_exactly_the_difference_to_the_clean_log(tmp_path):
    clean = _open(collect(tmp_path / "c.zarr", **KW))
    noise = NoiseModel.build(2, 2, x_std=[0.02, 0.01], xdot_std=0.05)
    noisy = _open(collect(tmp_path / "n.zarr", noise=noise, **KW))
    again = _open(collect(tmp_path / "a.zarr", noise=noise, threads=1, batch=3, **KW))
    for key in ("x", "xdot", "u"):  # same seed, same bits (whatever the threads / batches)
        assert np.array_equal(getattr(noisy, key), getattr(again, key))
    assert np.array_equal(noisy.u, clean.u) and np.array_equal(noisy.episode_ends,
                                                                  clean.episode_ends)
    ex, ed = noisy.x - clean.x, noisy.xdot - clean.xdot
    _std_within(ex[:, 0], 0.02)
    _std_within(ex[:, 1], 0.01)
    _std_within(ed, 0.05)
    # independent streams: correlation of the x and xdot noise ~ N(0, 1/N)
    assert abs(np.corrcoef(ex[:, 0], ed[:, 0])[0, 1]) <= 5 / np.sqrt(len(ex))
    attrs = noisy.attrs["noise"]
    assert attrs["x_std"] == [0.02, 0.01] and attrs["u_std"] is None
    assert clean.attrs["noise"] is None
    other = _open(collect(tmp_path / "o.zarr", noise=noise, **(KW | {"seed": 6})))
    assert not np.array_equal(other.x, noisy.x)


def test_input_noise_reaches_the_robot_not_the_log(tmp_path):
    """The stiff servo's qvel is the applied input clip(u + e): qvel - u = e where unclipped."""
    clean = _open(collect(tmp_path / "c.zarr", **KW))
    noisy = _open(collect(tmp_path / "n.zarr", noise=NoiseModel.build(2, 2, u_std=0.05), **KW))
    n = min(len(clean.u), len(noisy.u))
    assert np.array_equal(noisy.u[:n // 4], clean.u[:n // 4])  # commanded inputs are logged
    e = noisy.xdot - noisy.u
    inner = np.abs(noisy.u) < 0.8  # clipping at +-1 is > 4 std away
    _std_within(e[inner], 0.05)
    assert np.all(np.abs(noisy.xdot) <= 1 + 1e-12)  # the ctrlrange still holds


def test_noise_settings_and_cli(tmp_path, capsys):
    assert parse_std("1%", np.array([2.0, 3.0]), "--noise-x") == [0.02, 0.03]
    assert parse_std("0.1,0.2", None, "--noise-xdot") == [0.1, 0.2]
    with pytest.raises(DensnavError, match=r"--noise-xdot '1%': give absolute numbers"):
        parse_std("1%", None, "--noise-xdot")
    with pytest.raises(DensnavError, match="expected S, S1,S2,.. or P%"):
        parse_std("a lot", None, "--noise-x")
    with pytest.raises(DensnavError, match=r"x_std must be one number or 2 finite numbers >= 0"):
        NoiseModel.build(2, 2, x_std=[-1.0])
    assert not NoiseModel.build(2, 2, x_std=0.0).active
    with pytest.raises(DensnavError, match="noise: u_std has 3 values, robot has 2 columns"):
        collect(tmp_path / "bad.zarr", noise=NoiseModel(u_std=(0.1, 0.1, 0.1)), **KW)
    out = tmp_path / "cli.zarr"
    assert main(["collect", str(out), "--episodes", "3", "--steps", "10", "--noise-x", "1%",
                 "--noise-u", "2%", "--quiet"]) == 0
    ds = TrajectoryDataset.open(out)
    assert ds.attrs["noise"]["x_std"] == pytest.approx([0.02, 0.02])
    assert ds.attrs["noise"]["u_std"] == pytest.approx([0.04, 0.04])
    assert main(["collect", str(tmp_path / "x.zarr"), "--noise-x", "-1", "--quiet"]) == 2
    assert "x_std must be one number" in capsys.readouterr().err
