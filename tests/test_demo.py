"""End to end: ``densnav demo`` (small settings) and ``densnav evaluate`` on its controller."""

from __future__ import annotations

import json
import tomllib

import pytest

from densnav.cli import main
from densnav.metrics import read_metrics
from densnav.paths import default_problem_path
from densnav.recording_reader import read_recording


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "run"
    code = main(["demo", "--out", str(out), "--rollouts", "100", "--quiet"])
    assert code == 0
    return out


@pytest.mark.slow
def test_demo_writes_a_sane_run_folder(demo_run, capsys):
    for name in ("problem.toml", "model.npz", "controller.npz", "metrics.json", "recording.rrd",
                 "figure.png", "pipeline.json"):
        assert (demo_run / name).is_file(), name
    m = read_metrics(demo_run)
    pred, mc = m["objective_predicted"], m["objective_mc"]
    # the chain program's prediction is honest: within 1 % of the MuJoCo Monte-Carlo objective
    # (measured +0.03 %), and the feedback is within 1 % of the open-loop optimum per state
    assert abs(mc - pred) / pred < 0.01
    assert m["objective_mc_stderr"] < 0.05 * mc
    assert m["max_abs_u"] <= 1.0 + 1e-12  # u_max = 1 (saturated controller)
    assert m["unsafe_entry_fraction"] == 0.0  # Example 2 has no unsafe set
    assert m["n_rollouts"] == 100
    assert abs(m["objective_tail_estimate"]) <= m["objective_tail_bound"]
    assert 0.99 <= m["optimality_ratio"] <= 1.0 + 1e-3
    rec = read_recording(demo_run)
    assert rec.scalar("/metrics/final/objective_mc") == pytest.approx(mc)
    assert rec.properties["dataset"]["summary_json"] != "null"
    timings = json.loads((demo_run / "pipeline.json").read_text())["timings_seconds"]
    assert set(timings) == {"data", "fit", "synthesis", "evaluate", "write"}


@pytest.mark.slow
def test_evaluate_cli_on_demo_controller(demo_run, tmp_path, capsys):
    out = tmp_path / "eval"
    code = main(["evaluate", "--problem", str(demo_run / "problem.toml"), "--controller",
                 str(demo_run / "controller.npz"), "--out", str(out), "--rollouts", "20",
                 "--horizon", "20", "--quiet", "--reference-rollouts", "0"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "objective_mc" in printed and "densnav replay" in printed
    assert (out / "recording.rrd").is_file() and (out / "figure.png").is_file()
    assert read_metrics(out)["horizon"] == pytest.approx(20.0)
    # dataset provenance traced through the controller's operator model
    dataset = json.loads(read_recording(out).properties["dataset"]["summary_json"])
    assert dataset["path"].endswith("velocity-robot.zarr") and dataset["n_samples"] > 0


@pytest.mark.slow
def test_evaluate_refuses_controller_of_another_problem(demo_run, tmp_path, capsys):
    spec = tomllib.loads((demo_run / "problem.toml").read_text())
    text = (demo_run / "problem.toml").read_text().replace("center = [0.5, -0.5]",
                                                           "center = [-0.5, -0.5]")
    assert text != (demo_run / "problem.toml").read_text() and spec["name"]
    other = tmp_path / "other.toml"
    other.write_text(text)
    code = main(["evaluate", "--problem", str(other), "--controller",
                 str(demo_run / "controller.npz"), "--out", str(tmp_path / "x"), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "another problem" in err and "objective" in err
    assert not (tmp_path / "x" / "metrics.json").exists()


def test_evaluate_missing_controller_file(tmp_path, capsys):
    code = main(["evaluate", "--problem", str(default_problem_path()), "--controller",
                 str(tmp_path / "none.npz"), "--out", str(tmp_path / "o")])
    assert code == 2
    assert "no such file" in capsys.readouterr().err
