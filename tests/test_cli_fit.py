"""`densnav fit`: report, JSON, artifact, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import write_dataset, zoh_single_integrator

from densnav.cli import main
from estimation.diagnostics import field_error
from estimation.model import OperatorModel
from estimation.operators import single_integrator

SHIPPED = Path(__file__).resolve().parents[1] / "datasets" / "velocity-robot.zarr"


def test_fit_shipped_dataset_json(tmp_path, capsys):
    out = tmp_path / "model.npz"
    rc = main(["fit", str(SHIPPED), "--dictionary", "legendre:4", "--out", str(out), "--json"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)  # ONE JSON object
    for key in ("samples", "D", "seconds", "condition_number_G", "heldout", "generator_error"):
        assert key in r
    assert r["D"] == 15 and r["derivatives"] == "xdot" and r["heldout_episodes"] > 0
    # qvel of the stiff servo (tau = 1e-4 s): the lag bias is ~1e-17, rounding dominates
    assert r["generator_error"]["max"] <= 1e-10
    assert r["heldout"]["dpsi_relative_error"] <= 1e-10
    model = OperatorModel.load(out)
    assert model.data["train_episodes"] == r["train_episodes"]
    assert model.diagnostics["generator_error"]["max"] == r["generator_error"]["max"]


def test_fit_report_and_errors(tmp_path, capsys):
    out = tmp_path / "m.npz"
    assert main(["fit", str(SHIPPED), "--dictionary", "legendre:3", "--out", str(out),
                 "--derivatives", "backward", "--no-drift", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "rel. error per L_j" in text and "drift fixed 0" in text and "backward" in text
    assert main(["fit", str(SHIPPED), "--dictionary", "legendre:3", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["fit", str(SHIPPED), "--dictionary", "hermite:3", "--out", str(out),
                 "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert "hermite:3" in err and "Traceback" not in err
    assert main(["fit", str(tmp_path / "nope.zarr"), "--out", str(out), "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert "nope.zarr" in err and "no such dataset" in err and "Traceback" not in err


def test_fit_discrete_reports_its_fields_against_the_analytic_model(tmp_path, capsys):
    """The discrete fit's report compares its vector fields (the coordinate rows of its
    generators) with the robot's analytic model, as the generator fits do (measured 2.0e-3:
    the second-order inversion of the 0.05 s transition operator)."""
    out = tmp_path / "d.npz"
    assert main(["fit", str(SHIPPED), "--dictionary", "legendre:3", "--out", str(out),
                 "--derivatives", "discrete", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["derivatives"] == "discrete:second_order"
    assert r["field_error"]["reference"] == "analytic:single-integrator"
    model = OperatorModel.load(out)
    ref = field_error(model.fields, single_integrator(2), model.dictionary.box)
    assert r["field_error"]["per_field"] == pytest.approx(ref["per_field"], rel=1e-12)
    assert r["field_error"]["max"] <= 1e-2


def _one_line_error(capsys, argv, *fragments):
    assert main(argv + ["--quiet"]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    for f in fragments:
        assert f in err, (f, err)


def test_fit_bad_input_is_one_line(tmp_path, capsys):
    rng = np.random.default_rng(1)
    X, U, _, ends = zoh_single_integrator(rng, 4, 10, 0.05)
    small = write_dataset(tmp_path / "small.zarr", X, U, U, ends, 0.05, robot="velocity")
    out = str(tmp_path / "m.npz")
    # 4 episodes (round(0.1 * 4) = 0 held out) x 10 rows = 40 samples: rank 40 < 135
    # regressors D (m + 1) of legendre:8 (D = 45) with m = 2
    _one_line_error(capsys, ["fit", str(small), "--dictionary", "legendre:8", "--out", out],
                    "G has rank 40 < 135 = D(m+1) regressors", "N = 40 samples", "ridge > 0")
    _one_line_error(capsys, ["fit", str(small), "--out", out, "--holdout", "1.5"],
                    "--holdout must be in [0, 1), got 1.5")
    _one_line_error(capsys, ["fit", str(small), "--out", out, "--derivatives", "discrete",
                             "--scheduler", "tcp://127.0.0.1:1"], "--scheduler", "not discrete")
    _one_line_error(capsys, ["fit", str(small), "--dictionary", "rbf:grid=3", "--out", out],
                    "rbf:grid=3")
    assert not Path(out).exists()  # nothing half-written


def test_fit_without_xdot_uses_backward_differences(tmp_path, capsys):
    rng = np.random.default_rng(0)
    X, U, _, ends = zoh_single_integrator(rng, 20, 40, 0.05)
    path = write_dataset(tmp_path / "noxdot.zarr", X, U, None, ends, 0.05, robot="velocity")
    out = tmp_path / "m.npz"
    assert main(["fit", str(path), "--dictionary", "legendre:4", "--out", str(out),
                 "--json", "--holdout", "0.2"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["derivatives"] == "backward" and r["heldout"]["dpsi_reference"] == "backward"
    assert r["generator_error"]["max"] <= 1e-8  # exact ZOH single integrator
    assert r["samples"] == 16 * 39
    assert main(["fit", str(path), "--out", str(out), "--overwrite", "--derivatives", "xdot"]) == 2
    assert "no data/xdot" in capsys.readouterr().err
    short = write_dataset(tmp_path / "short.zarr", X[:5], U[:5], None, np.arange(1, 6), 0.05)
    assert main(["fit", str(short), "--dictionary", "legendre:1", "--out", str(out),
                 "--overwrite"]) == 2
    assert "episodes too short" in capsys.readouterr().err
