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
    # the domain and two occupancy views (p_control exposes no rho); two plots; the table
    assert kinds.count("2D") == 3 and kinds.count("TimeSeries") == 2, rec.views
    assert "TextDocument" in kinds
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


def test_viewer_opens_paused_at_the_first_time(run):
    res, _, _, rec = run
    panel = rec.blueprint["/time_panel"]
    assert panel["TimePanelBlueprint:timeline"] == "sim_time"
    assert panel["TimePanelBlueprint:play_state"] == 1  # rerun's PlayState.Paused
    for side in ("/blueprint_panel", "/selection_panel"):
        assert rec.blueprint[side]["PanelBlueprint:state"] == 2  # collapsed
    first = min(min(e.times) for e in rec.entities.values() if e.times)
    assert first == pytest.approx(0.0)
    assert rec.entities["/domain/rollouts/robots"].times[0] == pytest.approx(0.0)


def test_running_objective_has_its_own_plot(run):
    res, _, _, rec = run
    plots = {name: q for name, q in rec.view_contents.items()
             if ("TimeSeries", name) in rec.views}
    alone = [q for q in plots.values() if q == ["/metrics/series/objective_running"]]
    assert len(alone) == 1, plots
    others = next(q for q in plots.values() if q != alone[0])
    assert sorted(others) == sorted(f"/metrics/series/{n}" for n in res.series
                                    if n != "objective_running")
    scale = {n: float(np.nanmax(np.abs(v))) for n, v in res.series.items()}
    assert scale["objective_running"] > 3 * max(scale[q.rsplit("/", 1)[1]] for q in others)
    # both plots over [0, T] (not around the cursor), the second with room for its legend
    axes = [c for path, c in rec.blueprint_rows.items() if path.endswith("/TimeAxis")]
    assert len(axes) == 2 and all(a["TimeAxis:view_range"]["start"] == 0 and
                                  a["TimeAxis:view_range"]["end"] == int(res.rollouts.t[-1] * 1e9)
                                  for a in axes)
    (y_axis,) = [c for path, c in rec.blueprint_rows.items() if path.endswith("/ScalarAxis")]
    lo, hi = y_axis["ScalarAxis:range"]
    top = max(scale[q.rsplit("/", 1)[1]] for q in others)
    assert lo <= 0 and hi >= 1.9 * top


def test_occupancy_views_side_by_side_with_visible_colour_ranges(run):
    _, _, _, rec = run
    names = {name for kind, name in rec.views if kind == "2D"}
    emp = next(n for n in names if "/occupancy/empirical" in rec.view_contents[n])
    trans = next(n for n in names if "/occupancy/transported" in rec.view_contents[n])
    assert emp != trans  # not stacked in one view
    ent = rec.entities["/occupancy/empirical"]
    img = decode_image(ent.components["DepthImage:buffer"][0],
                       ent.components["DepthImage:format"][0])
    lo, hi = np.asarray(ent.components["DepthImage:depth_range"][0], dtype=float).reshape(-1)
    occupied = img[img > 0]
    assert lo == 0.0 and hi < occupied.max()  # clipped: the parking cell saturates
    # most occupied cells get at least a fifth of the colour range instead of black
    assert np.mean(occupied >= 0.2 * hi) > 0.5
    tr = rec.entities["/occupancy/transported"]
    first = decode_image(tr.components["DepthImage:buffer"][0],
                         tr.components["DepthImage:format"][0])
    rng = np.asarray(tr.components["DepthImage:depth_range"][0], dtype=float).reshape(-1)
    assert rng[1] == pytest.approx(first.max())  # each frame on its own colour range


def test_labels_are_white_and_coinciding_points_share_one(tmp_path):
    d = NavigationProblem.from_toml(default_problem_path()).to_dict()
    problem = NavigationProblem.from_dict(d)
    peak = next(np.asarray(t.basis.center, float) for t in problem.terms
                if getattr(t.basis, "center", None) is not None)
    d["equilibrium"] = [float(v) for v in peak]  # the target on the equilibrium
    problem = NavigationProblem.from_dict(d)
    res = evaluate(problem, lambda X, t: np.clip(5.0 * (peak - X), -1, 1), n_rollouts=4,
                   horizon=1.0, control_dt=0.1, progress=False, reference_rollouts=0)
    rec = read_recording(res.save(tmp_path, figure=False)["recording"])
    labels = [str(x) for x in rec.values("/domain/labels", "Points2D:labels")[0]]
    assert "equilibrium = objective peak" in labels
    assert not any(lab == "equilibrium" for lab in labels)
    assert "start: centre of delta_0" in labels
    for ent in ("/domain/equilibrium", "/domain/objective_peaks", "/domain/center_trajectory"):
        assert "LineStrips2D:labels" not in rec.entities[ent].components
        assert "Points2D:labels" not in rec.entities[ent].components


def test_vector_field_is_opaque_and_thicker_than_the_paths(run):
    _, _, _, rec = run
    arrows = rec.entities["/domain/vector_field"].components
    color = int(np.asarray(arrows["Arrows2D:colors"][0]).reshape(-1)[0])
    assert color & 0xFF == 0xFF  # RGBA packed: alpha 255
    paths = rec.entities["/domain/rollouts/paths"].components
    assert float(np.asarray(arrows["Arrows2D:radii"][0]).reshape(-1)[0]) > float(
        np.asarray(paths["LineStrips2D:radii"][0]).reshape(-1)[0])

    def order(entity: str, kind: str) -> float:
        return float(np.asarray(rec.values(entity, f"{kind}:draw_order")[0]).reshape(-1)[0])

    # paths at the bottom, the robots over the centre's trajectory, the labels on top
    assert (order("/domain/rollouts/paths", "LineStrips2D")
            < order("/domain/center_trajectory", "LineStrips2D")
            < order("/domain/rollouts/robots", "Points2D")
            < order("/domain/labels", "Points2D"))
