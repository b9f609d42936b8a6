"""The Fig. 1 PNG: written, not blank, and showing the colormap, field and trajectory."""

from __future__ import annotations

import numpy as np
import pytest

from densnav.evaluation import evaluate
from densnav.figures import closed_loop_figure
from densnav.paths import default_problem_path
from densnav_data.errors import DensnavError
from synthesis.problem import NavigationProblem


def test_figure_png_exists_and_is_not_blank(tmp_path):
    import matplotlib.image as mpimg

    d = NavigationProblem.from_toml(default_problem_path()).to_dict()
    d["unsafe"] = [{"kind": "box", "lo": [-0.2, -0.2], "hi": [0.0, 0.1], "gamma": 0.1}]
    problem = NavigationProblem.from_dict(d)
    c = np.array([0.5, -0.5])
    res = evaluate(problem, lambda X, t: np.clip(5 * (c - X), -1, 1), n_rollouts=8, horizon=3.0,
                   control_dt=0.1, progress=False, reference_rollouts=0)
    path = closed_loop_figure(res, tmp_path / "fig.png", pixels=60, arrows=9, n_rollouts=4)
    assert path.is_file() and path.stat().st_size > 10_000
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 300
    rgb = img[..., :3].reshape(-1, 3)
    assert rgb.std(axis=0).max() > 0.1  # not a flat image
    assert len(np.unique((rgb * 255).astype(np.uint8), axis=0)) > 200  # colormap gradient
    # the orange trajectory from the centre of delta_0 is drawn
    orange = (rgb[:, 0] > 0.9) & (np.abs(rgb[:, 1] - 0.65) < 0.1) & (rgb[:, 2] < 0.15)
    assert orange.sum() > 50


def test_figure_refuses_non_planar_problem(tmp_path):
    class Fake:
        problem = type("P", (), {"box": type("B", (), {"n": 1})()})()
        policy = None

    with pytest.raises(DensnavError, match="dimension >= 2"):
        closed_loop_figure(Fake(), tmp_path / "x.png")
