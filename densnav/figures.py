"""The paper's Fig. 1 for any evaluation: closed-loop vector field, the trajectory from the centre
of delta_0, m(x, 0) as a colormap, unsafe sets and the target (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from densnav.display import plane_lift
from densnav_data.errors import DensnavError


def closed_loop_figure(
    result,
    path: str | Path,
    *,
    pixels: int = 200,
    arrows: int = 21,
    n_rollouts: int = 0,
    dpi: int = 120,
) -> Path:
    """Write a Fig. 1-style PNG of an :class:`~densnav.evaluation.EvaluationResult`.

    Parameters
    ----------
    result
        The evaluation (uses ``problem``, ``policy``, ``center_rollout``, ``rollouts``).
    path
        Destination PNG.
    pixels
        Resolution of the m(x, 0) colormap per axis.
    arrows
        Vector-field arrows per axis.
    n_rollouts
        Extra Monte-Carlo rollouts drawn faintly (0: only the trajectory from the centre).
    dpi
        Resolution of the PNG.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    problem, policy = result.problem, result.policy
    box = problem.box
    if box.n < 2:
        raise DensnavError(f"figure: needs a domain of dimension >= 2, the problem has n = {box.n}")
    lift = plane_lift(problem)  # n > 2: the (x1, x2) plane, other coordinates at the equilibrium
    lo, hi = box.lo_array[:2], box.hi_array[:2]
    x1 = np.linspace(lo[0], hi[0], pixels)
    x2 = np.linspace(lo[1], hi[1], pixels)
    G1, G2 = np.meshgrid(x1, x2, indexing="xy")
    grid = lift(np.stack([G1.ravel(), G2.ravel()], 1))
    m0 = problem.objective_density(grid, 0.0).reshape(pixels, pixels)

    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    im = ax.imshow(m0, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), cmap="viridis",
                   aspect="equal")
    fig.colorbar(im, ax=ax, label="m(x, 0)")
    a1 = np.linspace(lo[0], hi[0], arrows)
    a2 = np.linspace(lo[1], hi[1], arrows)
    A1, A2 = np.meshgrid(a1, a2, indexing="xy")
    Xa = lift(np.stack([A1.ravel(), A2.ravel()], 1))
    U = np.asarray(policy(Xa, 0.0), dtype=float)[:, :2]
    scale = None if np.max(np.abs(U)) > 0 else 1.0  # an all-zero field would break autoscale
    ax.quiver(A1, A2, U[:, 0].reshape(A1.shape), U[:, 1].reshape(A1.shape), color="white",
              alpha=0.75, angles="xy", width=0.003, scale=scale)
    for region in problem.unsafe:
        ax.add_patch(Polygon(region.shape.outline(), closed=True, fill=False, edgecolor="red",
                             linewidth=2.0))
        ax.plot([], [], color="red", label=f"unsafe {region.name}")
    X = result.rollouts.X
    for k in range(min(n_rollouts, X.shape[0])):
        ax.plot(X[k, :, 0], X[k, :, 1], color="white", alpha=0.25, linewidth=0.6)
    if result.center_rollout is not None:
        c = result.center_rollout
        ax.plot(c[:, 0], c[:, 1], color="orange", linewidth=2.2,
                label="trajectory from the centre of delta_0")
        ax.plot(c[0, 0], c[0, 1], "o", color="orange")
    eq = np.asarray(problem.equilibrium)
    ax.plot(eq[0], eq[1], "*", color="white", markersize=14, markeredgecolor="black",
            label="equilibrium")
    for term in problem.terms:
        center = getattr(term.basis, "center", None)
        if center is not None:
            ax.plot(center[0], center[1], "x", color="yellow", markersize=10, mew=2)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_xlabel("x1")
    ax.set_ylabel("x2")
    mc = result.metrics.get("objective_mc")
    pred = result.metrics.get("objective_predicted")
    title = f"{problem.name}: J_MC = {mc:.4g}" if mc is not None else problem.name
    if pred is not None:
        title += f", predicted {pred:.4g}"
    ax.set_title(title, fontsize=10)
    ax.legend(loc="lower left", fontsize=7, framealpha=0.6)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
