"""Excitation signals (one input per control period) and initial states for data collection.

Every function takes the episode's own ``numpy.random.Generator``, so an episode's data depends
only on its RNG stream (see :func:`episode_rngs`), never on batching or thread count.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
from scipy.signal import lfilter

from densnav_data.errors import DensnavError, check_int
from densnav_data.geometry import Box

EXCITATIONS = ("uniform", "ou", "zero")


def episode_rngs(seed: int, n_episodes: int, start: int = 0) -> list[np.random.Generator]:
    """Independent generators for episodes ``start .. start + n_episodes - 1`` of run ``seed``.

    Episode ``k`` uses ``SeedSequence(seed, spawn_key=(k,))``, the ``k``-th child of
    ``SeedSequence(seed).spawn(...)``: the same stream whatever the batch or thread count.
    """
    check_int("seed", seed)
    return [
        np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(k,)))
        for k in range(start, start + n_episodes)
    ]


@dataclass(frozen=True)
class Excitation:
    """An open-loop excitation, one input vector per control period.

    Parameters
    ----------
    kind
        ``"uniform"``: i.i.d. uniform in ``[lo, hi]`` per period; ``"ou"``: Ornstein-Uhlenbeck
        (exact discretisation, correlation time ``tau``, stationary std ``std`` times the half
        range, centred in the range, clipped to it, started from its stationary law);
        ``"zero"``: zero input (clipped into the range).
    lo, hi
        Range of the input (usually the actuator ctrlrange), each (m,).
    tau
        OU correlation time (s).
    std
        OU stationary standard deviation as a fraction of the half range.
    """

    kind: str
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    tau: float = 0.5
    std: float = 0.5

    def __post_init__(self) -> None:
        if self.kind not in EXCITATIONS:
            raise DensnavError(
                f"excitation: kind must be one of {', '.join(EXCITATIONS)}, got {self.kind!r}"
            )
        lo = tuple(float(v) for v in np.atleast_1d(self.lo))
        hi = tuple(float(v) for v in np.atleast_1d(self.hi))
        if len(lo) != len(hi) or not np.all(np.isfinite(lo + hi)) or np.any(np.less(hi, lo)):
            raise DensnavError(f"excitation: need finite lo <= hi, got lo={lo}, hi={hi}")
        if not (self.tau > 0 and np.isfinite(self.tau)):
            raise DensnavError(f"excitation: OU tau must be > 0, got {self.tau}")
        if not (self.std >= 0 and np.isfinite(self.std)):
            raise DensnavError(f"excitation: OU std must be >= 0, got {self.std}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def m(self) -> int:
        return len(self.lo)

    def to_dict(self) -> dict:
        return asdict(self) | {"lo": list(self.lo), "hi": list(self.hi)}

    def sample(self, rng: np.random.Generator, n_steps: int, dt: float) -> np.ndarray:
        """Inputs ``(n_steps, m)`` for one episode with control period ``dt``."""
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        if self.kind == "uniform":
            return lo + rng.random((n_steps, self.m)) * (hi - lo)
        if self.kind == "zero":
            return np.tile(np.clip(0.0, lo, hi), (n_steps, 1))
        mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        a = np.exp(-dt / self.tau)
        noise = rng.standard_normal((n_steps, self.m)) * (self.std * half)
        # z_0 = noise_0 (stationary start), z_k = a z_{k-1} + sqrt(1 - a^2) noise_k: one IIR
        # filter pass over the steps (lfilter keeps the recursion's operation order).
        out = np.empty((n_steps, self.m))
        out[0] = noise[0]
        if n_steps > 1:
            out[1:] = lfilter(
                [np.sqrt(1.0 - a * a)], [1.0, -a], noise[1:], axis=0, zi=a * noise[:1]
            )[0]
        return np.clip(mid + out, lo, hi)


# ---------------------------------------------------------------------------- initial states
class InitialStates:
    """Initial states: uniform in a box or sampled from a density by rejection.

    Parameters
    ----------
    box
        Domain; proposals are uniform in it.
    pdf
        Optional density ``pdf(X (N, n)) -> (N,)`` (unnormalised is fine); None means uniform.
    pdf_max
        An upper bound of ``pdf`` on the box. If omitted it is estimated as 1.1 times the
        maximum over a grid and 4096 random points (documented approximation).
    name
        Short description recorded in dataset attributes.
    """

    def __init__(
        self,
        box: Box,
        pdf: Callable[[np.ndarray], np.ndarray] | None = None,
        pdf_max: float | None = None,
        name: str | None = None,
        settings: dict | None = None,
    ) -> None:
        self.box = box
        self.pdf = pdf
        self.name = name or ("uniform" if pdf is None else "density")
        self.settings = dict(settings or {})
        self.pdf_max = None
        if pdf is not None:
            if pdf_max is None:
                probe = np.concatenate(
                    [
                        box.grid(max(2, int(round(4096 ** (1 / box.n))))),
                        box.sample(np.random.default_rng(0), 4096),
                    ]
                )
                pdf_max = 1.1 * float(np.max(pdf(probe)))
            if not (np.isfinite(pdf_max) and pdf_max > 0):
                raise DensnavError(
                    f"initial density '{self.name}' is not positive anywhere in the box "
                    f"{box.to_dict()}"
                )
            self.pdf_max = float(pdf_max)

    def to_dict(self) -> dict:
        return {
            "kind": self.name,
            "box": self.box.to_dict(),
            "pdf_max": self.pdf_max,
        } | self.settings

    def sample(self, rng: np.random.Generator, max_tries: int = 100_000) -> np.ndarray:
        """One initial state ``(n,)`` drawn with ``rng``."""
        if self.pdf is None:
            return self.box.sample(rng, 1)[0]
        block = 16
        for _ in range(max(1, max_tries // block)):
            X = self.box.sample(rng, block)
            accept = rng.random(block) * self.pdf_max < self.pdf(X)
            if accept.any():
                return X[int(np.argmax(accept))]
        raise DensnavError(
            f"initial density '{self.name}': no sample accepted in {max_tries} proposals "
            "(density almost zero in the box?)"
        )


def gaussian_pdf(center, std: float) -> Callable[[np.ndarray], np.ndarray]:
    """Unnormalised isotropic Gaussian ``exp(-||x - c||^2 / (2 std^2))``."""
    c = np.asarray(center, dtype=float)
    if not std > 0:
        raise DensnavError(f"gaussian initial density: std must be > 0, got {std}")

    def pdf(X: np.ndarray) -> np.ndarray:
        d = np.atleast_2d(X) - c
        return np.exp(-0.5 * np.sum(d * d, axis=1) / std**2)

    return pdf


def parse_initial(spec: str, box: Box) -> InitialStates:
    """Initial states from a CLI spec.

    ``uniform``; or ``gaussian:C1,C2,...,STD`` (centre then std; centre padded with zeros up to
    the box dimension). The ``densnav collect`` command adds ``problem:PATH.toml``.
    """
    spec = spec.strip()
    if spec == "uniform":
        return InitialStates(box)
    if spec.startswith("gaussian:"):
        try:
            vals = [float(v) for v in spec.split(":", 1)[1].split(",")]
        except ValueError as exc:
            raise DensnavError(f"--initial {spec!r}: expected gaussian:C1,...,STD") from exc
        if len(vals) < 2 or len(vals) - 1 > box.n:
            raise DensnavError(
                f"--initial {spec!r}: expected gaussian:C1,...,STD with at most {box.n} "
                "centre values"
            )
        center = np.zeros(box.n)
        center[: len(vals) - 1] = vals[:-1]
        return InitialStates(
            box,
            gaussian_pdf(center, vals[-1]),
            name="gaussian",
            settings={"center": center.tolist(), "std": vals[-1]},
        )
    raise DensnavError(f"--initial {spec!r}: expected uniform or gaussian:C1,...,STD")
