"""The benchmark suite's settings, method registry and the outcome a method returns.

Methods live in :data:`METHODS` (extend with :func:`register_method`); each builder turns a
problem into a :class:`MethodOutcome` (a policy ``U = policy(X, t)``, or per-rollout objectives
for the open-loop reference bound, plus solve time and status). The built-in methods are in
:mod:`densnav.benchmark.methods`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from densnav.paths import repo_root

SUITE_DIR = repo_root() / "synthesis" / "problems" / "suite"
DEFAULT_DATASET = repo_root() / "datasets" / "velocity-robot.zarr"
DEFAULT_METHODS = (
    "densnav",
    "densnav-model",
    "densnav-fine",
    "paper",
    "paper-absorbing",
    "proportional",
    "potential-field",
    "density-feedback",
    "proportional-barrier",
    "reference",
)
# methods restricted by default to the problems where they are fast, unless
# method_options[m]["all_problems"] is True (`densnav bench --all-problems`); measured:
# paper-absorbing takes 37 s to an infeasible program on disk-hard (skips unsafe sets),
# paper-concentrated > 90 s on two-targets (skips K > 1 weights; 9-19 s elsewhere)
RESTRICTED_BY_DEFAULT = ("paper-absorbing", "paper-concentrated")
# columns of the table whose values are wall-clock times (excluded from reproducibility checks)
TIMING_KEYS = ("solve_seconds", "eval_seconds")


@dataclass
class SuiteSettings:
    """Settings of one suite run (all recorded in the output's provenance).

    Parameters
    ----------
    n_rollouts
        Initial states drawn from delta_0 per problem (shared by every method).
    n_reference
        How many of them the reference bound is computed for (the first ``n_reference``; it is
        the expensive method). None: all.
    seed
        Seed of the initial-state draw; same seed, same table.
    horizon, control_dt
        Closed-loop horizon (s) and control period (s).
    backend
        ``"mujoco"`` or ``"rk4"``.
    dataset
        Trajectory dataset for the data-driven methods (``densnav``, ``paper``...).
    dictionary
        The paper program's dictionary spec; None: the problem's ``[synthesis]`` default.
    cells
        The chain program's cells per axis; None: the problem's ``[synthesis] cells``, else
        the default for its dimension (``densnav-fine`` doubles it).
    n_figure
        Trajectories drawn per method in the figures.
    """

    n_rollouts: int = 100
    n_reference: int | None = 10
    seed: int = 0
    horizon: float = 500.0
    control_dt: float = 0.1
    backend: str = "mujoco"
    dataset: str = str(DEFAULT_DATASET)
    dictionary: str | None = None
    cells: int | None = None
    n_figure: int = 25
    quiet: bool = False
    method_options: dict[str, dict[str, Any]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class MethodOutcome:
    """What a method builder returns.

    ``policy`` for closed-loop methods; ``per_rollout`` (R_ref,) objectives for open-loop
    bounds; ``status`` "ok" or a one-line reason the method does not apply / failed."""

    policy: Callable[[np.ndarray, float], np.ndarray] | None = None
    per_rollout: np.ndarray | None = None
    solve_seconds: float = 0.0
    objective_predicted: float | None = None
    status: str = "ok"
    info: dict[str, Any] = field(default_factory=dict)


class BenchContext:
    """Shared state of one suite run: settings and caches (e.g. fitted operator models)."""

    def __init__(self, settings: SuiteSettings) -> None:
        self.settings = settings
        self.cache: dict[str, Any] = {}

    def options(self, method: str) -> dict[str, Any]:
        return dict(self.settings.method_options.get(method, {}))


MethodBuilder = Callable[[Any, np.ndarray, BenchContext], MethodOutcome]
METHODS: dict[str, MethodBuilder] = {}


def register_method(name: str) -> Callable[[MethodBuilder], MethodBuilder]:
    """Decorator adding ``builder(problem, X0, context) -> MethodOutcome`` as method ``name``."""

    def deco(fn: MethodBuilder) -> MethodBuilder:
        METHODS[name] = fn
        return fn

    return deco
