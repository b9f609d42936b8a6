"""Axis-aligned boxes: the state domain X = [lo, hi] shared by every stage."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError


@dataclass(frozen=True)
class Box:
    """An axis-aligned box ``[lo_1, hi_1] x ... x [lo_n, hi_n]``.

    Parameters
    ----------
    lo, hi
        Lower and upper corners, each of shape (n,), with ``lo < hi`` componentwise.
    """

    lo: tuple[float, ...]
    hi: tuple[float, ...]

    def __post_init__(self) -> None:
        lo = tuple(float(v) for v in np.atleast_1d(self.lo))
        hi = tuple(float(v) for v in np.atleast_1d(self.hi))
        if len(lo) != len(hi) or not lo:
            raise DensnavError(f"box: lo {lo} and hi {hi} must have the same non-zero length")
        if not all(np.isfinite(lo + hi)):
            raise DensnavError(f"box: bounds must be finite, got lo={lo}, hi={hi}")
        if any(a >= b for a, b in zip(lo, hi, strict=True)):
            raise DensnavError(f"box: need lo < hi in every coordinate, got lo={lo}, hi={hi}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @classmethod
    def cube(cls, n: int, half_width: float = 1.0) -> Box:
        """The cube ``[-half_width, half_width]^n``."""
        return cls((-half_width,) * n, (half_width,) * n)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Box:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(tuple(d["lo"]), tuple(d["hi"]))
        except (KeyError, TypeError) as exc:
            raise DensnavError(f"box: expected {{'lo': [...], 'hi': [...]}}, got {d!r}") from exc

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-able form ``{"lo": [...], "hi": [...]}``."""
        return {"lo": list(self.lo), "hi": list(self.hi)}

    @property
    def n(self) -> int:
        """Dimension of the box."""
        return len(self.lo)

    @property
    def lo_array(self) -> np.ndarray:
        return np.asarray(self.lo)

    @property
    def hi_array(self) -> np.ndarray:
        return np.asarray(self.hi)

    @property
    def widths(self) -> np.ndarray:
        return self.hi_array - self.lo_array

    @property
    def volume(self) -> float:
        return float(np.prod(self.widths))

    def contains(self, X: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Boolean mask (N,) of the rows of ``X`` (N, n) inside the box (grown by ``tol``)."""
        X = np.atleast_2d(X)
        return np.all((X >= self.lo_array - tol) & (X <= self.hi_array + tol), axis=1)

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` points uniformly distributed in the box, shape (size, n)."""
        return self.lo_array + rng.random((size, self.n)) * self.widths

    def grid(self, points_per_dim: int) -> np.ndarray:
        """A tensor grid with ``points_per_dim`` points per axis, including the faces; (P^n, n)."""
        axes = [np.linspace(a, b, points_per_dim) for a, b in zip(self.lo, self.hi, strict=True)]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)

    def check_dim(self, n: int, what: str) -> None:
        """Raise a :class:`DensnavError` naming ``what`` if ``n`` differs from the box dimension."""
        if n != self.n:
            raise DensnavError(
                f"{what}: state dimension {n} does not match the box dimension {self.n}"
            )
