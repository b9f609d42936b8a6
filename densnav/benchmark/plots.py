"""The benchmark suite's figures: each method's trajectories side by side, per problem.

One panel per method that produced closed-loop trajectories, over m(x, 0) (one colour bar for
the figure) with the unsafe sets, the starts, the targets and the equilibrium (one legend).
A panel's title gives the method, its J and, in red, the unsafe sets it violates. Methods
without trajectories (failed, not applicable, open-loop values only) are listed under the
panels with their status instead of being left out.
"""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any

import numpy as np

from densnav.benchmark.runner import SuiteResult
from synthesis.baselines import targets_from_problem

#: characters of a status kept in the figure's list of methods without trajectories
STATUS_CHARS = 140


def violated_sets(row: dict[str, Any]) -> list[str]:
    """Names of the unsafe sets a method's rollouts violate: a gamma = 0 set entered, or a
    probabilistic set's occupation bound not met."""
    out = []
    for u in row.get("unsafe") or []:
        hard = float(u["gamma"]) == 0.0 and float(u.get("entry_fraction", 0.0)) > 0.0
        if hard or u.get("satisfied", True) is False:
            out.append(str(u["name"]))
    return out


def panel_title(row: dict[str, Any]) -> tuple[str, bool]:
    """(title, unsafe) of a method's panel: the method, its J, and the sets it violates."""
    J = row.get("objective_mc")
    title = row["method"] if J is None else f"{row['method']}\nJ = {J:.4g}"
    bad = violated_sets(row)
    if bad:
        title += f"\nUNSAFE: violates {', '.join(bad)}"
    return title, bool(bad)


def missing_methods(result: SuiteResult, problem_name: str) -> list[str]:
    """One line per method of ``problem_name`` without trajectories, with its status."""
    lines = []
    for row in result.rows:
        if row["problem"] != problem_name or (problem_name, row["method"]) in result.trajectories:
            continue
        status = str(row.get("status", "ok"))
        if status == "ok":
            status = "no closed-loop trajectories (open-loop values only)"
        status = " ".join(status.split())
        if len(status) > STATUS_CHARS:
            status = status[: STATUS_CHARS - 3] + "..."
        lines.append(f"{row['method']}: {status}")
    return lines


def _legend_handles() -> list[Any]:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    return [
        Line2D([], [], color="tab:blue", lw=1.2, label="closed-loop trajectories"),
        Line2D([], [], ls="", marker=".", ms=6, color="k", label="initial states"),
        Line2D([], [], ls="", marker="*", ms=10, color="gold", mec="k", label="target"),
        Line2D([], [], ls="", marker="+", ms=9, color="k", label="equilibrium"),
        Patch(color="tab:red", alpha=0.5, label="unsafe set"),
    ]


def plot_problem(result: SuiteResult, problem_name: str, path: Path) -> Path:
    """One figure: each method's trajectories side by side over m(x, 0) and the unsafe sets,
    with axis labels, a colour bar, a legend, unsafe methods marked in their titles and the
    methods without trajectories listed below (see the module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    problem = result.problems[problem_name]
    methods = [m for (p, m) in result.trajectories if p == problem_name]
    missing = missing_methods(result, problem_name)
    if not methods and not missing:
        return path
    p = problem.n_positions
    lo, hi = problem.box.lo_array, problem.box.hi_array
    g = np.linspace(0, 1, 121)
    G1, G2 = np.meshgrid(lo[0] + g * (hi[0] - lo[0]), lo[1] + g * (hi[1] - lo[1]), indexing="xy")
    Xg = np.zeros((G1.size, problem.box.n))
    Xg[:, 0], Xg[:, 1] = G1.ravel(), G2.ravel()
    M = np.asarray(problem.objective_density(Xg, 0.0), dtype=float).reshape(G1.shape)
    n = max(len(methods), 1)
    width = 3.2 * n + 1.2  # inches; 12 characters of 7 pt monospace per inch, with margins
    note = "\n".join(textwrap.fill(line, int(12 * width), subsequent_indent="  ")
                     for line in missing)
    n_lines = note.count("\n") + 2 if missing else 0
    ncol = 5 if n > 1 else 2  # legend columns that fit the figure's width
    foot_h = 0.3 * -(-5 // ncol) + 0.14 * n_lines + 0.15
    fig = plt.figure(figsize=(width, 4.0 + foot_h), layout="constrained")
    grid = fig.add_gridspec(2, n, height_ratios=[4.0, foot_h])
    axes = np.array([[fig.add_subplot(grid[0, j]) for j in range(n)]])
    foot = fig.add_subplot(grid[1, :])
    foot.set_axis_off()
    T = targets_from_problem(problem)
    eq = np.asarray(problem.equilibrium)[:p]
    im = None
    for ax, method in zip(axes[0], methods, strict=False):
        im = ax.imshow(M, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), cmap="Greens",
                       alpha=0.6)
        for region in problem.unsafe:
            ax.add_patch(Polygon(region.shape.outline(), closed=True, color="tab:red",
                                 alpha=0.5))
        X = result.trajectories[(problem_name, method)]
        for k in range(X.shape[0]):
            ax.plot(X[k, :, 0], X[k, :, 1], lw=0.7, color="tab:blue", alpha=0.7)
        ax.plot(X[:, 0, 0], X[:, 0, 1], ".", ms=3, color="k")
        ax.plot(T[:, 0], T[:, 1], "*", ms=10, color="gold", mec="k")
        ax.plot(eq[0], eq[1], "+", ms=9, color="k")
        row = next(r for r in result.rows if r["problem"] == problem_name and r["method"] == method)
        title, unsafe = panel_title(row)
        ax.set_title(title, fontsize=9, color="tab:red" if unsafe else "black")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_xlabel("x1", fontsize=8)
        ax.set_ylabel("x2", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.locator_params(nbins=5)
    if not methods:
        axes[0, 0].set_axis_off()
        axes[0, 0].text(0.5, 0.5, "no method produced trajectories", ha="center",
                        va="center", transform=axes[0, 0].transAxes)
    if im is not None:
        fig.colorbar(im, ax=axes[0].tolist(), label="objective density m(x, 0)", shrink=0.8)
        foot.legend(handles=_legend_handles(), loc="upper center", ncol=ncol, fontsize=8,
                    frameon=False)
    if missing:
        foot.text(0.0, 0.0, "without trajectories:\n" + note, fontsize=7, va="bottom",
                  ha="left", family="monospace", transform=foot.transAxes, in_layout=False)
    fig.suptitle(problem_name, fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
