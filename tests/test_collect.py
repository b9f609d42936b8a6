"""MuJoCo collection: determinism, truncation, excitations, interruption safety (real MuJoCo)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from densnav.cli import main
from densnav.commands.collect import initial_states
from densnav_data.atomic import staging_dirs
from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.quadrature import box_quadrature
from sim.collect import collect, prepare_batch
from sim.excitation import Excitation, InitialStates, episode_rngs, gaussian_pdf
from sim.robots import load_robot

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "datasets" / "velocity-robot.zarr"


def _digest(ds: TrajectoryDataset) -> str:
    h = hashlib.sha256()
    for key in ("x", "u", "xdot", "t"):
        h.update(np.ascontiguousarray(getattr(ds, key)).tobytes())
    h.update(ds.episode_ends.tobytes())
    return h.hexdigest()


def test_deterministic_across_threads_and_batches(tmp_path):
    kw = dict(n_episodes=24, n_steps=40, seed=11, progress=False)
    a = collect(tmp_path / "a.zarr", threads=1, batch=5, **kw)
    b = collect(tmp_path / "b.zarr", threads=2, batch=16, **kw)
    c = collect(tmp_path / "c.zarr", threads=3, batch=24, chunk_rows=100, **kw)
    digests = {_digest(TrajectoryDataset.open(r.path)) for r in (a, b, c)}
    assert len(digests) == 1
    d = collect(tmp_path / "d.zarr", threads=2, batch=16, **(kw | {"seed": 12}))
    assert _digest(TrajectoryDataset.open(d.path)) not in digests


def test_episode_streams_do_not_depend_on_batching():
    robot = load_robot()
    exc = Excitation("uniform", (-1, -1), (1, 1))
    init = InitialStates(robot.box)
    X0, U = prepare_batch(robot, exc, init, 5, 0, 10, 20, 0.05)
    X0b, Ub = prepare_batch(robot, exc, init, 5, 6, 3, 20, 0.05)
    np.testing.assert_array_equal(X0[6:9], X0b)
    np.testing.assert_array_equal(U[6:9], Ub)
    with pytest.raises(DensnavError, match="seed must be a non-negative integer"):
        episode_rngs(-1, 2)


def test_rows_follow_the_end_of_hold_convention(tmp_path):
    r = collect(tmp_path / "v.zarr", n_episodes=6, n_steps=30, seed=2, progress=False)
    ds = TrajectoryDataset.open(r.path)
    assert ds.attrs["sampling"] == "end_of_hold" and ds.attrs["control_hold"] == "zero_order"
    assert ds.attrs["xdot_source"] == "qvel" and ds.robot_name == "velocity"
    assert ds.attrs["robot"]["model_hash"] == load_robot().model_hash
    assert ds.attrs["provenance"]["versions"]["mujoco"]
    ep = ds.episode(0)
    np.testing.assert_allclose(ep["t"], 0.05 * (np.arange(len(ep["t"])) + 1), rtol=1e-12)
    # stiff servo: qvel at the end of the hold equals the held input (r^S * 2 ~ 1e-17)
    np.testing.assert_allclose(ds.xdot, ds.u, rtol=0, atol=1e-12)
    # the held input drives the NEXT positions: x_k - x_{k-1} = u_k dt + tau e_0 (1 - r^S) with
    # |e_0| = |qvel(t_{k-1}) - u_k| <= 2 (ctrlrange [-1, 1]), so |dx - u_k dt| <= 2 tau
    tau = load_robot().time_constant
    dx = np.diff(ep["x"], axis=0)
    np.testing.assert_allclose(dx, ep["u"][1:] * 0.05, rtol=0, atol=2 * tau * (1 + 1e-6))


def test_truncation_at_the_box(tmp_path):
    """Episodes end just before their first sample outside the box; the rest is identical."""
    small = Box.cube(2, 0.3)
    init = InitialStates(small)
    kw = dict(n_episodes=20, n_steps=60, seed=4, progress=False, initial=init)
    a = TrajectoryDataset.open(collect(tmp_path / "a.zarr", box=small, **kw).path)
    b = TrajectoryDataset.open(collect(tmp_path / "b.zarr", box=Box.cube(2, 50.0), **kw).path)
    assert b.n_episodes == 20 and np.all(b.episode_lengths == 60)
    assert np.all(small.contains(a.x))
    kept = 0
    for k in range(20):
        full = b.episode(k)
        outside = ~small.contains(full["x"])
        length = int(np.argmax(outside)) if outside.any() else 60
        if length == 0:
            continue
        np.testing.assert_array_equal(a.episode(kept)["x"], full["x"][:length])
        kept += 1
    assert kept == a.n_episodes
    assert a.attrs["n_truncated"] > 0
    assert a.attrs["n_dropped"] == 20 - a.n_episodes


def test_force_robot_state_and_derivative(tmp_path):
    r = collect(tmp_path / "f.zarr", "force", n_episodes=5, n_steps=30, seed=1, progress=False)
    ds = TrajectoryDataset.open(r.path)
    assert ds.n_state == 4 and ds.attrs["robot"]["state_kind"] == "full"
    x, xdot, u = ds.x, ds.xdot, ds.u
    # x = (q, v), xdot = (v, qacc) with q'' = u - v (mass 1, damping 1)
    np.testing.assert_array_equal(xdot[:, :2], x[:, 2:])
    np.testing.assert_allclose(xdot[:, 2:], u - x[:, 2:], atol=1e-12)


def test_zero_and_ou_excitation(tmp_path):
    z = TrajectoryDataset.open(
        collect(
            tmp_path / "z.zarr", n_episodes=3, n_steps=10, excitation="zero", progress=False
        ).path
    )
    assert np.all(z.u == 0) and np.all(np.abs(z.xdot) < 1e-15)
    # OU: exact AR(1) with coefficient a = exp(-dt / tau), stationary std 0.5 * half range
    exc = Excitation("ou", (-1.0,), (1.0,), tau=0.5, std=0.2)
    rng = np.random.default_rng(0)
    u = exc.sample(rng, 20000, 0.05)[:, 0]
    a = np.exp(-0.05 / 0.5)
    n_eff = 20000 * (1 - a) / (1 + a)  # effective sample size of an AR(1)
    # lag-1 sample autocorrelation of an AR(1): asymptotic std sqrt((1 - a^2) / N) (Bartlett)
    assert abs(np.corrcoef(u[:-1], u[1:])[0, 1] - a) < 4 * np.sqrt((1 - a * a) / 20000)
    assert abs(u.std() - 0.2) < 4 * 0.2 / np.sqrt(2 * n_eff)
    assert abs(u.mean()) < 4 * 0.2 / np.sqrt(n_eff)
    assert np.all(np.abs(exc.sample(rng, 500, 0.05)) <= 1.0)
    # exactly the recursion z_0 = e_0, z_k = a z_{k-1} + sqrt(1 - a^2) e_k on the same normals
    wide = Excitation("ou", (-5.0, -5.0), (5.0, 5.0), tau=0.3, std=0.1)  # clipping never acts
    got = wide.sample(np.random.default_rng(7), 300, 0.05)
    e = np.random.default_rng(7).standard_normal((300, 2)) * 0.5
    b, z = np.exp(-0.05 / 0.3), np.empty((300, 2))
    z[0] = e[0]
    for k in range(1, 300):
        z[k] = b * z[k - 1] + np.sqrt(1 - b * b) * e[k]
    np.testing.assert_array_equal(got, z)
    assert wide.sample(np.random.default_rng(7), 1, 0.05).shape == (1, 2)


def test_initial_states_by_rejection():
    box = Box.cube(2)
    init = InitialStates(box, gaussian_pdf([0.2, -0.1], 0.25), name="gaussian")
    X = np.array([init.sample(r) for r in episode_rngs(0, 1500)])
    # truncation of the Gaussian by the box is negligible (>= 3.6 std away)
    se = 0.25 / np.sqrt(1500)
    np.testing.assert_allclose(X.mean(axis=0), [0.2, -0.1], atol=4 * se)
    np.testing.assert_allclose(X.std(axis=0), [0.25, 0.25], atol=4 * 0.25 / np.sqrt(2 * 1500))
    with pytest.raises(DensnavError, match="not positive anywhere"):
        InitialStates(box, lambda X: np.zeros(len(X)))


def test_bad_collection_settings(tmp_path):
    with pytest.raises(DensnavError, match="control_dt 0.0123 s must be a positive multiple"):
        collect(tmp_path / "a.zarr", control_dt=0.0123, progress=False)
    with pytest.raises(DensnavError, match="control_dt must be a finite number > 0"):
        collect(tmp_path / "a.zarr", control_dt=-0.05, progress=False)
    with pytest.raises(DensnavError, match="episodes must be an integer >= 1"):
        collect(tmp_path / "a.zarr", n_episodes=0, progress=False)
    with pytest.raises(
        DensnavError, match="collect box: state dimension 2 does not match the box dimension 4"
    ):
        collect(tmp_path / "a.zarr", box=Box.cube(4), progress=False)
    assert not (tmp_path / "a.zarr").exists()


def test_robot_without_ctrlrange_cannot_be_excited(tmp_path):
    xml = (REPO / "sim" / "models" / "force_robot.xml").read_text()
    p = tmp_path / "free.xml"
    p.write_text(xml.replace('ctrlrange="-1 1"', ""))
    with pytest.raises(DensnavError, match="actuators need a ctrlrange to be excited"):
        collect(tmp_path / "a.zarr", str(p), progress=False)


def test_initial_states_from_a_problem_file(tmp_path):
    """``problem:PATH`` samples the problem's delta_0 (example2-wide: bump centred (0.5, 0.5))."""
    toml = REPO / "synthesis" / "problems" / "example2-wide.toml"
    init = initial_states(f"problem:{toml}", Box.cube(2))
    assert init.to_dict()["kind"] == "problem"
    X = np.array([init.sample(r) for r in episode_rngs(1, 1000)])
    assert np.all(Box.cube(2).contains(X))
    # exact mean and std of delta_0 restricted to the box, by Gauss-Legendre quadrature
    q = box_quadrature(Box.cube(2), 40)
    w = q.weights * init.pdf(q.points)
    mean = (w[:, None] * q.points).sum(axis=0) / w.sum()
    std = np.sqrt((w[:, None] * (q.points - mean) ** 2).sum(axis=0) / w.sum())
    assert np.all(mean > 0.05)  # the bump centred at (0.5, 0.5) tilts the law towards it
    np.testing.assert_allclose(X.mean(axis=0), mean, atol=4 * std.max() / np.sqrt(1000))


def test_shipped_dataset_regenerates():
    """The card's command regenerates the shipped arrays bit for bit (first 40 episodes here)."""
    ds = TrajectoryDataset.open(SHIPPED)
    card = (REPO / "datasets" / "README.md").read_text()
    assert "--episodes 300 --steps 200 --control-dt 0.05 --excitation uniform" in card
    settings = ds.attrs["collection"]
    assert (settings["n_episodes"], settings["n_steps"], settings["seed"]) == (300, 200, 0)
    assert ds.attrs["robot"]["model_hash"] == load_robot("velocity").model_hash
    size = sum(f.stat().st_size for f in SHIPPED.rglob("*") if f.is_file())
    assert size < 5e6 and 200 <= ds.n_episodes <= 1000
    assert ds.box == Box.cube(2) and np.all(ds.box.contains(ds.x))
    assert np.all(np.abs(ds.u) <= 1.0)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:

        out = Path(tmp) / "regen.zarr"
        rc = main(
            [
                "collect",
                str(out),
                "--robot",
                "velocity",
                "--episodes",
                "40",
                "--steps",
                "200",
                "--control-dt",
                "0.05",
                "--excitation",
                "uniform",
                "--initial",
                "uniform",
                "--seed",
                "0",
                "--quiet",
            ]
        )
        assert rc == 0
        new = TrajectoryDataset.open(out)
        n = new.n_samples
        assert new.n_episodes > 30
        np.testing.assert_array_equal(new.episode_ends, ds.episode_ends[: new.n_episodes])
        for key in ("x", "u", "xdot", "t"):
            np.testing.assert_array_equal(getattr(new, key), getattr(ds, key)[:n])


# ------------------------------------------------------------------ interruptions
_CHILD = """
import sys
from sim.collect import collect
collect(sys.argv[1], n_episodes=100000, n_steps=50, seed=7, batch=8, threads=1,
        chunk_rows=300, progress=False)
"""


def _staging(path: Path) -> Path:
    """The store being written: the staging folder beside ``path`` (``path`` once renamed)."""
    found = staging_dirs(path)
    return found[0] if found else path


def _committed(path: Path) -> int:
    meta = _staging(path) / "meta" / "episode_ends" / "zarr.json"
    try:
        return int(json.loads(meta.read_text())["shape"][0])
    except (OSError, ValueError, KeyError):
        return 0


def _spawn(path: Path) -> subprocess.Popen:
    env = os.environ | {"PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path)],
        env=env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def _wait_for_episodes(proc: subprocess.Popen, path: Path, at_least: int) -> None:
    deadline = time.monotonic() + 60
    while _committed(path) < at_least:
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, "collection made no progress"
        time.sleep(0.05)


def _check_prefix(ds: TrajectoryDataset, tmp_path: Path) -> None:
    """The committed episodes equal those of an uninterrupted run with the same seed."""
    ref = TrajectoryDataset.open(
        collect(
            tmp_path / "ref.zarr", n_episodes=ds.n_episodes + 10, n_steps=50, seed=7, progress=False
        ).path
    )
    k = ds.n_episodes
    assert ref.n_episodes >= k
    np.testing.assert_array_equal(ds.episode_ends, ref.episode_ends[:k])
    n = ds.n_samples
    for key in ("x", "u", "xdot", "t"):
        np.testing.assert_array_equal(getattr(ds, key), getattr(ref, key)[:n])


def _interrupted(path: Path, at_least: int, sig: int, pause: float = 0.0
                 ) -> subprocess.Popen:
    """A collection subprocess sent ``sig`` once it committed ``at_least`` episodes."""
    proc = _spawn(path)
    try:
        _wait_for_episodes(proc, path, at_least=at_least)
        time.sleep(pause)
        proc.send_signal(sig)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc


@pytest.mark.slow
def test_sigkill_leaves_finished_episodes(tmp_path):
    path = tmp_path / "killed.zarr"
    proc = _interrupted(path, 20, signal.SIGKILL, pause=0.3)
    assert proc.returncode == -signal.SIGKILL
    assert not path.exists()  # the old state (none); the killed writer's staging store stays
    ds = TrajectoryDataset.open(_staging(path))
    assert ds.status == "writing" and ds.n_episodes >= 20
    _check_prefix(ds, tmp_path)


@pytest.mark.slow
def test_ctrl_c_stops_after_the_batch(tmp_path):
    path = tmp_path / "interrupted.zarr"
    proc = _interrupted(path, 10, signal.SIGINT)
    assert proc.returncode == 0, proc.stderr.read().decode()
    assert staging_dirs(path) == []
    ds = TrajectoryDataset.open(path)
    assert ds.status == "interrupted"
    assert ds.attrs["episodes_attempted"] % 8 == 0 and ds.attrs["episodes_attempted"] < 100000
    assert ds.n_episodes == ds.attrs["episodes_attempted"] - ds.attrs["n_dropped"]
    _check_prefix(ds, tmp_path)
