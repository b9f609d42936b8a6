"""What every saved densnav feedback records beside its own arrays.

A controller artifact (the paper program's :class:`synthesis.controller.DensityController`, the
chain program's :class:`synthesis.chain.controller.ChainController`) holds its saturation bound,
its number of inputs, the problem it was synthesised for, the predicted objective, provenance and
free-form info. :class:`FeedbackRecord` sets and writes those in one place.
"""

from __future__ import annotations

import os
from typing import Any, ClassVar

import numpy as np

from densnav_data.artifact import read_artifact
from densnav_data.errors import DensnavError
from densnav_data.provenance import provenance as make_provenance
from synthesis.actuation import u_max_array


class FeedbackRecord:
    """Mixin: the metadata of a saved feedback (see the module docstring), and ``load`` of the
    subclass's artifact kind (the subclass gives ``artifact_kind`` and ``from_artifact``)."""

    artifact_kind: ClassVar[str]
    n_inputs: int
    u_max_vector: np.ndarray
    u_max: float | np.ndarray
    problem: dict[str, Any]
    objective_predicted: float | None
    provenance: dict[str, Any]
    info: dict[str, Any]

    def _set_record(self, where: str, n_inputs: int, u_max: Any, problem: dict[str, Any] | None,
                    objective_predicted: float | None, provenance: dict[str, Any] | None,
                    info: dict[str, Any] | None) -> None:
        """Validate and store the metadata (``where`` names the controller in errors)."""
        self.n_inputs = int(n_inputs)
        self.u_max_vector = u_max_array(u_max, self.n_inputs, where)
        um = self.u_max_vector
        self.u_max = float(um[0]) if np.all(um == um[0]) else um
        self.problem = dict(problem or {})
        self.objective_predicted = (None if objective_predicted is None
                                    else float(objective_predicted))
        self.provenance = dict(provenance or {})
        self.info = dict(info or {})

    def _states(self, X: Any, where: str) -> tuple[np.ndarray, bool]:
        """X as (N, n) rows of finite states, and whether one state (n,) was given."""
        X = np.asarray(X, dtype=float)
        single = X.ndim == 1
        X = np.atleast_2d(X)
        n = self.n_dims  # type: ignore[attr-defined]
        if X.ndim != 2 or X.shape[1] != n:
            raise DensnavError(f"{where}: states of shape {X.shape}, expected (N, {n})")
        if not np.all(np.isfinite(X)):
            raise DensnavError(f"{where}: state holds NaN or Inf")
        return X, single

    def _record_header(self) -> dict[str, Any]:
        """The metadata as artifact header fields."""
        return {
            "u_max": self.u_max_vector.tolist(),
            "n_inputs": self.n_inputs,
            "problem": self.problem,
            "objective_predicted": self.objective_predicted,
            "provenance": self.provenance or make_provenance(),
            "info": self.info,
        }

    @classmethod
    def load(cls, path: str | os.PathLike) -> Any:
        """Read a controller artifact of this class's kind (written by its ``save``)."""
        return cls.from_artifact(read_artifact(path, cls.artifact_kind))  # type: ignore[attr-defined]
