"""recording.rrd read back with rerun's chunk reader: entities, values, blueprint, properties."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from densnav.display import DisplayFrame
from densnav.evaluation import evaluate
from densnav.metrics import read_metrics
from densnav.paths import default_problem_path
from densnav.recording import final_scalars, write_recording
from densnav.recording_reader import decode_image, read_recording
from densnav_data.errors import DensnavError
from synthesis.baselines import make_baseline
from synthesis.problem import NavigationProblem

C = np.array([0.5, -0.5])


def p_control(X, t):
    return np.clip(5.0 * (C - X), -1.0, 1.0)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = NavigationProblem.from_toml(default_problem_path()).to_dict()
    d["unsafe"] = [{"kind": "disk", "center": [0.0, 0.5], "radius": 0.2, "gamma": 0.1,
                    "name": "pillar"}]
    problem = NavigationProblem.from_dict(d)
    res = evaluate(problem, p_control, n_rollouts=20, horizon=6.0, control_dt=0.1,
                   progress=False, reference_rollouts=0)
    out = tmp_path_factory.mktemp("run")
    paths = res.save(out, figure=False, extra_properties={"dataset": {"path": "synthetic"}})
    return res, out, paths["recording"], read_recording(paths["recording"])


def test_metric_scalars_equal_metrics_json(run):
    res, out, _, rec = run
    metrics = read_metrics(out)
    expected = final_scalars(metrics)
    assert "objective_mc" in expected and "unsafe/pillar/occupation" in expected
    for key, value in expected.items():
        assert rec.scalar(f"/metrics/final/{key}") == pytest.approx(value, rel=1e-12, abs=1e-15)
    running = rec.values("/metrics/series/objective_running", "Scalars:scalars")
    assert len(running) == res.rollouts.t.size
    assert float(running[-1][0]) == pytest.approx(metrics["objective_mc_truncated"], rel=1e-9)


def test_rollout_positions_equal_simulated(run):
    res, _, _, rec = run
    frame = DisplayFrame.from_dict(json.loads(rec.properties["display_frame"]["json"]))
    ent = rec.entities["/domain/rollouts/robots"]
    t = res.rollouts.t
    X = res.rollouts.X
    assert len(ent.times) == t.size  # one frame per control step for this short run
    for j, tj in enumerate(ent.times):
        k = int(np.argmin(np.abs(t - tj)))
        pos = np.asarray(ent.components["Points2D:positions"][j], dtype=float)
        assert np.allclose(frame.to_world(pos), X[: pos.shape[0], k], atol=1e-5)  # float32
    assert pos.shape[0] == min(64, X.shape[0])


def test_density_image_has_grid_shape_and_values(run):
    res, _, _, rec = run
    frame = DisplayFrame.from_dict(json.loads(rec.properties["display_frame"]["json"]))
    ent = rec.entities["/domain/objective_density"]
    img = decode_image(ent.components["DepthImage:buffer"][0],
                       ent.components["DepthImage:format"][0])
    assert img.shape == (frame.pixels, frame.pixels)
    m = res.problem.objective_density(frame.cell_centers(), ent.times[0]).reshape(img.shape)
    assert np.allclose(img, m, rtol=1e-6, atol=1e-7)
    # y axis of the viewer points down: row 0 is the top of the domain (x2 = hi)
    top = frame.cell_centers()[: frame.pixels]
    assert np.allclose(top[:, 1], res.problem.box.hi[1] - frame.h[1] / 2)
    occ = rec.entities["/occupancy/empirical"]
    occ_img = decode_image(occ.components["DepthImage:buffer"][0],
                           occ.components["DepthImage:format"][0])
    # the occupation image integrates to mass x horizon (eq. 9 measure of the whole domain)
    total = occ_img.sum() * np.prod(frame.h)
    assert total == pytest.approx(res.problem.initial.mass * res.rollouts.t[-1], rel=1e-5)


def test_blueprint_properties_and_geometry(run):
    _, _, _, rec = run
    assert rec.n_blueprints >= 1
    kinds = [k for k, _ in rec.views]
    assert kinds.count("2D") == 2 and "TimeSeries" in kinds and "TextDocument" in kinds, rec.views
    for key in ("problem", "controller", "dataset", "evaluation", "display_frame"):
        assert key in rec.properties
    assert rec.properties["problem"]["name"] == "example2-wide"
    assert "synthetic" in rec.properties["dataset"]["summary_json"]
    for ent in ("/domain/vector_field", "/domain/rollouts/trails", "/domain/unsafe/pillar",
                "/domain/equilibrium", "/domain/center_trajectory", "/occupancy/transported",
                "/summary"):
        assert ent in rec.entities, ent
    arrows = rec.entities["/domain/vector_field"]
    assert "Arrows2D:vectors" in arrows.components
    assert "Scalars" in rec.summary()


def test_rrd_verify_exits_zero(run):
    _, _, path, _ = run
    rerun = Path(sys.executable).parent / "rerun"
    exe = str(rerun) if rerun.exists() else "rerun"
    env = dict(os.environ, CI="1")
    proc = subprocess.run([exe, "rrd", "verify", str(path)], capture_output=True, text=True,
                          env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_truncated_and_foreign_files_are_clear_errors(run, tmp_path):
    _, _, path, _ = run
    data = Path(path).read_bytes()
    bad = tmp_path / "truncated.rrd"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(DensnavError, match="truncated.rrd: not a readable rerun recording"):
        read_recording(bad)
    text = tmp_path / "notes.rrd"
    text.write_text("hello")
    with pytest.raises(DensnavError, match="not a readable rerun recording"):
        read_recording(text)
    with pytest.raises(DensnavError, match="no such recording"):
        read_recording(tmp_path / "missing.rrd")


def test_display_frame_roundtrip():
    f = DisplayFrame((-1.0, -2.0), (3.0, 2.0), 40)
    X = np.random.default_rng(0).uniform(-1, 2, (10, 2))
    assert np.allclose(f.to_world(f.to_display(X)), X)
    assert np.allclose(f.to_display(np.array([[-1.0, 2.0]])), [[0.0, 0.0]])  # top-left corner


def test_one_dimensional_problem_is_refused(run, tmp_path):
    res, _, _, _ = run

    class Fake:
        problem = type("P", (), {"box": type("B", (), {"n": 1})()})()

    with pytest.raises(DensnavError, match="dimension >= 2"):
        write_recording(tmp_path / "x.rrd", Fake())


def test_force_robot_recording_in_the_position_plane(tmp_path):
    path = Path(default_problem_path()).parent / "suite" / "force-example2.toml"
    problem = NavigationProblem.from_toml(path)
    assert problem.box.n == 4
    res = evaluate(problem, make_baseline("proportional", problem), n_rollouts=6, horizon=3.0,
                   control_dt=0.05, progress=False, reference_rollouts=0)
    rec = read_recording(res.save(tmp_path)["recording"])
    frame = DisplayFrame.from_dict(json.loads(rec.properties["display_frame"]["json"]))
    ent = rec.entities["/domain/rollouts/robots"]
    last = np.asarray(ent.components["Points2D:positions"][-1], dtype=float)
    k = int(np.argmin(np.abs(res.rollouts.t - ent.times[-1])))
    assert np.allclose(frame.to_world(last), res.rollouts.X[:, k, :2], atol=1e-5)
    assert (tmp_path / "figure.png").stat().st_size > 10_000
