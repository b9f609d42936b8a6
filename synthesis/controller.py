"""The recovered feedback u(x) = rho_bar(x) / max(rho(x), floor), saturated at u_max.

Positivity of rho holds only at the grid points of the program (between them a polynomial or
RBF density can dip slightly below zero), hence the floor. The controller is a self-describing
artifact (kind ``"controller"``): dictionary description, coefficients, floor, u_max, the
problem, provenance and the predicted objective.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from densnav_data.artifact import Artifact, write_artifact
from densnav_data.errors import DensnavError
from estimation.dictionaries import Dictionary, dictionary_from_dict
from synthesis.actuation import saturate
from synthesis.feedback import FeedbackRecord


class DensityController(FeedbackRecord):
    """Feedback ``u(x) = sat(rho_bar(x) / max(rho(x), floor))``; a densnav policy.

    Parameters
    ----------
    dictionary
        The dictionary Psi the coefficients refer to.
    rho
        (D,) coefficients of rho.
    rho_bar
        (m, D) coefficients of rho_bar_j = u_j rho.
    floor
        Absolute floor on rho (> 0).
    u_max
        Scalar or (m,) saturation bound (componentwise).
    problem
        The problem as a dict (``NavigationProblem.to_dict()``).
    objective_predicted
        The program's optimum.
    provenance, info
        Free-form metadata recorded in the artifact.
    """

    artifact_kind = "controller"

    def __init__(
        self,
        dictionary: Dictionary,
        rho: np.ndarray,
        rho_bar: np.ndarray,
        floor: float,
        u_max: float | np.ndarray,
        problem: dict[str, Any] | None = None,
        objective_predicted: float | None = None,
        provenance: dict[str, Any] | None = None,
        info: dict[str, Any] | None = None,
    ) -> None:
        self.dictionary = dictionary
        self.rho = np.asarray(rho, dtype=float).reshape(-1)
        self.rho_bar = np.atleast_2d(np.asarray(rho_bar, dtype=float))
        D = dictionary.n_features
        if self.rho.shape != (D,) or self.rho_bar.shape[1] != D:
            raise DensnavError(f"controller: coefficients {self.rho.shape}/{self.rho_bar.shape} do "
                               f"not fit dictionary {dictionary.spec} with {D} functions")
        if not (np.all(np.isfinite(self.rho)) and np.all(np.isfinite(self.rho_bar))):
            raise DensnavError("controller: coefficients hold NaN or Inf")
        if not floor > 0:
            raise DensnavError(f"controller: floor must be > 0, got {floor}")
        self.floor = float(floor)
        self._set_record("controller", self.rho_bar.shape[0], u_max, problem,
                         objective_predicted, provenance, info)
        self._coef = np.vstack([self.rho[None, :], self.rho_bar]).T  # (D, 1 + m)

    @property
    def n_dims(self) -> int:
        return self.dictionary.n_dims

    def densities(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rho (N,), rho_bar (N, m)) at the rows of X."""
        V = self.dictionary.eval(np.asarray(X, dtype=float)) @ self._coef
        return V[:, 0], V[:, 1:]

    def __call__(self, X: np.ndarray, t: float | None = None) -> np.ndarray:
        """u at the rows of X (N, n) -> (N, m); ``t`` is ignored (time-invariant feedback)."""
        X, single = self._states(X, "controller")
        rho, bar = self.densities(X)
        U = bar / np.maximum(rho, self.floor)[:, None]
        U = saturate(U, self.u_max_vector)
        return U[0] if single else U

    # ------------------------------------------------------------------ artifact
    def save(self, path: str | os.PathLike, overwrite: bool = True) -> Path:
        """Write the controller artifact (kind ``"controller"``)."""
        header = {
            "dictionary": self.dictionary.to_dict(),
            "dictionary_spec": self.dictionary.spec,
            "floor": self.floor,
        } | self._record_header()
        return write_artifact(path, "controller", header,
                              {"rho": self.rho, "rho_bar": self.rho_bar}, overwrite=overwrite)


    @classmethod
    def from_artifact(cls, art: Artifact) -> DensityController:
        """The controller held by an artifact of kind ``"controller"``."""
        h = art.header
        try:
            dictionary = dictionary_from_dict(h["dictionary"])
            return cls(dictionary, art.array("rho"), art.array("rho_bar"), h["floor"], h["u_max"],
                       h.get("problem"), h.get("objective_predicted"), h.get("provenance"),
                       h.get("info"))
        except KeyError as exc:
            raise DensnavError(f"{art.path}: controller header is missing {exc}") from exc

    def __repr__(self) -> str:
        return (f"DensityController({self.dictionary.spec}, m={self.n_inputs}, u_max={self.u_max}, "
                f"floor={self.floor:.3g}, J_pred={self.objective_predicted})")
