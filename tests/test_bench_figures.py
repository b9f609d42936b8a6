"""The benchmark suite's figures: labels, colour bar, legend, unsafe methods, failed methods."""

from __future__ import annotations

import matplotlib
import numpy as np
import pytest
from matplotlib.figure import Figure

from densnav.benchmark.plots import missing_methods, panel_title, plot_problem, violated_sets
from densnav.benchmark.registry import SuiteSettings
from densnav.benchmark.runner import SuiteResult, load_problem

matplotlib.use("Agg")


def _unsafe(problem, entered: float, satisfied: bool) -> list[dict]:
    return [{"name": u.name, "gamma": float(u.gamma), "entry_fraction": entered,
             "satisfied": satisfied} for u in problem.unsafe]


@pytest.fixture(scope="module")
def suite():
    problem = load_problem("disk-hard")
    X0 = problem.initial.sample(np.random.default_rng(0), 6)
    s = np.linspace(0, 1, 20)[None, :, None]
    X = X0[:, None, :] * (1 - s) + np.asarray(problem.equilibrium)[None, None, :] * s
    failed = ("failed: synthesis of 'disk-hard' with legendre:8 / highs: status infeasible; "
              "the constraint responsible was not searched for")
    rows = [
        {"problem": problem.name, "method": "chain", "status": "ok", "objective_mc": 12.3,
         "unsafe": _unsafe(problem, 0.0, True)},
        {"problem": problem.name, "method": "proportional", "status": "ok",
         "objective_mc": 14.1, "unsafe": _unsafe(problem, 0.2, False)},
        {"problem": problem.name, "method": "paper-model", "status": failed},
        {"problem": problem.name, "method": "reference", "status": "ok", "objective_mc": 11.0},
    ]
    trajs = {(problem.name, "chain"): X, (problem.name, "proportional"): X}
    return SuiteResult(rows, trajs, {problem.name: problem}, SuiteSettings()), problem


def test_unsafe_methods_are_marked_in_their_titles(suite):
    result, problem = suite
    safe, unsafe = result.rows[0], result.rows[1]
    assert violated_sets(safe) == [] and violated_sets(unsafe) == [problem.unsafe[0].name]
    title, bad = panel_title(unsafe)
    assert bad and "UNSAFE" in title and problem.unsafe[0].name in title
    assert panel_title(safe) == ("chain\nJ = 12.3", False)


def test_methods_without_trajectories_are_listed(suite):
    result, problem = suite
    lines = missing_methods(result, problem.name)
    assert lines[0].startswith("paper-model: failed: synthesis") and "infeasible" in lines[0]
    assert lines[1].startswith("reference: no closed-loop trajectories")


def test_figure_has_labels_colour_bar_legend_and_the_list(suite, tmp_path, monkeypatch):
    result, problem = suite
    drawn = []
    save = Figure.savefig
    monkeypatch.setattr(Figure, "savefig", lambda fig, *a, **k: (drawn.append(fig),
                                                               save(fig, *a, **k)))
    path = plot_problem(result, problem.name, tmp_path / "f.png")
    assert path.stat().st_size > 10_000
    fig = drawn[0]
    panels = [ax for ax in fig.axes if ax.get_title()]
    assert [ax.get_title().split("\n")[0] for ax in panels] == ["chain", "proportional"]
    assert all(ax.get_xlabel() == "x1" and ax.get_ylabel() == "x2" for ax in panels)
    red = [ax for ax in panels if "UNSAFE" in ax.get_title()]
    assert len(red) == 1 and red[0].title.get_color() == "tab:red"
    assert any("m(x, 0)" in ax.get_ylabel() for ax in fig.axes if ax not in panels)  # colour bar
    legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    entries = {t.get_text() for leg in legends for t in leg.get_texts()}
    assert {"closed-loop trajectories", "target", "equilibrium", "unsafe set"} <= entries
    texts = " ".join(t.get_text() for ax in fig.axes for t in ax.texts)
    assert "paper-model: failed" in texts and "reference:" in texts
