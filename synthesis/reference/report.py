"""Reporting a relaxed program's optimum beside what its feedback achieves."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass
class RelaxationBounds:
    """Bracket of the best single-feedback objective when the program is a relaxation.

    Attributes
    ----------
    upper : the program's optimum (several densities each with their own rho_bar: an upper
        bound on what one feedback achieves when ``relaxed``; a prediction otherwise).
    lower : the achieved (Monte-Carlo) objective of the recovered feedback, a lower bound on
        the best single feedback (up to its standard error ``lower_stderr``).
    relaxed : whether the program relaxes one shared u (K > 1, or several densities).
    gap : ``(upper - lower) / |upper|``.
    """

    upper: float
    lower: float
    lower_stderr: float
    relaxed: bool
    gap: float

    def to_dict(self) -> dict[str, Any]:
        return {"upper": self.upper, "lower": self.lower, "lower_stderr": self.lower_stderr,
                "relaxed": self.relaxed, "gap": self.gap}


def relaxation_bounds(result: Any, achieved: float, achieved_stderr: float = 0.0
                      ) -> RelaxationBounds:
    """Report the relaxation optimum (upper) beside the achieved objective (lower).

    Parameters
    ----------
    result
        A ``SynthesisResult`` (uses ``objective_predicted`` and ``program.relaxation``; a
        result without a program counts as relaxed when it has several controller densities).
    achieved, achieved_stderr
        Monte-Carlo objective of its controller and its standard error.
    """
    upper = float(result.objective_predicted)
    prog = getattr(result, "program", None)
    relaxed = bool(getattr(prog, "relaxation", False)) or (
        prog is not None and sum(b.role in ("objective", "chain")
                                 for b in getattr(prog, "densities", [])) > 1)
    gap = (upper - float(achieved)) / max(abs(upper), 1e-300)
    return RelaxationBounds(upper, float(achieved), float(achieved_stderr), relaxed, float(gap))
