"""The comparisons in a fit report: an estimate against the analytic model of the dataset's
robot, a positions-only estimate against the fit on the logged velocities, and the coverage of
the box by the samples.

Each function returns a JSON-able dict (or None when the comparison does not apply), so the
``densnav fit`` command only calls them and prints. The analytic model is the one of the robot's
kind (:func:`synthesis.actuation.analytic_for_robot`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from densnav_data.dataset import TrajectoryDataset
from densnav_data.geometry import Box
from estimation.diagnostics import CoverageCounter, field_error, generator_error, servo_lag_bias
from estimation.dictionaries import Dictionary
from estimation.edmd import GeneratorEDMD
from estimation.episodes import dataset_chunks, episode_mask
from estimation.operators import VectorFieldOperators
from synthesis.actuation import analytic_for_robot, kind_of_description

__all__ = ["analytic_errors", "positions_vs_xdot", "sample_coverage"]


def analytic_errors(
    generators: np.ndarray, fields, dictionary: Dictionary, robot: dict | None, dt: float
) -> dict[str, Any] | None:
    """Errors of an estimate against the analytic model of ``robot`` (a dataset's ``robot``
    attribute; :func:`~synthesis.actuation.analytic_for_robot`): the projected generators
    (``generator_error``), the vector fields (``field_error``, RMS over the box relative to the
    RMS of the true field) and, for a velocity robot (a velocity servo, not in a current), the
    bias its lag predicts at the sampling interval ``dt``. None when the robot has no analytic
    model or its dimensions differ from the estimate's."""
    ops = analytic_for_robot(robot)
    if ops is None or ops.n_dims != dictionary.n_dims or ops.n_inputs + 1 != len(generators):
        return None
    out = {
        "reference": ops.name,
        "generator_error": generator_error(generators, dictionary, ops),
        "field_error": field_error(fields, ops, dictionary.box),
    }
    if (kind_of_description(robot).single_integrator and robot.get("time_constant")
            and robot.get("timestep")):
        out["expected_lag_bias"] = servo_lag_bias(robot["time_constant"], robot["timestep"], dt)
    return out


def positions_vs_xdot(
    estimator: GeneratorEDMD, dataset: TrajectoryDataset, episodes: np.ndarray | None = None
) -> dict[str, Any] | None:
    """A positions-only estimate against the fit of the same dictionary, ridge and episodes on
    the logged xdot (MuJoCo qvel, qacc): the field error of one against the other (RMS over the
    box relative to the RMS of the xdot fit's fields) and the generators' relative Frobenius
    difference. None unless the estimator used ``derivatives="positions"`` on a dataset that
    logs the full state (q, v) and its xdot."""
    d = getattr(estimator, "dictionary_", None)
    if (estimator.derivatives != "positions" or d is None or not dataset.has_xdot
            or dataset.n_state != d.n_dims):
        return None
    ref = GeneratorEDMD(d, ridge=estimator.ridge, fit_drift=estimator.fit_drift,
                        method=estimator.method).fit_dataset(dataset, episodes)
    ops = VectorFieldOperators(ref.predict_fields, d.n_dims, dataset.n_inputs, name="xdot fit")
    diff = np.linalg.norm(estimator.generators_ - ref.generators_, axis=(1, 2))
    norm = np.linalg.norm(ref.generators_, axis=(1, 2))
    return {
        "reference": "the same fit on the logged xdot",
        "field_error": field_error(estimator.predict_fields, ops, d.box),
        "generator_relative_difference": (diff / np.where(norm > 0, norm, 1.0)).tolist(),
        "samples_positions": int(estimator.n_samples_), "samples_xdot": int(ref.n_samples_),
    }


def sample_coverage(
    dataset: TrajectoryDataset, box: Box, episodes: np.ndarray | None = None, bins: int = 6
) -> dict[str, Any]:
    """Coverage of ``box`` by the dataset's states (:func:`~estimation.diagnostics.coverage`,
    chunk by chunk); for a positions-only dataset on a (q, v) box, of the position axes."""
    keep = episode_mask(episodes, dataset.n_episodes)
    if dataset.n_state != box.n:
        box = Box(box.lo[: dataset.n_state], box.hi[: dataset.n_state])
    counter = CoverageCounter(box, bins)
    for x, *_ in dataset_chunks(dataset, 1 << 16, keep):
        counter.add(x)
    return counter.summary()
