"""`densnav synthesize` end to end (analytic model, both methods), JSON output; failures write
nothing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from densnav.benchmark import SUITE_DIR
from densnav.cli import main
from estimation.edmd import GeneratorEDMD
from estimation.model import OperatorModel
from synthesis import ChainController, DensityController, NavigationProblem
from synthesis.policies import load_policy

PROBLEMS = Path(__file__).resolve().parents[1] / "synthesis" / "problems"
WIDE = PROBLEMS / "example2-wide.toml"


def test_synthesize_json_and_artifact(tmp_path, capsys):
    out = tmp_path / "ctrl.npz"
    args = ["synthesize", "--problem", str(WIDE), "--model", "analytic:single-integrator",
            "--out", str(out), "--json"]
    assert main(args + ["--cells", "64"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["status"] == "optimal" and summary["method"] == "chain"
    assert summary["cells"] == [64, 64] and summary["solver"] == "policy-iteration"
    ctrl = ChainController.load(out)
    assert ctrl.objective_predicted == summary["objective_predicted"]
    # the chain's value is below the trivial bound and within 0.2 % of the continuum optimum
    # (233.89, the closed form of the open-loop optimum per initial state)
    assert 233.4 < summary["objective_predicted"] < summary["objective_upper_bound"] < 234.7
    U = ctrl(np.array([[0.5, 0.5], [-1.0, 1.0]]))
    assert np.all(np.abs(U) <= 1.0)
    # existing output needs --overwrite
    assert main(args) == 2
    assert "already exists" in capsys.readouterr().err
    paper = args + ["--overwrite", "--method", "paper", "--solver", "clarabel", "--dictionary",
                    "legendre:6"]
    assert main(paper) == 0
    s2 = json.loads(capsys.readouterr().out)
    assert s2["method"] == "paper" and s2["solver"] == "clarabel"
    assert s2["dictionary"] == "legendre:6" and s2["n_variables"] >= 3 * 28  # rho, rho_bar_1, 2
    assert isinstance(load_policy(out), DensityController)


def test_options_of_the_other_method_are_refused(tmp_path, capsys):
    out = tmp_path / "ctrl.npz"
    base = ["synthesize", "--problem", str(WIDE), "--model", "analytic:single-integrator",
            "--out", str(out)]
    assert main(base + ["--method", "paper", "--cells", "32"]) == 2
    assert "--cells: not an option of method 'paper'" in capsys.readouterr().err
    assert main(base + ["--dictionary", "legendre:6"]) == 2
    assert "--dictionary: not an option of method 'chain'" in capsys.readouterr().err
    assert main(base + ["--solver", "clarabel"]) == 2
    assert "method 'chain' solves with one of ['exact', 'lp']" in capsys.readouterr().err
    assert not out.exists()


def test_infeasible_problem_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "hard.toml"
    bad.write_text(WIDE.read_text() + '\n[[unsafe]]\nkind = "disk"\ncenter = [0.5, 0.0]\n'
                   'radius = 0.2\ngamma = 0.0\nname = "wall"\n')
    out = tmp_path / "ctrl.npz"
    cmd = ["synthesize", "--problem", str(bad), "--model", "analytic:single-integrator",
           "--out", str(out)]
    # the wide delta_0 covers the box, so it starts inside the hard disk: both methods refuse
    assert main(cmd + ["--cells", "32"]) == 2
    err = capsys.readouterr().err
    assert "delta_0 puts mass" in err and "'wall'" in err and "Traceback" not in err
    assert main(cmd + ["--method", "paper"]) == 2
    err = capsys.readouterr().err
    assert "infeasible" in err and "'wall'" in err and "Traceback" not in err
    assert not out.exists()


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
    assert s["objective_predicted"] > 233.0 and s["model"] == str(model)
    assert load_policy(out).info["model"] == str(model)


def test_bootstrap_interval_beside_the_prediction(tmp_path, capsys):
    """A model fitted with --bootstrap B: densnav synthesize prints the 95 % interval of the
    predicted objective beside it (and records it); --no-interval skips it."""
    data = Path(__file__).resolve().parents[1] / "datasets" / "velocity-robot.zarr"
    model = tmp_path / "boot.npz"
    assert main(["fit", str(data), "--dictionary", "legendre:2", "--bootstrap", "8", "--out",
                 str(model), "--quiet"]) == 0
    capsys.readouterr()
    narrow = PROBLEMS / "suite" / "example2-narrow.toml"
    out = tmp_path / "c.npz"
    args = ["synthesize", "--problem", str(narrow), "--model", str(model), "--out", str(out),
            "--cells", "32"]
    assert main(args) == 0
    line = capsys.readouterr().out
    assert "predicted objective" in line and "(95 %, 8 replicates, grid +- " in line
    assert main(args + ["--overwrite", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    iv = s["objective_interval"]
    assert iv["replicates"] == 8 and iv["lo"] <= iv["hi"]
    assert load_policy(out).info["objective_interval"] == iv
    assert main(args + ["--overwrite", "--json", "--no-interval"]) == 0
    assert json.loads(capsys.readouterr().out)["objective_interval"] is None


def test_analytic_robot_model_and_the_warning_for_other_dynamics(tmp_path, capsys):
    """``--model analytic:robot`` is the problem's robot's own model (the damped double
    integrator of the force robot); the undamped ``analytic:double-integrator`` is used as
    asked but warned about, with the size of the difference; a bad parameter is named."""
    problem = str(SUITE_DIR / "force-example2.toml")
    common = ["synthesize", "--problem", problem, "--cells", "6", "6", "5", "5", "--json"]
    assert main(common + ["--model", "analytic:robot", "--out", str(tmp_path / "a.npz")]) == 0
    robot = capsys.readouterr()
    assert "warning" not in robot.err
    spelled = "analytic:double-integrator:damping=1,mass=1"
    assert main(common + ["--model", spelled, "--out", str(tmp_path / "b.npz")]) == 0
    same = capsys.readouterr()
    assert "warning" not in same.err
    assert json.loads(same.out)["objective_predicted"] == json.loads(robot.out)[
        "objective_predicted"]
    assert main(common + ["--model", "analytic:double-integrator",
                          "--out", str(tmp_path / "c.npz")]) == 0
    other = capsys.readouterr()
    # f_0's velocity rows are -v on the robot and 0 here: an O(1) relative difference
    assert "is not the dynamics of the problem's robot" in other.err and "damping=1" in other.err
    assert main(common + ["--model", "analytic:double-integrator:damping=-", "--out",
                          str(tmp_path / "d.npz")]) == 2
    assert "'damping=-' is not one of damping=NUMBER, mass=NUMBER" in capsys.readouterr().err
