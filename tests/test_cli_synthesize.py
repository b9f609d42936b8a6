"""`densnav synthesize` end to end (analytic model), JSON output; failures write nothing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from densnav.cli import main
from estimation.edmd import GeneratorEDMD
from estimation.model import OperatorModel
from synthesis import DensityController, NavigationProblem

PROBLEMS = Path(__file__).resolve().parents[1] / "synthesis" / "problems"
WIDE = PROBLEMS / "example2-wide.toml"


def test_synthesize_json_and_artifact(tmp_path, capsys):
    out = tmp_path / "ctrl.npz"
    args = ["synthesize", "--problem", str(WIDE), "--model", "analytic:single-integrator",
            "--out", str(out), "--json"]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["status"] == "optimal"
    assert summary["n_variables"] == 135 and summary["n_constraints"] > 135
    assert summary["build_seconds"] >= 0 and summary["solve_seconds"] > 0
    ctrl = DensityController.load(out)
    assert ctrl.objective_predicted == summary["objective_predicted"]
    assert 150 < summary["objective_predicted"] < 234.7  # below the trivial bound of the contract
    U = ctrl(np.array([[0.5, 0.5], [-1.0, 1.0]]))
    assert np.all(np.abs(U) <= 1.0)
    # existing output needs --overwrite
    assert main(args) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(args + ["--overwrite", "--solver", "clarabel", "--dictionary", "legendre:6"]) == 0
    s2 = json.loads(capsys.readouterr().out)
    assert s2["solver"] == "clarabel" and s2["dictionary"] == "legendre:6"


def test_infeasible_problem_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "hard.toml"
    bad.write_text(WIDE.read_text() + '\n[[unsafe]]\nkind = "disk"\ncenter = [0.5, 0.0]\n'
                   'radius = 0.2\ngamma = 0.0\nname = "wall"\n')
    out = tmp_path / "ctrl.npz"
    code = main(["synthesize", "--problem", str(bad), "--model", "analytic:single-integrator",
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and not out.exists()
    assert "infeasible" in err and "'wall'" in err and "Traceback" not in err


def test_bad_model_and_problem(tmp_path, capsys):
    out = tmp_path / "c.npz"
    assert main(["synthesize", "--problem", str(WIDE), "--model", "analytic:unicycle",
                 "--out", str(out)]) == 2
    assert "analytic:unicycle" in capsys.readouterr().err
    assert main(["synthesize", "--problem", str(WIDE), "--model", "analytic:double-integrator",
                 "--out", str(out)]) == 2
    assert "state dimension 4" in capsys.readouterr().err
    assert main(["synthesize", "--problem", str(tmp_path / "none.toml"), "--model",
                 "analytic:single-integrator", "--out", str(out)]) == 2
    assert "no such problem file" in capsys.readouterr().err
    assert not out.exists()


def test_operator_model_file(tmp_path, capsys):
    box = NavigationProblem.from_toml(WIDE).box
    rng = np.random.default_rng(0)
    X, U = box.sample(rng, 3000), rng.uniform(-1, 1, (3000, 2))
    model = tmp_path / "model.npz"
    est = GeneratorEDMD("legendre:2", box=box).fit(X, U, U.copy())
    OperatorModel.from_estimator(est).save(model)
    out = tmp_path / "c.npz"
    assert main(["synthesize", "--problem", str(WIDE), "--model", str(model), "--out", str(out),
                 "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["objective_predicted"] > 150 and s["model"] == str(model)
    assert DensityController.load(out).info["model"] == str(model)
