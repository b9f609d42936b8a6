"""The shipped force-robot and flow-robot datasets: regeneration from their cards, coverage, and
the fitted dynamics against the analytic models (real MuJoCo data)."""

from __future__ import annotations

import csv
import json
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

from densnav.cli import main
from densnav_data.dataset import TrajectoryDataset
from densnav_data.geometry import Box
from estimation.diagnostics import coverage, field_error, generator_error
from estimation.dictionaries import make_dictionary
from estimation.edmd import GeneratorEDMD
from estimation.model import OperatorModel
from estimation.operators import VectorFieldOperators, analytic_model
from sim.robots import load_robot
from synthesis.actuation import analytic_for_robot

REPO = Path(__file__).resolve().parents[1]
CARD = REPO / "datasets" / "README.md"
FORCE = REPO / "datasets" / "force-robot.zarr"
FLOW = REPO / "datasets" / "flow-robot.zarr"
FORCE_BOX = Box((-1.0, -1.0, -1.5, -1.5), (1.0, 1.0, 1.5, 1.5))  # force-example2's domain


def _card_command(name: str) -> list[str]:
    """The card's regeneration command for datasets/NAME (the densnav arguments)."""
    m = re.search(rf"^densnav collect datasets/{re.escape(name)} .*$", CARD.read_text(), re.M)
    assert m, f"no regeneration command for {name} in the card"
    return shlex.split(m.group(0))[1:]


def _regenerates(name: str, shipped: Path, episodes: int, tmp_path: Path) -> None:
    args = _card_command(name)
    args[1] = str(tmp_path / name)
    args[args.index("--episodes") + 1] = str(episodes)
    assert main(args + ["--quiet"]) == 0
    new, ds = TrajectoryDataset.open(args[1]), TrajectoryDataset.open(shipped)
    assert new.n_episodes >= episodes // 2
    np.testing.assert_array_equal(new.episode_ends, ds.episode_ends[: new.n_episodes])
    for key in ("x", "u", "xdot", "t"):
        np.testing.assert_array_equal(getattr(new, key), getattr(ds, key)[: new.n_samples])
    size = sum(f.stat().st_size for f in shipped.rglob("*") if f.is_file())
    assert size < 3e6, size


def test_force_dataset_regenerates_and_covers_the_velocity_box(tmp_path):
    _regenerates("force-robot.zarr", FORCE, 60, tmp_path)
    ds = TrajectoryDataset.open(FORCE)
    assert ds.box == FORCE_BOX and ds.attrs["robot"]["model_hash"] == load_robot("force").model_hash
    X = ds.x
    v = coverage(X[:, 2:], Box.cube(2, 1.5), bins=10)  # the velocity box force-example2 needs
    assert v["occupied_5"] == 1.0
    assert np.all(np.abs(X[:, 2:]).max(axis=0) > 1.4)  # beyond the terminal speed |u|/d = 1
    assert np.mean(np.any(np.abs(X[:, 2:]) > 1.0, axis=1)) > 0.1
    assert coverage(X, FORCE_BOX, bins=6)["occupied"] > 0.8


def test_force_fit_is_the_damped_double_integrator():
    """xdot = (qvel, qacc from mj_forward) is the continuous-time vector field at each sample, and
    the fields are linear, so the fit is exact up to rounding: ||dL|| <= 100 eps cond(G)."""
    ds = TrajectoryDataset.open(FORCE)
    ref = analytic_for_robot(ds.attrs["robot"])
    assert ref.name == "analytic:double-integrator:damping=1,mass=1"
    assert analytic_model(ref.name).name == ref.name  # the report's name is a --model
    d = make_dictionary("legendre:3", ds.box)
    est = GeneratorEDMD(d).fit_dataset(ds)
    rounding = 100 * np.finfo(float).eps * est.condition_number_
    assert generator_error(est.generators_, d, ref)["max"] <= rounding
    assert field_error(est.predict_fields, ref, ds.box)["max"] <= rounding


def test_flow_dataset_regenerates_and_the_current_is_recovered(tmp_path):
    """The drift f_0 = w (the vortex) within 2 % RMS over the box on legendre:12. The input
    fields f_j = e_j carry the physics bias of qvel, the mean velocity over the last physics
    step: -h/2 dw/dx e_j, RMS over the box <= h/2 max||dw/dx||."""
    _regenerates("flow-robot.zarr", FLOW, 20, tmp_path)
    ds = TrajectoryDataset.open(FLOW)
    robot = load_robot("flow")
    assert ds.attrs["robot"]["flow"] == robot.flow.to_dict()
    ref = analytic_for_robot(ds.attrs["robot"])
    d = make_dictionary("legendre:12", ds.box)
    est = GeneratorEDMD(d).fit_dataset(ds)
    err = field_error(est.predict_fields, ref, ds.box)["per_field"]
    assert err[0] <= 0.02, err
    J = np.linalg.norm(robot.flow.jacobian(Box.cube(2).grid(201)), ord=2, axis=(1, 2)).max()
    assert max(err[1:]) <= 0.5 * robot.timestep * J * 1.2, (err, J)


def _positions_csv(ds: TrajectoryDataset, path: Path, episodes: int) -> Path:
    """Episodes of a force dataset as a CSV of time, episode, positions and inputs only."""
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["run", "t", "x", "y", "fx", "fy"])
        for k in range(episodes):
            ep = ds.episode(k)
            for t, q, u in zip(ep["t"], ep["x"][:, :2], ep["u"], strict=True):
                w.writerow([k, repr(float(t)), *map(repr, map(float, q)),
                            *map(repr, map(float, u))])
    return path


@pytest.mark.slow
def test_positions_only_csv_fits_the_force_robot(tmp_path, capsys):
    """A CSV of positions and inputs (no velocities, no xdot) fits the 4-D force robot. Against
    the fit on the logged qvel it differs by MuJoCo's own time stepping, which the positions
    see and qacc does not: implicit Euler on the damping, v+ = (v + h u / m) / (1 + h d / m),
    is the exact flow of damping and gain both smaller by the factor 1 - h d / (2 m) (0.25 %
    at h = 5 ms). The differencing itself is O(dt^2) (tests/test_positions.py)."""
    ds = TrajectoryDataset.open(FORCE)
    n = 400
    path = _positions_csv(ds, tmp_path / "positions.csv", n)
    store = tmp_path / "positions.zarr"
    assert main(["collect", str(store), "--from-csv", str(path), "--state-columns", "x,y",
                 "--control-columns", "fx,fy", "--episode-column", "run", "--time-column", "t",
                 "--sampling", "end_of_hold", "--quiet"]) == 0
    pos = TrajectoryDataset.open(store)
    assert pos.n_state == 2 and not pos.has_xdot
    out = tmp_path / "m.npz"
    assert main(["fit", str(store), "--dictionary", "legendre:1", "--out", str(out),
                 "--derivatives", "positions", "--velocity-bound", "1.5", "--holdout", "0",
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["derivatives"] == "positions:end_of_hold" and report["D"] == 5
    model = OperatorModel.load(out)
    d = make_dictionary("legendre:1", FORCE_BOX)
    qvel = GeneratorEDMD(d).fit_dataset(ds, episodes=np.arange(n))
    err = field_error(model.fields, VectorFieldOperators(qvel.predict_fields, 4, 2, "qvel"),
                      FORCE_BOX)["per_field"]
    h, damping, mass = 0.005, 1.0, 1.0
    step_bias = h * damping / (2 * mass)
    assert err[0] <= step_bias and 0.5 * step_bias <= min(err[1:]) <= max(err[1:]) <= 1.5 * (
        step_bias), err
    # the same comparison is in the fit report of the MuJoCo dataset itself
    assert main(["fit", str(FORCE), "--dictionary", "legendre:1", "--out", str(tmp_path / "f.npz"),
                 "--derivatives", "positions", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)["positions_vs_qvel"]
    assert max(rep["field_error"]["per_field"]) <= 1.5 * step_bias
