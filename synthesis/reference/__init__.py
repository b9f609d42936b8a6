"""The open-loop reference bound: the best trajectory per initial state (``docs/reference.md``).

:func:`reference_objective` is the entry (:mod:`synthesis.reference.bound`): the closed form
for the single integrator with a radial objective (:mod:`synthesis.reference.closed_form`),
the direct transcription otherwise (:mod:`synthesis.reference.transcription`, started from the
trajectories of :mod:`synthesis.reference.starts`), for dynamics other than ``x' = u`` in the
closed loop's accounting, inputs held per control period (:mod:`synthesis.reference.held`);
:func:`relaxation_bounds` reports a relaxed program's optimum beside what its feedback achieves
(:mod:`synthesis.reference.report`).
"""

from synthesis.reference.bound import (
    ReferenceResult,
    closed_form_center,
    needs_transcription,
    reference_objective,
)
from synthesis.reference.closed_form import closed_form_single_integrator
from synthesis.reference.report import RelaxationBounds, relaxation_bounds

__all__ = ["ReferenceResult", "RelaxationBounds", "closed_form_center",
           "closed_form_single_integrator", "needs_transcription", "reference_objective",
           "relaxation_bounds"]
