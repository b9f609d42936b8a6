"""Noisy logs: sensor noise on the recorded x and xdot, and input (actuator) noise.

* Sensor noise is added to the rows written to the dataset, not to the simulation: the logged
  ``x`` and ``xdot`` are the true ones plus independent Gaussian noise of standard deviation
  ``x_std`` / ``xdot_std`` per column (state units).
* Input noise is what the actuators do wrong: the robot receives ``clip(u + e, ctrlrange)`` with
  ``e`` Gaussian (``u_std`` per input), held over the control period like u; the log records the
  commanded u.

Each episode draws its noise from its own streams, ``SeedSequence(seed, spawn_key=(k, 1))``
(sensor) and ``(k, 2)`` (input), independent of the episode's excitation stream ``(k,)``: the
same seed gives the same bits, and the trajectories of a dataset with sensor noise are those of
the noiseless dataset of the same seed (the noise is exactly the difference).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from densnav_data.errors import DensnavError

SENSOR_STREAM = 1
INPUT_STREAM = 2


def _stds(values, width: int, what: str) -> tuple[float, ...] | None:
    if values is None:
        return None
    v = np.atleast_1d(np.asarray(values, dtype=float))
    if v.size == 1:
        v = np.repeat(v, width)
    if v.shape != (width,) or not np.all(np.isfinite(v)) or np.any(v < 0):
        raise DensnavError(
            f"noise: {what} must be one number or {width} finite numbers >= 0, got "
            f"{np.asarray(values).tolist()}"
        )
    return tuple(float(s) for s in v) if np.any(v > 0) else None


def noise_rng(seed: int, episode: int, stream: int) -> np.random.Generator:
    """The noise generator of ``episode`` for ``stream`` (1 sensor, 2 input)."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(episode),
                                                                              int(stream))))


@dataclass(frozen=True)
class NoiseModel:
    """Sensor and input noise of a collection (standard deviations per column; None = none).

    Use :meth:`build` to validate widths; :attr:`active` is False for a noiseless model.
    """

    x_std: tuple[float, ...] | None = None
    xdot_std: tuple[float, ...] | None = None
    u_std: tuple[float, ...] | None = None

    @classmethod
    def build(cls, n: int, m: int, x_std=None, xdot_std=None, u_std=None) -> NoiseModel:
        """Validated model for n states and m inputs (a scalar applies to every column)."""
        return cls(_stds(x_std, n, "x_std"), _stds(xdot_std, n, "xdot_std"),
                   _stds(u_std, m, "u_std"))

    @property
    def active(self) -> bool:
        return any(s is not None for s in (self.x_std, self.xdot_std, self.u_std))

    def to_dict(self) -> dict:
        return {
            "x_std": None if self.x_std is None else list(self.x_std),
            "xdot_std": None if self.xdot_std is None else list(self.xdot_std),
            "u_std": None if self.u_std is None else list(self.u_std),
            "sensor": "additive Gaussian on the logged x and xdot (the simulation is noiseless)",
            "input": "the robot receives clip(u + e, ctrlrange), e Gaussian held over the "
            "period; the log holds the commanded u",
            "streams": "episode k: SeedSequence(seed, spawn_key=(k, 1)) sensor, (k, 2) input",
        }

    def applied_inputs(
        self, U: np.ndarray, seed: int, first: int, lo: np.ndarray, hi: np.ndarray
    ) -> np.ndarray:
        """Inputs the robot receives for commanded ``U (count, steps, m)`` of episodes
        ``first ..``: ``U`` itself without input noise."""
        if self.u_std is None:
            return U
        out = np.empty_like(U)
        std = np.asarray(self.u_std)
        for i in range(U.shape[0]):
            e = noise_rng(seed, first + i, INPUT_STREAM).standard_normal(U.shape[1:]) * std
            out[i] = np.clip(U[i] + e, lo, hi)
        return out

    def sensor(
        self, X: np.ndarray, Xdot: np.ndarray, seed: int, episode: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Logged ``(x, xdot)`` of one episode from its true rows (T, n); x noise drawn first."""
        if self.x_std is None and self.xdot_std is None:
            return X, Xdot
        rng = noise_rng(seed, episode, SENSOR_STREAM)
        ex = rng.standard_normal(X.shape)
        ed = rng.standard_normal(Xdot.shape)
        if self.x_std is not None:
            X = X + ex * np.asarray(self.x_std)
        if self.xdot_std is not None:
            Xdot = Xdot + ed * np.asarray(self.xdot_std)
        return X, Xdot


def parse_std(text: str | None, widths: np.ndarray | None, what: str) -> list[float] | None:
    """Standard deviations from a CLI value: ``S`` or ``S1,S2,..`` (absolute), or ``P%`` (of
    ``widths``, e.g. 1% of the domain width per column; only where ``widths`` is given)."""
    if text is None:
        return None
    text = text.strip()
    percent = text.endswith("%")
    if percent and widths is None:
        raise DensnavError(f"{what} {text!r}: give absolute numbers (no % form)")
    try:
        if percent:
            return (float(text[:-1]) / 100.0 * np.asarray(widths, dtype=float)).tolist()
        return [float(v) for v in text.split(",")]
    except ValueError as exc:
        raise DensnavError(
            f"{what}: expected S, S1,S2,.. or P% (of the width), got {text!r}"
        ) from exc
