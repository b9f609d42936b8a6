"""The benchmark suite's figures: each method's trajectories side by side, per problem."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from densnav.benchmark.runner import SuiteResult
from synthesis.baselines import targets_from_problem


def plot_problem(result: SuiteResult, problem_name: str, path: Path) -> Path:
    """One figure: each method's trajectories side by side over m(x, 0) and the unsafe sets."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    problem = result.problems[problem_name]
    methods = [m for (p, m) in result.trajectories if p == problem_name]
    if not methods:
        return path
    p = problem.n_positions
    lo, hi = problem.box.lo_array, problem.box.hi_array
    g = np.linspace(0, 1, 121)
    G1, G2 = np.meshgrid(lo[0] + g * (hi[0] - lo[0]), lo[1] + g * (hi[1] - lo[1]), indexing="xy")
    Xg = np.zeros((G1.size, problem.box.n))
    Xg[:, 0], Xg[:, 1] = G1.ravel(), G2.ravel()
    M = np.asarray(problem.objective_density(Xg, 0.0), dtype=float).reshape(G1.shape)
    fig, axes = plt.subplots(1, len(methods), figsize=(3.2 * len(methods), 3.4), squeeze=False)
    for ax, method in zip(axes[0], methods, strict=True):
        ax.imshow(M, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), cmap="Greens",
                  alpha=0.6)
        for region in problem.unsafe:
            ax.add_patch(Polygon(region.shape.outline(), closed=True, color="tab:red",
                                 alpha=0.5))
        X = result.trajectories[(problem_name, method)]
        for k in range(X.shape[0]):
            ax.plot(X[k, :, 0], X[k, :, 1], lw=0.7, color="tab:blue", alpha=0.7)
        ax.plot(X[:, 0, 0], X[:, 0, 1], ".", ms=3, color="k")
        T = targets_from_problem(problem)
        ax.plot(T[:, 0], T[:, 1], "*", ms=10, color="gold", mec="k")
        eq = np.asarray(problem.equilibrium)[:p]
        ax.plot(eq[0], eq[1], "+", ms=9, color="k")
        row = next(r for r in result.rows if r["problem"] == problem_name and r["method"] == method)
        J = row.get("objective_mc")
        ax.set_title(f"{method}\nJ = {J:.2f}" if J is not None else method, fontsize=9)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    fig.suptitle(problem_name, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
